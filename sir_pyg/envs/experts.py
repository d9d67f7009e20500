"""Scripted OSC_POSE experts (they read the simulator state, never the images).

:class:`LiftExpert`: hover above the object, descend, close the gripper, lift. Actions are
robosuite OSC_POSE deltas in ``[-1, 1]`` (1 ↔ 5 cm position change per step), gripper
``-1`` open / ``+1`` closed. ``noise`` adds Gaussian action noise for diverse demos.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sir_pyg.envs.make_env import TabletopTask

#: OSC_POSE position output scale (metres per unit action), robosuite's Panda default.
POS_SCALE = 0.05


@dataclass
class LiftExpert:
    """Hover → descend → grasp → lift, as a state machine over control steps.

    Attributes:
        env: the task (its ``spec.objects[0]`` is lifted).
        hover: height above the object's centre to approach from (m).
        lift: height to raise to above the resting centre (m).
        close_steps: control steps with the gripper closing before lifting.
        gain: proportional gain on the position error (in action units per 5 cm).
        noise: standard deviation of Gaussian noise added to the arm action.
        seed: seed of the noise.
    """

    env: TabletopTask
    hover: float = 0.1
    lift: float = 0.15
    close_steps: int = 15
    gain: float = 1.0
    noise: float = 0.0
    seed: int = 0
    phase: str = field(default="hover", init=False)
    _count: int = field(default=0, init=False)
    _start: np.ndarray | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def reset(self) -> None:
        """Start from the first phase (call after ``env.reset()``)."""
        self.phase, self._count, self._start = "hover", 0, None

    def _move(self, target: np.ndarray, grip: float) -> np.ndarray:
        delta = (target - self.env.env.eef_pos) / POS_SCALE * self.gain
        action = np.zeros(self.env.action_dim)
        action[:3] = np.clip(delta, -1.0, 1.0)
        if self.noise:
            action[:3] += self._rng.normal(0.0, self.noise, 3)
        action[-1] = grip
        return np.clip(action, -1.0, 1.0)

    def act(self) -> np.ndarray:
        """The next action."""
        base = self.env.env
        obj = self.env.spec.objects[0]
        pos = base.object_pos(obj)
        if self._start is None:
            self._start = pos.copy()
        eef = base.eef_pos
        if self.phase == "hover":
            target = pos + np.array([0.0, 0.0, self.hover])
            if np.linalg.norm((target - eef)[:2]) < 0.01 and abs(target[2] - eef[2]) < 0.02:
                self.phase = "descend"
            return self._move(target, -1.0)
        if self.phase == "descend":
            target = pos + np.array([0.0, 0.0, -0.005])
            if abs(eef[2] - target[2]) < 0.01 or self._count > 60:
                self.phase, self._count = "grasp", 0
            self._count += 1
            return self._move(target, -1.0)
        if self.phase == "grasp":
            self._count += 1
            if self._count >= self.close_steps:
                self.phase = "lift"
            return self._move(eef, 1.0)
        target = self._start + np.array([0.0, 0.0, self.lift])
        target[:2] = eef[:2]
        return self._move(target, 1.0)


def run_lift_episode(env: TabletopTask, seed: int, max_steps: int = 200, **expert: float) -> bool:
    """One physics-only expert episode from ``reset(seed)``; whether it succeeded."""
    env.reset(seed=seed, observe=False)
    policy = LiftExpert(env, seed=seed, **expert)  # type: ignore[arg-type]
    for _ in range(max_steps):
        _, _, done, info = env.step(policy.act(), observe=False)
        if info["success"]:
            return True
        if done:
            break
    return False


@dataclass
class PickPlaceExpert:
    """Grasp ``spec.objects[0]`` like :class:`LiftExpert`, carry it above a goal, lower it
    until it rests there, open the gripper and retreat upwards.

    The goal is the centre of ``spec.objects[1]``'s top (``stack``) or of the mark
    ``spec.targets[0]`` (``place``), plus the carried object's half height. ``jitter``
    randomises the goal in x/y (metres, uniform) for diverse demos. While hovering, the
    gripper turns (about the vertical) so its fingers close on a cube's faces, choosing of
    the two face pairs the one whose finger line keeps farther from the other objects. A
    grasp that lost the object (it stays down while the gripper rises, or falls out while
    carried) starts over from hovering.

    Attributes:
        env: the task.
        hover: height above the object's centre to approach from (m).
        carry: height of the carried object's bottom above the goal while moving (m).
        close_steps: control steps with the gripper closing before lifting.
        open_steps: control steps with the gripper opening before retreating.
        gain: proportional gain on the position error.
        noise: standard deviation of Gaussian noise added to the arm action.
        jitter: half width of the uniform random offset of the goal in x/y (m).
        seed: seed of the noise and jitter.
    """

    env: TabletopTask
    hover: float = 0.1
    carry: float = 0.06
    close_steps: int = 15
    open_steps: int = 10
    gain: float = 1.0
    noise: float = 0.0
    jitter: float = 0.0
    seed: int = 0
    phase: str = field(default="hover", init=False)
    _count: int = field(default=0, init=False)
    _offset: np.ndarray | None = field(default=None, init=False)
    _yaw: float | None = field(default=None, init=False)
    _grasp_z: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._jitter = self._rng.uniform(-self.jitter, self.jitter, 2) if self.jitter else None

    def _finger_yaw(self) -> float:
        """Yaw (about world z) of the line through the fingers."""
        robot = self.env.env.robots[0]
        xmat = self.env.env.sim.data.site_xmat[robot.eef_site_id[robot.arms[0]]].reshape(3, 3)
        return float(np.arctan2(xmat[1, 0], xmat[0, 0]))

    def _choose_yaw(self) -> float:
        """The finger yaw to grasp with: along a cube's face normals (either pair), or the
        current yaw / a quarter turn for round objects, whichever line keeps farther from
        the other objects."""
        base, obj = self.env.env, self.env.spec.objects[0]
        pos, current = base.object_pos(obj), self._finger_yaw()
        if base.spec(obj).shape == "box":
            w, x, y, z = base.object_quat(obj)
            ref = float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
        else:
            ref = current
        others = [base.object_pos(o.name)[:2] for o in base.object_specs if o.name != obj]
        best, best_clear = current, -1.0
        for k in range(2):
            yaw = ref + k * np.pi / 2
            yaw = current + (yaw - current + np.pi / 2) % np.pi - np.pi / 2  # nearest turn
            axis = np.array([np.cos(yaw), np.sin(yaw)])
            tips = [pos[:2] + t * axis for t in (-0.045, 0.045)]
            clear = min((float(np.linalg.norm(p - q)) for p in tips for q in others), default=1.0)
            if clear > best_clear + 0.005:
                best, best_clear = float(yaw), clear
        return best

    def _move(
        self, target: np.ndarray, grip: float, clip: float = 1.0, yaw: float | None = None
    ) -> np.ndarray:
        delta = (target - self.env.env.eef_pos) / POS_SCALE * self.gain
        action = np.zeros(self.env.action_dim)
        action[:3] = np.clip(delta, -clip, clip)
        if yaw is not None:
            err = (yaw - self._finger_yaw() + np.pi) % (2 * np.pi) - np.pi
            action[5] = np.clip(2.0 * err, -1.0, 1.0)
        if self.noise:
            action[:3] += self._rng.normal(0.0, self.noise, 3)
        action[-1] = grip
        return np.clip(action, -1.0, 1.0)

    def _lost(self, pos: np.ndarray, eef: np.ndarray) -> bool:
        assert self._offset is not None
        return bool(np.linalg.norm(eef - pos - self._offset) > 0.03)

    def goal(self) -> np.ndarray:
        """Where the carried object's centre should end up (world frame)."""
        base, spec = self.env.env, self.env.spec
        half = base.spec(spec.objects[0]).half_height
        if spec.targets:
            goal = base.mark_center(spec.targets[0])
        else:
            below = spec.objects[1]
            goal = base.object_pos(below)
            goal[2] += base.spec(below).half_height
        goal = goal + np.array([0.0, 0.0, half])
        if self._jitter is not None:
            goal[:2] += self._jitter
        return goal

    def act(self) -> np.ndarray:
        """The next action."""
        base = self.env.env
        obj = self.env.spec.objects[0]
        pos = base.object_pos(obj)
        eef = base.eef_pos
        if self.phase == "hover":
            if self._yaw is None:
                self._yaw = self._choose_yaw()
            target = pos + np.array([0.0, 0.0, self.hover])
            turned = abs((self._yaw - self._finger_yaw() + np.pi) % (2 * np.pi) - np.pi) < 0.08
            if (
                np.linalg.norm((target - eef)[:2]) < 0.01
                and abs(target[2] - eef[2]) < 0.02
                and turned
            ):
                self.phase = "descend"
            return self._move(target, -1.0, yaw=self._yaw)
        if self.phase == "descend":
            target = pos + np.array([0.0, 0.0, -0.005])
            if abs(eef[2] - target[2]) < 0.01 or self._count > 60:
                self.phase, self._count = "grasp", 0
            self._count += 1
            return self._move(target, -1.0, yaw=self._yaw)
        if self.phase == "grasp":
            self._count += 1
            if self._count >= self.close_steps:
                self.phase, self._count = "lift", 0
                self._offset, self._grasp_z = eef - pos, float(pos[2])
            return self._move(eef, 1.0)
        assert self._offset is not None
        goal = self.goal()
        if self.phase in ("lift", "carry") and self._lost(pos, eef):
            self.phase, self._count, self._offset, self._yaw = "hover", 0, None, None
            return self._move(eef + np.array([0.0, 0.0, 0.05]), -1.0)
        if self.phase == "lift":
            target = eef.copy()
            target[2] = goal[2] + self.carry + self._offset[2]
            if abs(eef[2] - target[2]) < 0.02:
                self.phase = "carry"
            return self._move(target, 1.0)
        if self.phase == "carry":
            # closed loop on the carried object's position (it may sway in the grasp)
            target = goal + self._offset + np.array([0.0, 0.0, self.carry])
            target[:2] = eef[:2] + (goal - pos)[:2]
            self._count += 1
            near = np.linalg.norm((goal - pos)[:2]) < 0.006 and abs(target[2] - eef[2]) < 0.02
            if near or self._count > 80:
                self.phase, self._count = "lower", 0
            return self._move(target, 1.0)
        if self.phase == "lower":
            target = goal + self._offset + np.array([0.0, 0.0, 0.003])
            target[:2] = eef[:2] + (goal - pos)[:2]
            self._count += 1
            if abs(pos[2] - goal[2]) < 0.006 or self._count > 60:
                self.phase, self._count = "release", 0
            return self._move(target, 1.0, clip=0.5)
        if self.phase == "release":
            self._count += 1
            if self._count >= self.open_steps:
                self.phase = "retreat"
            return self._move(eef, -1.0)
        target = eef.copy()
        target[2] = goal[2] + self.hover
        return self._move(target, -1.0)


