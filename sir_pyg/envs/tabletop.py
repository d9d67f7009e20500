"""A robosuite tabletop scene: a Panda on a table among coloured primitive objects.

:class:`TabletopEnv` adapts the structure of robosuite's ``Lift`` to several named objects
(:class:`ObjectSpec`), placed without overlaps by robosuite's ``UniformRandomSampler``
(seeded through robosuite's ``seed``), optional distractor objects placed after them
(:meth:`TabletopEnv.place_distractors`: no overlaps, clear of the instructed objects and
marks), and two fixed cameras left and right of the table
(:data:`FIXED_CAMERAS`). Rendering is done here, not through robosuite's observables, so an
observation costs render time only when one is asked for (:meth:`TabletopEnv.render_frames`):

- RGB and depth in one pass, geom-level segmentation in a second pass;
- images flipped to top row first; depth converted to metric z-depth (metres);
- geom ids mapped to instance ids with a numpy lookup table built once per model
  (:class:`SegmentationTable`): each object's geoms → the object's name, the arm (and its
  mount) → ``"robot"``, the gripper → ``"gripper"``, the table → ``"table"``, each marked
  region (:class:`MarkSpec`, visual only) → its name; floor and walls
  → background ``0`` unless ``floor_as_node=True`` (then ``"floor"``);
- multisampling, shadows and reflections off.

Import this module only after ``MUJOCO_GL`` is set (:func:`sir_pyg.envs.make_env.make_env`
does that).
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import MujocoObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.camera_utils import get_real_depth_map
from robosuite.utils.mjcf_utils import new_body, new_geom
from robosuite.utils.placement_samplers import UniformRandomSampler

from sir_pyg.envs.scene import (
    CAMERA_FOVY,
    DISTRACTOR_CLEARANCE,
    DISTRACTOR_GAP,
    DISTRACTOR_RANGE,
    FIXED_CAMERAS,
    FLOOR,
    GRIPPER,
    ROBOT,
    SCENE_OBJECTS,
    TABLE,
    MarkSpec,
    ObjectSpec,
)

#: Candidate positions drawn per distractor before :class:`DistractorPlacementError`.
DISTRACTOR_CANDIDATES = 4096


class DistractorPlacementError(ValueError):
    """The distractors do not fit on the table (no overlap, clear of the task)."""


def look_at_quat(pos: Sequence[float], target: Sequence[float]) -> np.ndarray:
    """MuJoCo camera quaternion ``(w, x, y, z)`` at ``pos`` looking at ``target``.

    MuJoCo cameras look down their −z axis with +y up.
    """
    p, t = np.asarray(pos, dtype=np.float64), np.asarray(target, dtype=np.float64)
    forward = (t - p) / np.linalg.norm(t - p)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rot = np.stack([right, up, -forward], axis=1)  # columns: camera x, y, z in world
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    return quat


class SegmentationTable:
    """Geom id → contiguous instance id lookup, built once per MuJoCo model.

    Attributes:
        names: instance names in id order (id ``i + 1`` is ``names[i]``).
        lut: ``[ngeom + 1]`` int32; index ``g + 1`` holds geom ``g``'s instance id
            (index 0 is for "no geom", i.e. background).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        objects: Sequence[MujocoObject],
        floor_as_node: bool,
        marks: Sequence[str] = (),
    ) -> None:
        obj_roots = {
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, o.root_body): o.name for o in objects
        }
        table_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "table")
        self.names: list[str] = [ROBOT, GRIPPER, TABLE] + [o.name for o in objects] + list(marks)
        mark_set = set(marks)
        if floor_as_node:
            self.names.append(FLOOR)
        ids = {n: i + 1 for i, n in enumerate(self.names)}
        lut = np.zeros(model.ngeom + 1, dtype=np.int32)
        for g in range(model.ngeom):
            body = int(model.geom_bodyid[g])
            root = int(model.body_rootid[body])
            bname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or ""
            name: str | None
            if root in obj_roots:
                name = obj_roots[root]
            elif bname in mark_set:
                name = bname
            elif bname.startswith("gripper"):
                name = GRIPPER
            elif bname.startswith("robot") or "mount" in bname:
                name = ROBOT
            elif root == table_body or bname.startswith("table"):
                name = TABLE
            elif body == 0:
                name = FLOOR if floor_as_node else None
            else:
                name = None
            lut[g + 1] = ids[name] if name is not None else 0
        self.lut = lut

    @property
    def id_to_name(self) -> dict[int, str]:
        """Instance id (1..K) → name."""
        return {i + 1: n for i, n in enumerate(self.names)}

    def map(self, seg: np.ndarray) -> np.ndarray:
        """``[H, W, 2]`` (objtype, objid) render → ``[H, W]`` int32 instance ids."""
        geom = np.where(seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 1], -1)
        return self.lut[geom + 1]


