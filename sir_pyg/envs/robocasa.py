"""RoboCasa adapter: node labels, relevant nodes and k of the 24 atomic tasks, a wrapper that
renders camera segmentation, and readers of RoboCasa's v0.2 HDF5 and v1 LeRobot datasets.

**This path cannot be exercised without RoboCasa and its assets.** RoboCasa is not on PyPI
(install it from source: ``git clone https://github.com/robocasa/robocasa && pip install -e
robocasa && python robocasa/robocasa/scripts/download_kitchen_assets.py`` — 5–10 GB of
assets — then ``python robocasa/robocasa/scripts/setup_macros.py``), and it pins its own
robosuite/mujoco/numpy versions. Importing this module never imports RoboCasa; only
:class:`RoboCasaEnv` (and re-rendering through it) does, raising an :class:`ImportError` that
says how to install it. What runs without RoboCasa, and is tested here:

- :func:`node_label`: RoboCasa/robosuite names → the paper's node labels. robosuite names
  every model by its Python class (``classes_to_ids``): robots and grippers
  (``PandaMobile``, ``PandaGripper``, ``OmronMobileBase``), fixtures (``Counter``,
  ``HingeCabinet``, ``SingleCabinet``, ``Drawer``, ``Microwave``, ``Sink``, ``Stove``,
  ``Stovetop``, ``CoffeeMachine``, ``Wall``, ``Floor``, …). RoboCasa's task objects are all
  of one class (``MJCFObject``), so they are labelled by their instance name from the task's
  object configs: ``obj``, ``container``, ``obj_container``, ``distr_counter``,
  ``distr_counter_1``, ``distr_cab``, ``distr_sink``, ``door_obj``, ``drawer_obj``, … —
  the labels of the paper's figures and tables.
- :data:`RELEVANT_NODES`, :data:`TASK_K`, :func:`relevant_nodes`: the instruction-relevant
  labels per atomic task as in the authors' release (``intuitive-robots/SIR_Model``):
  robot and gripper, the task's fixtures and ``obj``; door tasks add the door's fixture,
  resolved from the instruction (``"open the microwave door"`` → ``Microwave``,
  ``"… cabinet door"`` → ``SingleCabinet``, ``"… cabinet doors"`` → ``HingeCabinet``).
  ``k`` = the size of that set (6 for the cabinet pick-and-places, which list both cabinet
  classes; 5 other pick-and-place and the two mug tasks; 4 drawers; 3 doors, knobs, levers,
  buttons).
- :class:`SegmentationLabels`: geom id → label id lookup table (numpy, one per model).
- :class:`RoboCasaDemoReader` (v0.2 robomimic HDF5, through
  :class:`~sir_pyg.data.hdf5.DemoReader`) and :class:`RoboCasaLeRobotReader` (v1 LeRobot
  directory): language, actions, states and stored RGB; observations with depth and
  segmentation need a renderer (:class:`RoboCasaEnv`), else a clear error says so.

RoboCasa v0.2 files (``data/demo_N/{actions, states, obs/<camera>_image}``, ``ep_meta`` JSON
with ``lang``, ``model_file`` XML per demo, ``env_args`` JSON with ``env_name`` on ``data``)
hold RGB only; their images were written by robomimic, which flips MuJoCo's bottom-up
renders, so they are top row first already.

RoboCasa v1 LeRobot layout assumed (LeRobot dataset format v2.x, as RoboCasa's
``robocasa/utils/lerobot_utils.py`` writes and reads it)::

    <root>/meta/info.json        codebase_version, fps, features, data_path, video_path
                                 (templates over episode_chunk, episode_index, video_key),
                                 chunks_size
    <root>/meta/episodes.jsonl   {"episode_index", "tasks": [...], "length"} per line
    <root>/meta/tasks.jsonl      {"task_index", "task"} per line
    <root>/data/chunk-000/episode_000000.parquet   columns "action", "observation.state",
                                 "frame_index", "task_index", …
    <root>/videos/chunk-000/observation.images.robot0_agentview_left/episode_000000.mp4
    <root>/extras/dataset_meta.json                {"env_args": {...}, ...}
    <root>/extras/episode_000000/{states.npz, ep_meta.json, model.xml.gz}

Parquet needs ``pyarrow`` (``pip install pyarrow``), videos need OpenCV (``cv2``); both are
imported only when used. LeRobot v3.0 (several episodes per file) is refused with a clear
error.

:class:`RoboCasaEnv` implements :class:`~sir_pyg.envs.protocol.RolloutEnv` and
:class:`RoboCasaEnvFactory` :class:`~sir_pyg.envs.protocol.EnvFactory`, so the rollout
runner evaluates the atomic tasks as it does the tabletop suite
(``run(..., tasks="pnp", env_factory=RoboCasaEnvFactory())``); tasks are grouped into the
skill families of :data:`TASK_FAMILIES`.
"""

from __future__ import annotations

import functools
import gzip
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType, ModuleType
from typing import Any, Protocol

import numpy as np

from sir_pyg import constants as c
from sir_pyg.data.hdf5 import DemoFileError, DemoReader
from sir_pyg.data.observation import CameraFrame, Observation
from sir_pyg.envs.make_env import MujocoInstabilityError, MujocoStability, ensure_gl_backend
from sir_pyg.envs.protocol import EnvSpec, StepResult, TaskInfo, resolve_task_names