@dataclass
class ToppleExpert:
    """Knock a cylinder over: with the gripper closed, go above a point ``standoff`` behind
    the cylinder (on the side away from the push direction), descend to just below its
    top, and push through it; if it only slid, rise and try again from where it stands.

    The push direction is the one of ``directions`` (evenly spaced, within ±90° of
    pushing away from the robot) whose approach point lies farthest from every other object.

    Attributes:
        env: the task.
        standoff: distance from the cylinder's axis to the approach point (m).
        push: how far past the axis to push (m).
        below_top: height below the cylinder's top to push at (m).
        directions: how many push directions to consider.
        gain: proportional gain on the position error.
        noise: standard deviation of Gaussian noise added to the arm action.
        seed: seed of the noise.
    """

    env: TabletopTask
    standoff: float = 0.07
    push: float = 0.08
    below_top: float = 0.006
    directions: int = 7
    gain: float = 1.0
    noise: float = 0.0
    seed: int = 0
    phase: str = field(default="above", init=False)
    _dir: np.ndarray | None = field(default=None, init=False)
    _start: np.ndarray | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def _move(self, target: np.ndarray) -> np.ndarray:
        delta = (target - self.env.env.eef_pos) / POS_SCALE * self.gain
        action = np.zeros(self.env.action_dim)
        action[:3] = np.clip(delta, -1.0, 1.0)
        if self.noise:
            action[:3] += self._rng.normal(0.0, self.noise, 3)
        action[-1] = 1.0
        return np.clip(action, -1.0, 1.0)

    def _choose(self, pos: np.ndarray) -> np.ndarray:
        base, obj = self.env.env, self.env.spec.objects[0]
        others = [base.object_pos(o.name)[:2] for o in base.object_specs if o.name != obj]
        best, best_d = np.array([1.0, 0.0]), -1.0
        for ang in np.linspace(-np.pi / 2, np.pi / 2, self.directions):
            d = np.array([np.cos(ang), np.sin(ang)])
            # the gripper descends at the approach point and moves in towards the cylinder
            path = [pos[:2] - self.standoff * d, pos[:2] - 0.5 * self.standoff * d]
            clear = min((float(np.linalg.norm(p - q)) for p in path for q in others), default=1.0)
            if clear > best_d + 1e-3:
                best, best_d = d, clear
        return best

    def act(self) -> np.ndarray:
        """The next action."""
        base = self.env.env
        obj = self.env.spec.objects[0]
        pos, eef = base.object_pos(obj), base.eef_pos
        if self._start is None:
            self._start, self._dir = pos.copy(), self._choose(pos)
        assert self._dir is not None
        top = self._start[2] + base.spec(obj).half_height
        approach = self._start.copy()
        approach[:2] -= self.standoff * self._dir
        if self.phase == "up":
            target = eef.copy()
            target[2] = top + 0.06
            if abs(target[2] - eef[2]) < 0.02:
                self.phase, self._start = "above", None
            return self._move(target)
        if self.phase == "above":
            target = approach.copy()
            target[2] = top + 0.06
            if np.linalg.norm((target - eef)[:2]) < 0.01 and abs(target[2] - eef[2]) < 0.02:
                self.phase = "descend"
            return self._move(target)
        if self.phase == "descend":
            target = approach.copy()
            target[2] = top - self.below_top
            if abs(target[2] - eef[2]) < 0.008:
                self.phase = "push"
            return self._move(target)
        target = self._start.copy()
        target[:2] += self.push * self._dir
        target[2] = top - self.below_top
        if np.linalg.norm((target - eef)[:2]) < 0.01:
            self.phase = "up"
        return self._move(target)


