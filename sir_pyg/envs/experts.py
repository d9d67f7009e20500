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


#: Scripted expert episode runner per task family (each: env, seed, max_steps, **kw) -> success.
EXPERTS: dict[str, Callable[..., bool]] = {"lift": run_lift_episode}


def run_expert_episode(env: TabletopTask, seed: int, max_steps: int = 200, **expert: float) -> bool:
    """One physics-only scripted episode of ``env``'s task family from ``reset(seed)``.

    Raises:
        ValueError: when the family has no scripted expert (names the ones that do).
    """
    family = env.spec.family
    if family not in EXPERTS:
        raise ValueError(f"no scripted expert for task family {family!r}; have {sorted(EXPERTS)}")
    return EXPERTS[family](env, seed, max_steps, **expert)