__all__ = [
    "ATOMIC_TASKS",
    "DEFAULT_CAMERAS",
    "DOOR_FIXTURES",
    "RELEVANT_NODES",
    "ROBOCASA_INSTALL_HELP",
    "ROLLOUT_HORIZON",
    "TASK_FAMILIES",
    "TASK_K",
    "RoboCasaDemoReader",
    "RoboCasaEnv",
    "RoboCasaEnvFactory",
    "RoboCasaLeRobotReader",
    "SegmentationLabels",
    "StateRenderer",
    "node_label",
    "relevant_nodes",
    "require_robocasa",
    "task_k",
]

ROBOCASA_INSTALL_HELP = (
    "RoboCasa is not installed: it is not on PyPI. Install it from source "
    "(git clone https://github.com/robocasa/robocasa && pip install -e robocasa), download "
    "its kitchen assets (python robocasa/robocasa/scripts/download_kitchen_assets.py, "
    "5-10 GB) and run python robocasa/robocasa/scripts/setup_macros.py"
)

#: The fixed agent views and the wrist camera of RoboCasa's PandaMobile.
DEFAULT_CAMERAS: tuple[str, ...] = ("robot0_agentview_left", "robot0_agentview_right")

#: The 24 atomic tasks of RoboCasa v0.2 (the paper's benchmark), by group.
ATOMIC_TASKS: tuple[str, ...] = (
    "PnPCounterToCab",
    "PnPCabToCounter",
    "PnPCounterToSink",
    "PnPSinkToCounter",
    "PnPCounterToMicrowave",
    "PnPMicrowaveToCounter",
    "PnPCounterToStove",
    "PnPStoveToCounter",
    "OpenSingleDoor",
    "CloseSingleDoor",
    "OpenDoubleDoor",
    "CloseDoubleDoor",
    "OpenDrawer",
    "CloseDrawer",
    "TurnOnSinkFaucet",
    "TurnOffSinkFaucet",
    "TurnSinkSpout",
    "TurnOnStove",
    "TurnOffStove",
    "CoffeeSetupMug",
    "CoffeeServeMug",
    "CoffeePressButton",
    "TurnOnMicrowave",
    "TurnOffMicrowave",
)

#: The skill family of each atomic task (RoboCasa's grouping of its atomic tasks).
TASK_FAMILIES: dict[str, str] = {
    **{t: "pnp" for t in ATOMIC_TASKS if t.startswith("PnP")},
    **dict.fromkeys(
        ("OpenSingleDoor", "CloseSingleDoor", "OpenDoubleDoor", "CloseDoubleDoor"), "doors"
    ),
    **dict.fromkeys(("OpenDrawer", "CloseDrawer"), "drawers"),
    **dict.fromkeys(("TurnOnStove", "TurnOffStove"), "knobs"),
    **dict.fromkeys(("TurnOnSinkFaucet", "TurnOffSinkFaucet", "TurnSinkSpout"), "levers"),
    **dict.fromkeys(("CoffeePressButton", "TurnOnMicrowave", "TurnOffMicrowave"), "buttons"),
    **dict.fromkeys(("CoffeeSetupMug", "CoffeeServeMug"), "insertion"),
}
#: Default rollout horizon of every atomic task (control steps at 20 Hz). RoboCasa's Kitchen
#: leaves the horizon to the caller; 500 lies within the per-task horizons RoboCasa's v1
#: dataset registry gives its atomic tasks (200-700). Override with ``run(horizons=...)``.
ROLLOUT_HORIZON = 500

ROBOT_LABEL, GRIPPER_LABEL, BASE_LABEL = "PandaMobile", "PandaGripper", "OmronMobileBase"
_EMBODIMENT = frozenset((ROBOT_LABEL, GRIPPER_LABEL))

#: Instruction-relevant labels per task, without the door of the door tasks (added by
#: :func:`relevant_nodes` from the instruction). As in the authors' release.
RELEVANT_NODES: dict[str, frozenset[str]] = {
    **{
        t: _EMBODIMENT | {"HingeCabinet", "SingleCabinet", "Counter", "obj"}
        for t in ("PnPCounterToCab", "PnPCabToCounter")
    },
    **{
        f"PnP{a}{b}": _EMBODIMENT | {fixture, "Counter", "obj"}
        for fixture in ("Sink", "Microwave", "Stove")
        for a, b in (("CounterTo", fixture), (fixture, "ToCounter"))
    },
    **{
        t: _EMBODIMENT
        for t in ("OpenSingleDoor", "CloseSingleDoor", "OpenDoubleDoor", "CloseDoubleDoor")
    },
    **{t: _EMBODIMENT | {"Drawer", "Counter"} for t in ("OpenDrawer", "CloseDrawer")},
    **{
        t: _EMBODIMENT | {"Sink"}
        for t in ("TurnOnSinkFaucet", "TurnOffSinkFaucet", "TurnSinkSpout")
    },
    **{t: _EMBODIMENT | {"Stove"} for t in ("TurnOnStove", "TurnOffStove")},
    **{t: _EMBODIMENT | {"Microwave"} for t in ("TurnOnMicrowave", "TurnOffMicrowave")},
    "CoffeePressButton": _EMBODIMENT | {"CoffeeMachine"},
    **{
        t: _EMBODIMENT | {"Counter", "CoffeeMachine", "obj"}
        for t in ("CoffeeSetupMug", "CoffeeServeMug")
    },
}

