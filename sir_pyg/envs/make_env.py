"""``make_env``: a seeded tabletop task producing :class:`~sir_pyg.data.observation.Observation`.

>>> env = make_env("lift_red_cube", seed=0)           # doctest: +SKIP
>>> obs = env.reset()                                  # doctest: +SKIP
>>> obs, reward, done, info = env.step(action, observe=False)   # doctest: +SKIP

Rendering happens only when an observation is asked for (``observe=True``, the default when
``render=True``): a policy executing 10-action chunks renders once every 10 steps.
Headless OpenGL: ``MUJOCO_GL=egl`` is set if unset and ``libEGL`` exists, else OSMesa
(``MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa``); neither → a :class:`RuntimeError` saying
what to install. The backend is fixed when robosuite is first imported in the process.

:class:`TabletopTask` implements :class:`~sir_pyg.envs.protocol.RolloutEnv` and
:class:`TabletopEnvFactory` :class:`~sir_pyg.envs.protocol.EnvFactory`: the rollout runner
evaluates the suite through them. Its instability check reads MuJoCo's warning counters
(:class:`MujocoStability`, shared with the RoboCasa adapter).
"""

from __future__ import annotations

import ctypes.util
import functools
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from sir_pyg.constants import FAILURE_MUJOCO
from sir_pyg.data.observation import CameraFrame, Observation
from sir_pyg.envs.protocol import EnvInstabilityError, EnvSpec, StepResult, TaskInfo
from sir_pyg.envs.scene import (
    DISTRACTOR_OBJECTS,
    EYE_IN_HAND,
    FIXED_CAMERAS,
    SCENE_MARKS,
    SCENE_OBJECTS,
)
from sir_pyg.envs.tasks import TASKS, TaskSpec, get_task, resolve_tasks

if TYPE_CHECKING:
    from sir_pyg.envs.tabletop import TabletopEnv

#: Cameras :func:`make_env` accepts.
CAMERAS: tuple[str, ...] = (*FIXED_CAMERAS, EYE_IN_HAND)
DEFAULT_CAMERAS: tuple[str, ...] = tuple(FIXED_CAMERAS)
#: Control steps after which robosuite's episode ends (the wrapper reports ``done``).
DEFAULT_HORIZON = 500
#: Rollout horizon per task family (control steps at 20 Hz): 3-4 times the scripted experts'
#: episode lengths (over 8 episodes of 2 tasks per family: lift 39-98 steps, stack 69-83,
#: place 72-92, topple 28-42), leaving a slower or retrying policy room.
EVAL_HORIZONS: dict[str, int] = {"lift": 200, "stack": 300, "place": 300, "topple": 150}

#: MuJoCo warnings that mean the physics state went bad.
INSTABILITY_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC", "mjWARN_BADCTRL")
# Words of the exceptions MuJoCo and robosuite raise on a blown-up state.
_INSTABILITY_WORDS = ("unstable", "instabil", "qacc", "qvel", "qpos", "nan", "inf")

_GL_HELP = (
    "no headless OpenGL backend found: install EGL (Debian/Ubuntu: `apt-get install "
    "libegl1 libgl1-mesa-dri`) or OSMesa (`apt-get install libosmesa6`), or set MUJOCO_GL "
    "yourself (egl | osmesa | glfw)"
)


def ensure_gl_backend() -> str:
    """Choose the MuJoCo GL backend (``MUJOCO_GL``) if unset and return it.

    Raises:
        RuntimeError: when neither EGL nor OSMesa is installed.
    """
    backend = os.environ.get("MUJOCO_GL")
    if backend:
        if backend == "osmesa":
            os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        return backend
    if ctypes.util.find_library("EGL"):
        os.environ["MUJOCO_GL"] = "egl"
    elif ctypes.util.find_library("OSMesa"):
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    else:
        raise RuntimeError(_GL_HELP)
    return os.environ["MUJOCO_GL"]


class MujocoInstabilityError(EnvInstabilityError):
    """MuJoCo flagged a bad state (NaN/inf/huge qpos, qvel or qacc) or raised during a step."""

    kind: ClassVar[str] = FAILURE_MUJOCO


