"""``make_env``: a seeded tabletop task producing :class:`~sir_pyg.data.observation.Observation`.

>>> env = make_env("lift_red_cube", seed=0)           # doctest: +SKIP
>>> obs = env.reset()                                  # doctest: +SKIP
>>> obs, reward, done, info = env.step(action, observe=False)   # doctest: +SKIP

Rendering happens only when an observation is asked for (``observe=True``, the default when
``render=True``): a policy executing 10-action chunks renders once every 10 steps.
Headless OpenGL: ``MUJOCO_GL=egl`` is set if unset and ``libEGL`` exists, else OSMesa
(``MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa``); neither → a :class:`RuntimeError` saying
what to install. The backend is fixed when robosuite is first imported in the process.
"""

from __future__ import annotations

import ctypes.util
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from sir_pyg.data.observation import CameraFrame, Observation
from sir_pyg.envs.scene import (
    DISTRACTOR_OBJECTS,
    EYE_IN_HAND,
    FIXED_CAMERAS,
    SCENE_MARKS,
    SCENE_OBJECTS,
)
from sir_pyg.envs.tasks import TaskSpec, get_task

if TYPE_CHECKING:
    from sir_pyg.envs.tabletop import TabletopEnv

#: Cameras :func:`make_env` accepts.
CAMERAS: tuple[str, ...] = (*FIXED_CAMERAS, EYE_IN_HAND)
DEFAULT_CAMERAS: tuple[str, ...] = tuple(FIXED_CAMERAS)
#: Control steps after which robosuite's episode ends (the wrapper reports ``done``).
DEFAULT_HORIZON = 500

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


class TabletopTask:
    """A :class:`~sir_pyg.envs.tabletop.TabletopEnv` bound to one task and camera set.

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
        return self.observation() if self._observe(observe) else None

    def step(
        self, action: np.ndarray, observe: bool | None = None
    ) -> tuple[Observation | None, float, bool, dict[str, Any]]:
        """One control step; renders only when ``observe`` (default: ``render``).

        Returns ``(observation or None, reward, done, info)``; reward is ``1.0`` on success,
        ``done`` when successful or at the horizon; ``info["success"]``.
        """
        _, _, horizon_done, info = self.env.step(np.asarray(action, dtype=np.float64))
        success = self.is_success()
        info = dict(info, success=success)
        self._done = bool(horizon_done) or success
        obs = self.observation() if self._observe(observe) else None
        return obs, float(success), self._done, info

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