#: Door tasks: the door fixture is named by the instruction ("open the cabinet doors").
DOOR_TASKS = frozenset(("OpenSingleDoor", "CloseSingleDoor", "OpenDoubleDoor", "CloseDoubleDoor"))
#: ``(fixture word, door word)`` of RoboCasa's door instructions → the fixture's label.
DOOR_FIXTURES: dict[tuple[str, str], str] = {
    ("microwave", "door"): "Microwave",
    ("cabinet", "door"): "SingleCabinet",
    ("cabinet", "doors"): "HingeCabinet",
    ("drawer", "doors"): "Drawer",
}
_DOOR_RE = re.compile(r"\b(microwave|cabinet|drawer)\s+(doors?)\b", re.IGNORECASE)

#: k per task: the number of relevant nodes (the door tasks count their door).
TASK_K: dict[str, int] = {
    t: len(nodes) + (1 if t in DOOR_TASKS else 0) for t, nodes in RELEVANT_NODES.items()
}

#: robosuite model classes → label (aliases of the robot across RoboCasa versions).
ROBOT_CLASS_LABELS: dict[str, str] = {
    "PandaMobile": ROBOT_LABEL,
    "PandaOmron": ROBOT_LABEL,
    "Panda": ROBOT_LABEL,
    "PandaGripper": GRIPPER_LABEL,
    "OmronMobileBase": BASE_LABEL,
}
#: Model classes of RoboCasa's task objects: these are labelled by instance name.
OBJECT_CLASSES = frozenset(("MJCFObject", "ObjaverseObject", "MujocoXMLObject", "MujocoObject"))


def _check_task(task: str) -> None:
    if task not in RELEVANT_NODES:
        raise ValueError(f"unknown RoboCasa atomic task {task!r}; choose from {list(ATOMIC_TASKS)}")


def task_k(task: str) -> int:
    """k of an atomic task (the number of its relevant nodes).

    Raises:
        ValueError: unknown task (lists the 24).
    """
    _check_task(task)
    return TASK_K[task]


def relevant_nodes(task: str, instruction: str | None = None) -> frozenset[str]:
    """The instruction-relevant node labels of ``task``.

    Args:
        task: an atomic task of :data:`ATOMIC_TASKS`.
        instruction: the episode's language (``ep_meta["lang"]``); needed by the door tasks,
            whose door (microwave, single or double cabinet, drawer) it names.

    Raises:
        ValueError: unknown task, or a door task whose instruction is missing or names no
            door of :data:`DOOR_FIXTURES`.
    """
    _check_task(task)
    nodes = RELEVANT_NODES[task]
    if task not in DOOR_TASKS:
        return nodes
    if not instruction:
        raise ValueError(f"{task}: the door to act on comes from the instruction; give it")
    m = _DOOR_RE.search(instruction)
    key = (m.group(1).lower(), m.group(2).lower()) if m else None
    if key not in DOOR_FIXTURES:
        raise ValueError(
            f"{task}: instruction {instruction!r} names no door of "
            f"{[' '.join(k) for k in DOOR_FIXTURES]}"
        )
    assert key is not None
    return nodes | {DOOR_FIXTURES[key]}


def node_label(instance: str, class_name: str) -> str:
    """The paper's node label of a robosuite model instance.

    Args:
        instance: the model's instance name (``MujocoModel.name``, e.g. ``"robot0"``,
            ``"obj"``, ``"counter_main_main_group"``).
        class_name: its Python class name (robosuite's ``classes_to_ids`` key, e.g.
            ``"PandaMobile"``, ``"MJCFObject"``, ``"Counter"``; for plain top-level bodies
            robosuite uses the body name).

    Returns:
        The robot/gripper/base label of :data:`ROBOT_CLASS_LABELS`; the instance name for
        task objects (:data:`OBJECT_CLASSES`); else the class name (fixtures).

    Raises:
        ValueError: an empty name.
    """
    if not instance or not class_name:
        raise ValueError(
            f"instance and class names must be non-empty, got {instance!r}, {class_name!r}"
        )
    if class_name in ROBOT_CLASS_LABELS:
        return ROBOT_CLASS_LABELS[class_name]
    if class_name in OBJECT_CLASSES:
        return instance
    return class_name