def run_topple_episode(env: TabletopTask, seed: int, max_steps: int = 200, **expert: float) -> bool:
    """One physics-only knock-over episode from ``reset(seed)``; whether it succeeded."""
    env.reset(seed=seed, observe=False)
    policy = ToppleExpert(env, seed=seed, **expert)  # type: ignore[arg-type]
    for _ in range(max_steps):
        _, _, done, info = env.step(policy.act(), observe=False)
        if info["success"]:
            return True
        if done:
            break
    return False


def run_pick_place_episode(
    env: TabletopTask, seed: int, max_steps: int = 300, **expert: float
) -> bool:
    """One physics-only pick-and-place episode (``stack``/``place``) from ``reset(seed)``."""
    env.reset(seed=seed, observe=False)
    policy = PickPlaceExpert(env, seed=seed, **expert)  # type: ignore[arg-type]
    for _ in range(max_steps):
        _, _, done, info = env.step(policy.act(), observe=False)
        if info["success"]:
            return True
        if done:
            break
    return False


#: Scripted expert episode runner per task family (each: env, seed, max_steps, **kw) -> success.
EXPERTS: dict[str, Callable[..., bool]] = {
    "lift": run_lift_episode,
    "stack": run_pick_place_episode,
    "place": run_pick_place_episode,
    "topple": run_topple_episode,
}


def run_expert_episode(
    env: TabletopTask, seed: int, max_steps: int | None = None, **expert: float
) -> bool:
    """One physics-only scripted episode of ``env``'s task family from ``reset(seed)``.

    ``max_steps`` defaults to the family's runner's default (200 for ``lift`` and
    ``topple``, 300 for ``stack`` and ``place``).

    Raises:
        ValueError: when the family has no scripted expert (names the ones that do).
    """
    family = env.spec.family
    if family not in EXPERTS:
        raise ValueError(f"no scripted expert for task family {family!r}; have {sorted(EXPERTS)}")
    if max_steps is None:
        return EXPERTS[family](env, seed, **expert)
    return EXPERTS[family](env, seed, max_steps, **expert)