class MujocoStability:
    """The instability check of a robosuite simulation (``sim``: robosuite's ``MjSim``).

    MuJoCo does not raise on a bad state: it counts warnings (bad qpos, qvel, qacc, ctrl)
    and carries on. :meth:`mark` records the counters (after a reset), :meth:`check` reports
    a counter that grew since the last mark or check, or a non-finite qpos/qvel;
    :meth:`classify` tells MuJoCo's own exceptions from other errors.
    """

    def __init__(self) -> None:
        self._seen: list[int] | None = None

    @staticmethod
    def _counts(sim: Any) -> list[int]:
        import mujoco

        data = sim.data._data
        return [
            int(data.warning[int(getattr(mujoco.mjtWarning, w))].number)
            for w in INSTABILITY_WARNINGS
        ]

    def mark(self, sim: Any) -> None:
        """Take the current counters as the baseline."""
        self._seen = self._counts(sim)

    def check(self, sim: Any) -> MujocoInstabilityError | None:
        """The instability since the last :meth:`mark` or check (with MuJoCo's warning
        text), else ``None``; the counters become the new baseline."""
        import mujoco

        counts = self._counts(sim)
        before = self._seen if self._seen is not None else [0] * len(counts)
        self._seen = counts
        data = sim.data._data
        for name, b, a in zip(INSTABILITY_WARNINGS, before, counts, strict=True):
            if a > b:
                kind = getattr(mujoco.mjtWarning, name)
                info = int(data.warning[int(kind)].lastinfo)
                return MujocoInstabilityError(mujoco.mju_warningText(kind, info).strip())
        if not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
            return MujocoInstabilityError("non-finite qpos/qvel after a step")
        return None

    @staticmethod
    def classify(error: BaseException) -> MujocoInstabilityError | None:
        """``error`` (raised by a step) as an instability: an exception of MuJoCo's own
        module, or one whose text names a bad state; else ``None``."""
        text = f"{type(error).__name__} {error}".lower()
        if type(error).__module__.startswith("mujoco") or any(
            w in text for w in _INSTABILITY_WORDS
        ):
            return MujocoInstabilityError(f"{type(error).__name__}: {error}")
        return None

    def __repr__(self) -> str:
        return f"{type(self).__name__}(marked={self._seen is not None})"