class SegmentationLabels:
    """Geom id → label id lookup table (labels merge instances of one class, as the authors'
    class-level segmentation does: two ``HingeCabinet`` instances are one node).

    Args:
        geom_instances: geom id → ``(instance name, class name)`` (robosuite's
            ``model.geom_ids_to_instances`` and ``geom_ids_to_classes``).
        ngeom: number of geoms of the MuJoCo model (default: ``max id + 1``).

    Attributes:
        names: labels in id order (id ``i + 1`` is ``names[i]``), sorted.
        lut: ``[ngeom + 1]`` int32; index ``g + 1`` holds geom ``g``'s label id.
    """

    def __init__(
        self, geom_instances: Mapping[int, tuple[str, str]], ngeom: int | None = None
    ) -> None:
        labels = {int(g): node_label(inst, cls) for g, (inst, cls) in geom_instances.items()}
        if any(g < 0 for g in labels):
            raise ValueError(f"geom ids must be >= 0, got {sorted(g for g in labels if g < 0)}")
        n = max(labels, default=-1) + 1 if ngeom is None else int(ngeom)
        if labels and max(labels) >= n:
            raise ValueError(f"geom id {max(labels)} is out of range for ngeom={n}")
        self.names: list[str] = sorted(set(labels.values()))
        ids = {name: i + 1 for i, name in enumerate(self.names)}
        self.lut = np.zeros(n + 1, dtype=np.int32)
        for g, name in labels.items():
            self.lut[g + 1] = ids[name]

    @property
    def id_to_name(self) -> dict[int, str]:
        """Label id (1..K) → label."""
        return {i + 1: n for i, n in enumerate(self.names)}

    def map(self, seg: np.ndarray, geom_type: int) -> np.ndarray:
        """``[H, W, 2]`` (objtype, objid) render → ``[H, W]`` int32 label ids (0: no geom).

        Args:
            seg: MuJoCo's segmentation render.
            geom_type: ``mujoco.mjtObj.mjOBJ_GEOM``.
        """
        seg = np.asarray(seg)
        if seg.ndim != 3 or seg.shape[-1] != 2:
            raise ValueError(f"segmentation render must be [H, W, 2], got {seg.shape}")
        geom = np.where(seg[..., 0] == geom_type, seg[..., 1], -1)
        geom = np.where(geom < len(self.lut) - 1, geom, -1)
        return self.lut[geom + 1]

    def __repr__(self) -> str:
        return f"SegmentationLabels({len(self.names)} labels, {len(self.lut) - 1} geoms)"


def require_robocasa() -> ModuleType:
    """Import RoboCasa (it registers its kitchen environments with robosuite).

    Raises:
        ImportError: RoboCasa is not installed (the message says how to install it).
    """
    try:
        import robocasa
    except ImportError as err:
        raise ImportError(ROBOCASA_INSTALL_HELP) from err
    module: ModuleType = robocasa
    return module


class StateRenderer(Protocol):
    """What re-renders a stored simulator state (implemented by :class:`RoboCasaEnv`)."""

    def render_state(
        self, model_xml: str, ep_meta: Mapping[str, Any], state: np.ndarray, task: str
    ) -> Observation:
        """The observation (all modalities) at ``state`` of the episode's kitchen."""
        ...