class TabletopEnv(ManipulationEnv):
    """A Panda on a table with named primitive objects and left/right fixed cameras.

    Args:
        objects: the objects to place (names must be unique).
        placement_range: ``(x_half, y_half)`` of the placement region around the table
            centre, metres.
        floor_as_node: give floor and walls the instance name ``"floor"`` (default:
            background ``0``).
        marks: flat visual-only target regions on the table (default: none).
        distractors: extra objects placed after ``objects`` (default: none), see
            :meth:`place_distractors`.
        keep_clear: names of the instructed objects and marks the distractors keep
            ``distractor_clearance`` away from (default: none).
        distractor_range: ``(x_half, y_half)`` of the distractors' region around the table
            centre, metres (default: :data:`~sir_pyg.envs.scene.DISTRACTOR_RANGE`).
        distractor_gap: minimum gap between a distractor's footprint and any other object
            or mark, metres (default: :data:`~sir_pyg.envs.scene.DISTRACTOR_GAP`).
        distractor_clearance: minimum gap between a distractor's footprint and a
            ``keep_clear`` object or mark, metres (default:
            :data:`~sir_pyg.envs.scene.DISTRACTOR_CLEARANCE`).
        seed: robosuite's seed (placements and robot initialisation noise).
        **kwargs: passed to :class:`ManipulationEnv` (robots default to ``"Panda"``).

    Raises:
        ValueError: duplicate names, or a ``keep_clear`` name that is no object or mark.
        DistractorPlacementError: the distractors do not fit (raised by a reset).
    """

    def __init__(
        self,
        objects: Sequence[ObjectSpec] = SCENE_OBJECTS,
        placement_range: tuple[float, float] = (0.16, 0.22),
        floor_as_node: bool = False,
        table_full_size: tuple[float, float, float] = (0.8, 0.8, 0.05),
        marks: Sequence[MarkSpec] = (),
        distractors: Sequence[ObjectSpec] = (),
        keep_clear: Sequence[str] = (),
        distractor_range: tuple[float, float] = DISTRACTOR_RANGE,
        distractor_gap: float = DISTRACTOR_GAP,
        distractor_clearance: float = DISTRACTOR_CLEARANCE,
        seed: int | None = None,
        **kwargs: object,
    ) -> None:
        names = [o.name for o in (*objects, *distractors)]
        if len(set(names)) != len(names):
            raise ValueError(f"object and distractor names must be unique, got {names}")
        self.n_scene_objects = len(objects)
        self.object_specs = (*objects, *distractors)
        self.mark_specs = tuple(marks)
        if len({m.name for m in self.mark_specs} | set(names)) != len(names) + len(marks):
            raise ValueError(f"mark names must be unique and differ from the objects': {marks}")
        unknown = sorted(set(keep_clear) - set(names) - {m.name for m in self.mark_specs})
        if unknown:
            raise ValueError(
                f"keep_clear names {unknown} are no object or mark of this scene "
                f"(objects {names}, marks {[m.name for m in self.mark_specs]})"
            )
        if min(distractor_range) <= 0 or distractor_gap < 0 or distractor_clearance < 0:
            raise ValueError(
                f"distractor_range must be positive and the gaps >= 0, got {distractor_range}, "
                f"gap={distractor_gap}, clearance={distractor_clearance}"
            )
        self.keep_clear = frozenset(keep_clear)
        self.distractor_range = distractor_range
        self.distractor_gap = distractor_gap
        self.distractor_clearance = distractor_clearance
        self.placement_range = placement_range
        self.floor_as_node = floor_as_node
        self.table_full_size = table_full_size
        self.table_offset = np.array((0.0, 0.0, 0.8))
        self._seg_table: SegmentationTable | None = None
        self._seg_model: object = None
        kwargs.setdefault("robots", "Panda")
        kwargs.setdefault("hard_reset", False)
        kwargs.setdefault("use_camera_obs", False)
        super().__init__(seed=seed, **kwargs)

    # -- model -------------------------------------------------------------------------
    def _load_model(self) -> None:
        super()._load_model()
        robot = self.robots[0]
        robot.robot_model.set_base_xpos(
            robot.robot_model.base_xpos_offset["table"](self.table_full_size[0])
        )
        arena = TableArena(
            table_full_size=self.table_full_size,
            table_friction=(1.0, 5e-3, 1e-4),
            table_offset=self.table_offset,
        )
        arena.set_origin([0, 0, 0])
        for cam, (pos, target) in FIXED_CAMERAS.items():
            arena.set_camera(cam, pos, look_at_quat(pos, target), {"fovy": f"{CAMERA_FOVY:g}"})
        for mark in self.mark_specs:
            half = mark.half_size
            body = new_body(
                name=mark.name,
                pos=(
                    self.table_offset[0] + mark.center[0],
                    self.table_offset[1] + mark.center[1],
                    self.table_offset[2] + 0.0005,
                ),
            )
            body.append(
                new_geom(
                    name=f"{mark.name}_g0",
                    type="box",
                    size=(half, half, 0.0005),
                    group=1,
                    rgba=mark.rgba,
                    contype=0,
                    conaffinity=0,
                )
            )
            arena.worldbody.append(body)
        self.objects = [spec.build() for spec in self.object_specs]
        self.placement_initializer = UniformRandomSampler(
            name="ObjectSampler",
            mujoco_objects=self.objects[: self.n_scene_objects],
            x_range=[-self.placement_range[0], self.placement_range[0]],
            y_range=[-self.placement_range[1], self.placement_range[1]],
            rotation=None,
            rotation_axis="z",
            ensure_object_boundary_in_range=True,
            ensure_valid_placement=True,
            reference_pos=self.table_offset,
            z_offset=0.002,
            rng=self.rng,
        )
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[r.robot_model for r in self.robots],
            mujoco_objects=self.objects,
        )

    def _initialize_sim(self, xml_string: str | None = None) -> None:
        super()._initialize_sim(xml_string)
        self.sim.model._model.vis.quality.offsamples = 0  # no multisampling

    def _setup_references(self) -> None:
        super()._setup_references()
        self.object_body_ids = {
            o.name: self.sim.model.body_name2id(o.root_body) for o in self.objects
        }

    def _reset_internal(self) -> None:
        super()._reset_internal()
        if not self.deterministic_reset:
            placed = list(self.placement_initializer.sample().values())
            xy = {obj.name: np.asarray(pos[:2]) for pos, _, obj in placed}
            placed += self.place_distractors(xy)
            for pos, quat, obj in placed:
                self.sim.data.set_joint_qpos(
                    obj.joints[0], np.concatenate([np.asarray(pos), np.asarray(quat)])
                )

    def place_distractors(
        self, placed: dict[str, np.ndarray]
    ) -> list[tuple[np.ndarray, np.ndarray, MujocoObject]]:
        """Positions ``(pos, quat wxyz, object)`` of the distractors, drawn from ``self.rng``.

        Each distractor in turn takes the first of up to :data:`DISTRACTOR_CANDIDATES`
        uniform candidates in ``distractor_range`` (footprint inside it) whose footprint
        keeps ``distractor_gap`` from every placed object and every mark, and
        ``distractor_clearance`` from the ``keep_clear`` objects and marks (the instructed
        ones); its yaw is uniform. Deterministic given the random stream, so by seed.

        Args:
            placed: world ``(x, y)`` of the objects placed so far, by name.

        Raises:
            DistractorPlacementError: no candidate fits (names the distractor, how many
                were placed and the region).
        """
        distractors = list(zip(self.object_specs, self.objects))[self.n_scene_objects :]
        if not distractors:
            return []
        centre = self.table_offset[:2]
        half = np.asarray(self.distractor_range, dtype=np.float64)
        discs = [
            (xy, self.spec(n).horizontal_radius, n in self.keep_clear) for n, xy in placed.items()
        ]
        squares = [
            (centre + np.asarray(m.center), m.half_size, m.name in self.keep_clear)
            for m in self.mark_specs
        ]
        out = []
        for k, (spec, obj) in enumerate(distractors):
            r = spec.horizontal_radius
            lo, hi = centre - half + r, centre + half - r
            if np.any(hi < lo):  # the region is narrower than the distractor
                cand, ok = np.zeros((1, 2)), np.zeros(1, dtype=bool)
            else:
                cand = self.rng.uniform(lo, hi, size=(DISTRACTOR_CANDIDATES, 2))
                ok = np.ones(len(cand), dtype=bool)
            for xy, r_o, clear in discs:
                gap = self.distractor_clearance if clear else self.distractor_gap
                ok &= np.linalg.norm(cand - xy, axis=1) >= r + r_o + gap
            for c, h, clear in squares:
                gap = self.distractor_clearance if clear else self.distractor_gap
                d = np.maximum(np.abs(cand - c) - h, 0.0)
                ok &= np.linalg.norm(d, axis=1) >= r + gap
            if not ok.any():
                raise DistractorPlacementError(
                    f"distractor {spec.name!r} ({k + 1} of {len(distractors)}) does not fit on "
                    f"the table: none of {DISTRACTOR_CANDIDATES} candidates in the region "
                    f"±{half[0]:.2f} × ±{half[1]:.2f} m keeps {self.distractor_gap} m from the "
                    f"other objects and marks and {self.distractor_clearance} m from "
                    f"{sorted(self.keep_clear)}; use fewer distractors"
                )
            xy = cand[int(np.argmax(ok))]
            yaw = float(self.rng.uniform(0.0, 2.0 * np.pi))
            z = self.table_offset[2] + 0.002 - float(obj.bottom_offset[-1])
            quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            out.append((np.array([xy[0], xy[1], z]), quat, obj))
            discs.append((xy, r, False))
        return out

    def reseed(self, seed: int) -> None:
        """Restart the random stream of placements and robot noise from ``seed``."""
        self.rng = np.random.default_rng(seed)
        self.placement_initializer.rng = self.rng

    def reward(self, action: object = None) -> float:
        """Sparse reward: always 0 here; tasks define success (:mod:`sir_pyg.envs.tasks`)."""
        return 0.0

    # -- state -------------------------------------------------------------------------
    @property
    def table_height(self) -> float:
        """World z of the table top."""
        return float(self.table_offset[2])

    def object_pos(self, name: str) -> np.ndarray:
        """World position of an object's body."""
        return np.array(self.sim.data.body_xpos[self.object_body_ids[name]])

    def object_quat(self, name: str) -> np.ndarray:
        """World orientation ``(w, x, y, z)`` of an object's body."""
        return np.array(self.sim.data.body_xquat[self.object_body_ids[name]])

    def mark(self, name: str) -> MarkSpec:
        """The :class:`MarkSpec` of a marked region."""
        for m in self.mark_specs:
            if m.name == name:
                return m
        raise KeyError(name)

    def mark_center(self, name: str) -> np.ndarray:
        """World ``(x, y, z)`` of a mark's centre on the table top."""
        c = self.mark(name).center
        return self.table_offset + np.array([c[0], c[1], 0.0])

    def gripper_touches(self, name: str) -> bool:
        """Whether any gripper geom is in contact with the object ``name``."""
        obj = next(o for o in self.objects if o.name == name)
        return bool(self.check_contact(self.robots[0].gripper, obj))

    def spec(self, name: str) -> ObjectSpec:
        """The :class:`ObjectSpec` of an object."""
        for s in self.object_specs:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def eef_pos(self) -> np.ndarray:
        """World position of the gripper's grip site."""
        robot = self.robots[0]
        return np.array(self.sim.data.site_xpos[robot.eef_site_id[robot.arms[0]]])

    @property
    def gripper_qpos(self) -> np.ndarray:
        """Finger joint positions."""
        robot = self.robots[0]
        idx = robot._ref_gripper_joint_pos_indexes[robot.arms[0]]
        return np.array(self.sim.data.qpos[idx])

    # -- rendering ---------------------------------------------------------------------
    @property
    def segmentation_table(self) -> SegmentationTable:
        """The geom → instance table of the current model (rebuilt after a hard reset)."""
        model = self.sim.model._model
        if self._seg_table is None or self._seg_model is not model:
            self._seg_table = SegmentationTable(
                model, self.objects, self.floor_as_node, [m.name for m in self.mark_specs]
            )
            self._seg_model = model
        return self._seg_table

    def camera_exists(self, camera: str) -> bool:
        """Whether the model has a camera of that name."""
        return mujoco.mj_name2id(self.sim.model._model, mujoco.mjtObj.mjOBJ_CAMERA, camera) >= 0

    def camera_matrices(
        self, camera: str, height: int, width: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(K, T)``: intrinsics of the top-row-first image and the camera-to-world
        transform in the OpenCV camera frame."""
        model, data = self.sim.model._model, self.sim.data._data
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        f = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2.0)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0, 0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = data.cam_xpos[cid]
        return K, T

    def make_render_context_current(self) -> bool:
        """Make this env's offscreen GL context the thread's current one; ``False`` when it
        has no renderer.

        robosuite makes a context current only when it creates it, renders into whichever
        is current, and frees a closing env's GL objects in whichever is current (then
        releases it). With several envs in one process, each must therefore be made current
        before it renders and before it closes: otherwise closing one env deletes the
        framebuffers of another, which then renders garbage (depth outside [0, 1],
        robosuite's assertion; measured with EGL).
        """
        ctx = None if self.sim is None else self.sim._render_context_offscreen
        if ctx is None:
            return False
        ctx.gl_ctx.make_current()
        return True

    def _tune_render_context(self) -> None:
        if not self.make_render_context_current():
            raise RuntimeError("this environment was created without an offscreen renderer")
        ctx = self.sim._render_context_offscreen
        flags = ctx.scn.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        ctx.vopt.sitegroup[:] = 0  # sites (grip markers) would occlude in segmentation

    def render_view(
        self, camera: str, height: int, width: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(rgb uint8 [H,W,3], depth float32 metres [H,W], instance ids int32 [H,W])``,
        top row first."""
        self._tune_render_context()
        rgb, depth = self.sim.render(camera_name=camera, width=width, height=height, depth=True)
        seg = self.sim.render(camera_name=camera, width=width, height=height, segmentation=True)
        depth_m = get_real_depth_map(self.sim, depth)
        return (
            np.ascontiguousarray(rgb[::-1]),
            np.ascontiguousarray(depth_m[::-1], dtype=np.float32),
            np.ascontiguousarray(self.segmentation_table.map(seg[::-1])),
        )