class TabletopTask:
    """A :class:`~sir_pyg.envs.tabletop.TabletopEnv` bound to one task and camera set.

    Implements :class:`~sir_pyg.envs.protocol.RolloutEnv`.

    Attributes:
        env: the robosuite environment (``env.sim`` for the MuJoCo state).
        spec: the :class:`~sir_pyg.envs.tasks.TaskSpec`.
        cameras: the cameras rendered per observation.
        image_size: ``(H, W)``.
        render: whether an offscreen renderer exists.
    """

    def __init__(
        self,
        env: TabletopEnv,
        spec: TaskSpec,
        cameras: Sequence[str],
        image_size: tuple[int, int],
        render: bool,
    ) -> None:
        self.env = env
        self.spec = spec
        self.cameras = tuple(cameras)
        self.image_size = image_size
        self.render = render
        self._done = False
        self._stability = MujocoStability()

    # -- task --------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        """The language instruction."""
        return self.spec.instruction

    @property
    def relevant(self) -> frozenset[str]:
        """Instance names relevant to the instruction."""
        return self.spec.relevant

    @property
    def task(self) -> str:
        """The task id."""
        return self.spec.name

    def is_success(self) -> bool:
        """Whether the task's success condition holds now."""
        return self.spec.success(self.env)

    # -- control -----------------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        """Action size (OSC_POSE: 6 arm deltas + 1 gripper)."""
        return int(self.env.action_dim)

    def reset(self, seed: int | None = None, observe: bool | None = None) -> Observation | None:
        """Start an episode (a new random placement); ``seed`` restarts the random stream.

        Returns the observation when ``observe`` (default: ``render``), else ``None``.
        """
        if seed is not None:
            self.env.reseed(seed)
        self.env.reset()
        self._done = False
        self._stability.mark(self.env.sim)
        return self.observation() if self._observe(observe) else None

    def step(self, action: np.ndarray, observe: bool | None = None) -> StepResult:
        """One control step; renders only when ``observe`` (default: ``render``).

        Returns ``(observation or None, reward, done, info)`` (a
        :class:`~sir_pyg.envs.protocol.StepResult`); reward is ``1.0`` on success,
        ``done`` when successful or at the horizon; ``info["success"]``.
        """
        _, _, horizon_done, info = self.env.step(np.asarray(action, dtype=np.float64))
        success = self.is_success()
        info = dict(info, success=success)
        self._done = bool(horizon_done) or success
        obs = self.observation() if self._observe(observe) else None
        return StepResult(obs, float(success), self._done, info)

    def instability(self, error: BaseException | None = None) -> MujocoInstabilityError | None:
        """MuJoCo's instability since the last reset or check (:class:`MujocoStability`).

        Args:
            error: an exception :meth:`step` raised, to classify instead. (default: ``None``)
        """
        if error is not None:
            return self._stability.classify(error)
        return self._stability.check(self.env.sim)

    def _observe(self, observe: bool | None) -> bool:
        if observe is None:
            return self.render
        if observe and not self.render:
            raise RuntimeError("this env was made with render=False: it cannot observe")
        return observe

    # -- observation -------------------------------------------------------------------
    def proprio(self) -> np.ndarray:
        """End-effector position (3), orientation quaternion (4, w x y z), finger joints (2)."""
        robot = self.env.robots[0]
        site = robot.eef_site_id[robot.arms[0]]
        xmat = np.asarray(self.env.sim.data.site_xmat[site], dtype=np.float64)
        import mujoco

        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, xmat)
        return np.concatenate([self.env.eef_pos, quat, self.env.gripper_qpos]).astype(np.float32)

    def observation(self) -> Observation:
        """Render every camera at the current state."""
        if not self.render:
            raise RuntimeError("this env was made with render=False: it cannot observe")
        h, w = self.image_size
        frames = {}
        for cam in self.cameras:
            rgb, depth, seg = self.env.render_view(cam, h, w)
            K, T = self.env.camera_matrices(cam, h, w)
            frames[cam] = CameraFrame(
                rgb=rgb, depth=depth, segmentation=seg, intrinsics=K, extrinsics=T
            )
        return Observation(
            cameras=frames,
            id_to_name=self.env.segmentation_table.id_to_name,
            instruction=self.instruction,
            task=self.task,
            relevant=self.relevant,
            proprio=self.proprio(),
        )

    # -- state -------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """The flattened MuJoCo state (time, qpos, qvel), to re-render later."""
        return np.asarray(self.env.sim.get_state().flatten())

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from :meth:`get_state` (and recompute positions)."""
        self.env.sim.set_state_from_flattened(np.asarray(state))
        self.env.sim.forward()

    def close(self) -> None:
        """Free the simulator and its renderer (in this env's own GL context; see
        :meth:`~sir_pyg.envs.tabletop.TabletopEnv.make_render_context_current`)."""
        self.env.make_render_context_current()
        self.env.close()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.task!r}, cameras={list(self.cameras)}, "
            f"image_size={self.image_size}, render={self.render})"
        )


def make_env(
    task: str,
    seed: int,
    distractors: int = 0,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    image_size: int | tuple[int, int] = 128,
    render: bool = True,
    horizon: int = DEFAULT_HORIZON,
    floor_as_node: bool = False,
) -> TabletopTask:
    """A seeded tabletop task.

    Args:
        task: task id (see :data:`sir_pyg.envs.tasks.TASKS`), e.g. ``"lift_red_cube"``.
        seed: seed of placements and robot initialisation noise.
        distractors: extra objects (0–9; the first ``distractors`` of
            :data:`~sir_pyg.envs.scene.DISTRACTOR_OBJECTS`, shapes/colours the scene never
            uses), placed without overlaps and clear of the instructed objects and marks
            (:meth:`~sir_pyg.envs.tabletop.TabletopEnv.place_distractors`).
        cameras: cameras per observation, from :data:`CAMERAS`.
        image_size: ``S`` or ``(H, W)``.
        render: create an offscreen renderer (``False``: physics only, much faster).
        horizon: control steps per episode.
        floor_as_node: give floor and walls the instance name ``"floor"``.

    Raises:
        ValueError: unknown task or camera, or a bad distractor count / image size
            (more distractors than fit on the table:
            :class:`~sir_pyg.envs.tabletop.DistractorPlacementError`).
        RuntimeError: no headless GL backend (only when ``render``).
    """
    spec = get_task(task)
    cams = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    unknown = [c for c in cams if c not in CAMERAS]
    if unknown or not cams:
        raise ValueError(f"unknown camera(s) {unknown or list(cams)}; choose from {list(CAMERAS)}")
    if not isinstance(distractors, int) or distractors < 0:
        raise ValueError(f"distractors must be an integer >= 0, got {distractors!r}")
    if distractors > len(DISTRACTOR_OBJECTS):
        raise ValueError(
            f"distractors={distractors} is more than fit on the table: at most "
            f"{len(DISTRACTOR_OBJECTS)} (one of each of DISTRACTOR_OBJECTS)"
        )
    hw = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    if len(hw) != 2 or min(hw) <= 0:
        raise ValueError(f"image_size must be a positive int or (H, W), got {image_size!r}")
    if render:
        ensure_gl_backend()
    from sir_pyg.envs.tabletop import TabletopEnv

    try:
        env = TabletopEnv(
            objects=SCENE_OBJECTS,
            distractors=DISTRACTOR_OBJECTS[:distractors],
            keep_clear=(*spec.objects, *spec.targets),
            marks=tuple(m for m in SCENE_MARKS if m.name in spec.scene_marks),
            floor_as_node=floor_as_node,
            seed=seed,
            has_renderer=False,
            has_offscreen_renderer=render,
            horizon=horizon,
            ignore_done=False,
        )
    except Exception as err:
        if render and "GL" in f"{type(err).__name__} {err}".upper():
            raise RuntimeError(
                f"could not start MuJoCo rendering with MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
                f" ({err}); try MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa, or {_GL_HELP}"
            ) from err
        raise
    return TabletopTask(env, spec, cams, (int(hw[0]), int(hw[1])), render)


@functools.cache
def _tabletop_catalog() -> Mapping[str, TaskInfo]:
    return MappingProxyType(
        {
            name: TaskInfo(
                name=name,
                family=spec.family,
                instruction=spec.instruction,
                relevant=spec.relevant,
                horizon=EVAL_HORIZONS[spec.family],
            )
            for name, spec in TASKS.items()
        }
    )


@dataclass(frozen=True)
class TabletopEnvFactory:
    """Makes rendering :class:`TabletopTask` environments for the rollout runner.

    Implements :class:`~sir_pyg.envs.protocol.EnvFactory` over the tasks of
    :data:`~sir_pyg.envs.tasks.TASKS` (default horizons :data:`EVAL_HORIZONS`), with the
    distractors of :data:`~sir_pyg.envs.scene.DISTRACTOR_OBJECTS`. It has no settings: the
    spec decides everything.
    """

    @property
    def tasks(self) -> Mapping[str, TaskInfo]:
        """Every tabletop task (read-only)."""
        return _tabletop_catalog()

    @property
    def default_cameras(self) -> tuple[str, ...]:
        """The two fixed views (:data:`DEFAULT_CAMERAS`)."""
        return DEFAULT_CAMERAS

    @property
    def max_distractors(self) -> int:
        """One of each of :data:`~sir_pyg.envs.scene.DISTRACTOR_OBJECTS`."""
        return len(DISTRACTOR_OBJECTS)

    def resolve_tasks(self, names: str | Sequence[str], what: str = "tasks") -> list[str]:
        """:func:`sir_pyg.envs.tasks.resolve_tasks`."""
        return resolve_tasks(names, what)

    def distractor_names(self, count: int) -> list[str]:
        """Names of the first ``count`` distractors.

        Raises:
            ValueError: ``count`` is not an integer in ``0..max_distractors``.
        """
        if isinstance(count, bool) or not isinstance(count, int | np.integer):
            raise ValueError(f"distractors must be integers, got {count!r}")
        if not 0 <= count <= self.max_distractors:
            raise ValueError(f"distractors must be in 0..{self.max_distractors}, got {count}")
        return [o.name for o in DISTRACTOR_OBJECTS[:count]]

    def prepare(self) -> None:
        """Choose the headless GL backend (:func:`ensure_gl_backend`) before anything in
        the process imports robosuite."""
        ensure_gl_backend()

    def __call__(self, spec: EnvSpec) -> TabletopTask:
        """A rendering :class:`TabletopTask` of ``spec`` (robosuite's episode ends at the
        spec's horizon)."""
        return make_env(
            spec.task,
            seed=0,
            distractors=spec.distractors,
            cameras=spec.cameras or DEFAULT_CAMERAS,
            image_size=spec.image_size,
            render=True,
            horizon=spec.horizon,
        )