class RoboCasaEnv:
    """A RoboCasa kitchen task producing :class:`~sir_pyg.data.observation.Observation`
    with metric depth and label-level segmentation (RoboCasa's Kitchen passes none through:
    this wrapper renders geom segmentation through the simulator itself, like robosuite's
    camera segmentation, and maps it with :class:`SegmentationLabels`).

    Needs RoboCasa and its assets (see the module docstring); cannot run without them.
    Implements :class:`~sir_pyg.envs.protocol.RolloutEnv`.

    Args:
        task: an atomic task of :data:`ATOMIC_TASKS`.
        seed: the kitchen's seed (layout, style, objects, placements).
        cameras: cameras per observation (default: :data:`DEFAULT_CAMERAS`).
        image_size: ``S`` or ``(H, W)`` (default: 128).
        robot: RoboCasa's robot (default: ``"PandaMobile"``, as in v0.2).
        **kwargs: passed to ``robosuite.make``.

    Raises:
        ImportError: RoboCasa is not installed.
        ValueError: unknown task or a camera the kitchen lacks.
    """

    task: str

    def __init__(
        self,
        task: str,
        seed: int = 0,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        image_size: int | tuple[int, int] = 128,
        robot: str = "PandaMobile",
        **kwargs: Any,
    ) -> None:
        _check_task(task)
        require_robocasa()
        import robosuite

        self.task = task
        self.cameras = (cameras,) if isinstance(cameras, str) else tuple(cameras)
        hw = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        self.image_size = (int(hw[0]), int(hw[1]))
        kwargs.setdefault("has_renderer", False)
        kwargs.setdefault("has_offscreen_renderer", True)
        kwargs.setdefault("use_camera_obs", False)
        kwargs.setdefault("ignore_done", True)
        self.env = robosuite.make(task, robots=robot, seed=seed, **kwargs)
        self._labels: SegmentationLabels | None = None
        self._labels_model: object = None
        self._stability = MujocoStability()

    # -- task --------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        """The episode's language (``ep_meta["lang"]``)."""
        return str(self.env.get_ep_meta()[c.EP_META_LANG])

    @property
    def relevant(self) -> frozenset[str]:
        """Relevant labels of this episode present in the kitchen."""
        return relevant_nodes(self.task, self.instruction) & set(self.labels.names)

    def is_success(self) -> bool:
        """RoboCasa's success check."""
        return bool(self.env._check_success())

    @property
    def action_dim(self) -> int:
        """Action size of the robot's controller."""
        return int(self.env.action_dim)

    def reset(self, seed: int | None = None, observe: bool | None = None) -> Observation | None:
        """A new episode; its observation when ``observe`` (default: ``True``).

        ``seed`` restarts the random stream the kitchen is drawn from (robosuite's
        ``env.rng``; RoboCasa's hard reset rebuilds layout, style, objects and placements
        from it), so the same seed gives the same kitchen.
        """
        if seed is not None:
            self.env.rng = np.random.default_rng(seed)
        self.env.reset()
        self._stability.mark(self.env.sim)
        return self.observation() if observe is None or observe else None

    def step(self, action: np.ndarray, observe: bool | None = None) -> StepResult:
        """One control step; renders only when ``observe`` (default: ``True``).

        ``done`` when successful or at robosuite's horizon; ``info["success"]``.
        """
        _, reward, done, info = self.env.step(np.asarray(action, dtype=np.float64))
        success = self.is_success()
        return StepResult(
            self.observation() if observe is None or observe else None,
            float(reward),
            bool(done) or success,
            dict(info, success=success),
        )

    def instability(self, error: BaseException | None = None) -> MujocoInstabilityError | None:
        """MuJoCo's instability since the last reset or check
        (:class:`~sir_pyg.envs.make_env.MujocoStability`); with ``error`` (raised by
        :meth:`step`), whether it was one."""
        if error is not None:
            return self._stability.classify(error)
        return self._stability.check(self.env.sim)

    # -- rendering ---------------------------------------------------------------------
    @property
    def labels(self) -> SegmentationLabels:
        """The geom → label table of the current model (rebuilt when the model changes)."""
        model = self.env.sim.model._model
        if self._labels is None or self._labels_model is not model:
            task_model = self.env.model
            inst = task_model.geom_ids_to_instances
            cls = task_model.geom_ids_to_classes
            self._labels = SegmentationLabels(
                {int(g): (inst[g], cls[g]) for g in inst}, ngeom=int(model.ngeom)
            )
            self._labels_model = model
        return self._labels

    def _frame(self, camera: str) -> CameraFrame:
        import mujoco
        from robosuite.utils.camera_utils import get_real_depth_map

        sim = self.env.sim
        model, data = sim.model._model, sim.data._data
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            raise ValueError(f"the kitchen has no camera {camera!r}")
        h, w = self.image_size
        rgb, depth = sim.render(camera_name=camera, width=w, height=h, depth=True)
        seg = sim.render(camera_name=camera, width=w, height=h, segmentation=True)
        f = 0.5 * h / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2.0)
        K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = data.cam_xpos[cid]
        labels = self.labels.map(seg[::-1], int(mujoco.mjtObj.mjOBJ_GEOM))
        return CameraFrame(
            rgb=np.ascontiguousarray(rgb[::-1]),
            depth=np.ascontiguousarray(get_real_depth_map(sim, depth)[::-1], dtype=np.float32),
            segmentation=np.ascontiguousarray(labels),
            intrinsics=K,
            extrinsics=T,
        )

    def observation(self) -> Observation:
        """Render every camera at the current state."""
        return Observation(
            cameras={cam: self._frame(cam) for cam in self.cameras},
            id_to_name=self.labels.id_to_name,
            instruction=self.instruction,
            task=self.task,
            relevant=self.relevant,
        )

    def render_state(
        self, model_xml: str, ep_meta: Mapping[str, Any], state: np.ndarray, task: str
    ) -> Observation:
        """Rebuild a stored episode's kitchen (``model_file`` + ``ep_meta``), restore
        ``state`` and render it (RoboCasa's own playback procedure)."""
        if task != self.task:
            raise ValueError(f"this RoboCasaEnv runs {self.task!r}, the demo is of {task!r}")
        env = self.env
        if getattr(self, "_loaded_xml", None) != model_xml:
            env.set_ep_meta(dict(ep_meta))
            env.reset()
            env.reset_from_xml_string(env.edit_model_xml(model_xml))
            env.sim.reset()
            self._loaded_xml = model_xml
        env.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        env.sim.forward()
        return self.observation()

    def close(self) -> None:
        """Free the simulator."""
        self.env.close()

    def __repr__(self) -> str:
        cams = list(self.cameras)
        return f"RoboCasaEnv({self.task!r}, cameras={cams}, image_size={self.image_size})"


@functools.cache
def _robocasa_catalog() -> Mapping[str, TaskInfo]:
    return MappingProxyType(
        {
            t: TaskInfo(
                name=t,
                family=TASK_FAMILIES[t],
                instruction="",  # each kitchen words its own (ep_meta["lang"])
                relevant=RELEVANT_NODES[t],
                horizon=ROLLOUT_HORIZON,
            )
            for t in ATOMIC_TASKS
        }
    )


@dataclass(frozen=True)
class RoboCasaEnvFactory:
    """Makes :class:`RoboCasaEnv` kitchens for the rollout runner.

    Implements :class:`~sir_pyg.envs.protocol.EnvFactory` over :data:`ATOMIC_TASKS`
    (families :data:`TASK_FAMILIES`, horizon :data:`ROLLOUT_HORIZON`). RoboCasa places its
    own distractors (``use_distractors`` in ``env_kwargs``), so the only distractor count
    is ``0``. Records take each episode's instruction and relevant set from the kitchen.
    Making an environment needs RoboCasa (see the module docstring); describing the tasks
    does not.

    Args:
        robot: RoboCasa's robot. (default: ``"PandaMobile"``)
        env_kwargs: passed to ``robosuite.make`` through :class:`RoboCasaEnv`.
            (default: none)
    """

    robot: str = "PandaMobile"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)

    @property
    def tasks(self) -> Mapping[str, TaskInfo]:
        """The 24 atomic tasks (read-only)."""
        return _robocasa_catalog()

    @property
    def default_cameras(self) -> tuple[str, ...]:
        """:data:`DEFAULT_CAMERAS`."""
        return DEFAULT_CAMERAS

    @property
    def max_distractors(self) -> int:
        """``0``: the kitchen's distractors are RoboCasa's own."""
        return 0

    def resolve_tasks(self, names: str | Sequence[str], what: str = "tasks") -> list[str]:
        """Atomic tasks from task names, family names (:data:`TASK_FAMILIES`) and ``"all"``.

        Raises:
            ValueError: no name, or an unknown one.
        """
        return resolve_task_names(self.tasks, names, what)

    def distractor_names(self, count: int) -> list[str]:
        """``[]`` for ``count == 0``.

        Raises:
            ValueError: any other count.
        """
        if isinstance(count, bool) or count != 0:
            raise ValueError(
                f"distractors must be in 0..0 for RoboCasa (it places its own: "
                f"env_kwargs={{'use_distractors': True}}), got {count!r}"
            )
        return []

    def prepare(self) -> None:
        """Choose the headless GL backend before anything imports robosuite."""
        ensure_gl_backend()

    def __call__(self, spec: EnvSpec) -> RoboCasaEnv:
        """A :class:`RoboCasaEnv` of ``spec`` (the episode loop stops at its horizon).

        Raises:
            ImportError: RoboCasa is not installed.
            ValueError: a distractor count other than 0, or an unknown task.
        """
        self.distractor_names(spec.distractors)
        return RoboCasaEnv(
            spec.task,
            seed=0,
            cameras=spec.cameras or DEFAULT_CAMERAS,
            image_size=spec.image_size,
            robot=self.robot,
            **dict(self.env_kwargs),
        )


def _re_render_error(where: str) -> DemoFileError:
    return DemoFileError(
        f"{where}: RoboCasa datasets hold RGB only; depth and segmentation must be re-rendered "
        "from the stored states: pass renderer=RoboCasaEnv(task) (needs RoboCasa and its "
        "assets, see sir_pyg.envs.robocasa)"
    )


class RoboCasaDemoReader:
    """A RoboCasa v0.2 robomimic HDF5 file (one task) read into the observation contract.

    Wraps :class:`~sir_pyg.data.hdf5.DemoReader` (which detects RGB-only files).

    Args:
        path: the HDF5 file.
        task: the atomic task (default: ``env_args["env_name"]`` of the file).

    Raises:
        DemoFileError: no ``env_name`` and no ``task``, or a task not of the 24.
    """

    def __init__(self, path: str | os.PathLike[str], task: str | None = None) -> None:
        self.reader = DemoReader(path)
        self.path = self.reader.path
        env = self.reader.env_args or {}
        name = task or env.get("env_name")
        if not isinstance(name, str) or name not in RELEVANT_NODES:
            self.reader.close()
            raise DemoFileError(
                f"{self.path}: task {name!r} (argument or data.attrs['env_args']['env_name']) "
                f"is not a RoboCasa atomic task; choose from {list(ATOMIC_TASKS)}"
            )
        self.task = name

    @property
    def demo_keys(self) -> tuple[str, ...]:
        return self.reader.demo_keys

    def __len__(self) -> int:
        return len(self.reader)

    def instruction(self, demo: str) -> str:
        """The demo's ``ep_meta["lang"]``."""
        return self.reader.episode_meta(demo).instruction

    def relevant(self, demo: str) -> frozenset[str]:
        """Relevant labels of the demo (door tasks: from its instruction)."""
        return relevant_nodes(self.task, self.instruction(demo))

    def k(self) -> int:
        return task_k(self.task)

    def actions(self, demo: str) -> np.ndarray:
        return self.reader.actions(demo)

    def states(self, demo: str) -> np.ndarray:
        return self.reader.states(demo)

    def cameras(self, demo: str) -> tuple[str, ...]:
        return self.reader.cameras(demo)

    def rgb(self, demo: str, t: int, camera: str) -> np.ndarray:
        """The stored ``[H, W, 3]`` uint8 image of ``camera`` at step ``t`` (top row first)."""
        key = f"{c.HDF5_OBS}/{camera}{c.OBS_RGB_SUFFIX}"
        shape = self.reader.dataset_shape(demo, key)
        if shape is None:
            raise DemoFileError(
                f"{self.path}: {demo} has no '{key}' (cameras {self.cameras(demo)})"
            )
        if len(shape) != 4 or shape[-1] != 3:
            raise DemoFileError(
                f"{self.path}: {demo} '{key}' must be [T, H, W, 3], got {list(shape)}"
            )
        T = shape[0]
        if not -T <= t < T:
            raise IndexError(f"{self.path}: {demo} step {t} out of range (it has {T} steps)")
        # DemoReader's dataset accessor reads only step t (it names file, demo and key)
        return np.asarray(self.reader._dataset(demo, key)[t], dtype=np.uint8)

    def model_xml(self, demo: str) -> str:
        """The demo's ``model_file`` attribute (the kitchen's MJCF)."""
        group = self.reader._group(demo)
        if "model_file" not in group.attrs:
            raise DemoFileError(f"{self.path}: {demo} has no 'model_file' attribute (kitchen MJCF)")
        value = group.attrs["model_file"]
        return value.decode("utf-8") if isinstance(value, bytes) else str(value)

    def observation(self, demo: str, t: int, renderer: StateRenderer | None = None) -> Observation:
        """Step ``t`` of ``demo`` with every modality.

        Files with depth/segmentation (written by :class:`~sir_pyg.data.hdf5.DemoWriter`)
        are read as they are; RoboCasa's RGB-only files are re-rendered from ``states[t]``
        by ``renderer``.

        Raises:
            DemoFileError: RGB-only file and no ``renderer`` (says to re-render with
                :class:`RoboCasaEnv`), or a missing key.
        """
        if self.reader.has_scene_graph_keys(demo):
            return self.reader.observation(demo, t)
        if renderer is None:
            raise _re_render_error(f"{self.path} {demo}")
        states = self.states(demo)
        if not -len(states) <= t < len(states):
            raise IndexError(
                f"{self.path}: {demo} step {t} out of range (it has {len(states)} steps)"
            )
        meta = self.reader.episode_meta(demo).raw
        return renderer.render_state(self.model_xml(demo), meta, states[t], self.task)

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> RoboCasaDemoReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RoboCasaDemoReader({self.path!r}, task={self.task!r}, demos={len(self)})"


# --- RoboCasa v1 (LeRobot) -------------------------------------------------------------------

VIDEO_KEY_PREFIX = "observation.images."


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (LeRobot v2.x metadata)")
    rows = []
    for i, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} line {i + 1}: not JSON ({err})") from err
        if not isinstance(row, dict):
            raise ValueError(f"{path} line {i + 1}: expected a JSON object")
        rows.append(row)
    return rows


class RoboCasaLeRobotReader:
    """A RoboCasa v1 dataset in LeRobot format (v2.x layout, see the module docstring).

    Args:
        root: the dataset directory (holding ``meta/``, ``data/``, ``videos/``, ``extras/``).
        task: the atomic task (default: ``extras/dataset_meta.json``'s ``env_args.env_name``).

    Raises:
        FileNotFoundError: ``meta/info.json`` or ``meta/episodes.jsonl`` missing.
        ValueError: a LeRobot v3.0 dataset, malformed metadata, or an unknown task.
    """

    def __init__(self, root: str | os.PathLike[str], task: str | None = None) -> None:
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise FileNotFoundError(f"{info_path}: missing; is {self.root} a LeRobot dataset?")
        try:
            self.info: dict[str, Any] = json.loads(info_path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{info_path}: not JSON ({err})") from err
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v2"):
            raise ValueError(
                f"{info_path}: codebase_version {version!r}; only the LeRobot v2.x layout "
                "(one parquet and one video per episode) is supported"
            )
        for key in ("data_path", "features"):
            if key not in self.info:
                raise ValueError(f"{info_path}: no {key!r}")
        self.chunks_size = int(self.info.get("chunks_size", 1000))
        self.episodes = {
            int(row["episode_index"]): row
            for row in _read_jsonl(self.root / "meta" / "episodes.jsonl")
        }
        tasks_path = self.root / "meta" / "tasks.jsonl"
        self.tasks = (
            {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(tasks_path)}
            if tasks_path.is_file()
            else {}
        )
        dataset_meta = self._json(self.root / "extras" / "dataset_meta.json", required=False)
        env_args = dataset_meta.get("env_args", {}) if dataset_meta else {}
        name = task or (env_args.get("env_name") if isinstance(env_args, dict) else None)
        if name is not None and name not in RELEVANT_NODES:
            raise ValueError(f"{self.root}: task {name!r} is not a RoboCasa atomic task")
        self.task: str | None = name

    @staticmethod
    def _json(path: Path, required: bool = True) -> dict[str, Any]:
        if not path.is_file():
            if required:
                raise FileNotFoundError(f"{path}: missing")
            return {}
        try:
            value = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not JSON ({err})") from err
        if not isinstance(value, dict):
            raise ValueError(f"{path}: expected a JSON object")
        return value

    @property
    def fps(self) -> float:
        return float(self.info.get("fps", 20))

    @property
    def video_keys(self) -> tuple[str, ...]:
        """Feature names stored as video (``observation.images.<camera>``)."""
        return tuple(k for k, v in self.info["features"].items() if v.get("dtype") == "video")

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names (video keys without ``observation.images.``)."""
        return tuple(k.removeprefix(VIDEO_KEY_PREFIX) for k in self.video_keys)

    def _check_episode(self, episode: int) -> dict[str, Any]:
        if episode not in self.episodes:
            raise KeyError(
                f"{self.root}: no episode {episode} (it has {len(self.episodes)}: "
                f"{sorted(self.episodes)[:5]}...)"
            )
        return self.episodes[episode]

    def data_path(self, episode: int) -> Path:
        """The episode's parquet file (from ``info.json``'s ``data_path`` template)."""
        self._check_episode(episode)
        chunk = episode // self.chunks_size
        return self.root / str(self.info["data_path"]).format(
            episode_chunk=chunk, episode_index=episode
        )

    def video_path(self, episode: int, camera: str) -> Path:
        """The episode's video of ``camera`` (from the ``video_path`` template)."""
        self._check_episode(episode)
        if camera not in self.cameras:
            raise ValueError(f"{self.root}: no camera {camera!r}; have {list(self.cameras)}")
        if "video_path" not in self.info:
            raise ValueError(f"{self.root}/meta/info.json: no 'video_path'")
        return self.root / str(self.info["video_path"]).format(
            episode_chunk=episode // self.chunks_size,
            episode_index=episode,
            video_key=VIDEO_KEY_PREFIX + camera,
        )

    def extras_dir(self, episode: int) -> Path:
        self._check_episode(episode)
        return self.root / "extras" / f"episode_{episode:06d}"

    def ep_meta(self, episode: int) -> dict[str, Any]:
        """``extras/episode_N/ep_meta.json``."""
        return self._json(self.extras_dir(episode) / "ep_meta.json")

    def instruction(self, episode: int) -> str:
        """``ep_meta["lang"]``, else the episode's first task string."""
        meta = self._json(self.extras_dir(episode) / "ep_meta.json", required=False)
        lang = meta.get(c.EP_META_LANG)
        if isinstance(lang, str) and lang.strip():
            return lang
        tasks = self.episodes[episode].get("tasks") or []
        if tasks and isinstance(tasks[0], str):
            return tasks[0]
        raise ValueError(
            f"{self.root}: episode {episode} has no instruction (ep_meta lang / tasks)"
        )

    def relevant(self, episode: int) -> frozenset[str]:
        if self.task is None:
            raise ValueError(f"{self.root}: unknown task; pass task=...")
        return relevant_nodes(self.task, self.instruction(episode))

    def states(self, episode: int) -> np.ndarray:
        """``[T, S]`` simulator states (``extras/episode_N/states.npz``)."""
        path = self.extras_dir(episode) / "states.npz"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing (needed to re-render)")
        with np.load(path) as data:
            if "states" not in data:
                raise ValueError(f"{path}: no 'states' array (has {list(data.keys())})")
            return np.asarray(data["states"], dtype=np.float64)

    def model_xml(self, episode: int) -> str:
        """The kitchen's MJCF (``extras/episode_N/model.xml.gz``)."""
        path = self.extras_dir(episode) / "model.xml.gz"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing (needed to re-render)")
        with gzip.open(path, "rb") as f:
            return f.read().decode("utf-8")

    def table(self, episode: int, columns: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Columns of the episode's parquet file as arrays (needs ``pyarrow``)."""
        try:
            import pyarrow.parquet as pq  # type: ignore[import-not-found,unused-ignore]
        except ImportError as err:
            raise ImportError(
                "reading LeRobot parquet files needs pyarrow: pip install pyarrow"
            ) from err
        path = self.data_path(episode)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing")
        tab = pq.read_table(path, columns=list(columns) if columns is not None else None)
        return {name: np.asarray(tab.column(name).to_pylist()) for name in tab.column_names}

    def actions(self, episode: int) -> np.ndarray:
        """``[T, Da]`` actions (the ``action`` column, LeRobot's order)."""
        return np.asarray(self.table(episode, ["action"])["action"], dtype=np.float32)

    def frames(self, episode: int, camera: str) -> np.ndarray:
        """``[T, H, W, 3]`` uint8 RGB frames of ``camera`` (needs OpenCV)."""
        try:
            import cv2
        except ImportError as err:
            raise ImportError(
                "decoding LeRobot videos needs OpenCV: pip install opencv-python-headless"
            ) from err
        path = self.video_path(episode, camera)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing")
        cap = cv2.VideoCapture(str(path))
        out = []
        try:
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                out.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        finally:
            cap.release()
        if not out:
            raise ValueError(f"{path}: no frame could be decoded (codec not supported by OpenCV?)")
        return np.stack(out)

    def observation(
        self, episode: int, t: int, renderer: StateRenderer | None = None
    ) -> Observation:
        """Step ``t`` re-rendered from the stored state (the videos hold RGB only).

        Raises:
            DemoFileError: no ``renderer`` (says to use :class:`RoboCasaEnv`).
            IndexError: ``t`` out of range.
        """
        if renderer is None:
            raise _re_render_error(f"{self.root} episode {episode}")
        if self.task is None:
            raise ValueError(f"{self.root}: unknown task; pass task=...")
        states = self.states(episode)
        if not -len(states) <= t < len(states):
            raise IndexError(
                f"{self.root}: episode {episode} step {t} out of range ({len(states)} steps)"
            )
        return renderer.render_state(
            self.model_xml(episode), self.ep_meta(episode), states[t], self.task
        )

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return (
            f"RoboCasaLeRobotReader({str(self.root)!r}, task={self.task!r}, episodes={len(self)})"
        )
