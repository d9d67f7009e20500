"""The observation contract: what one control step of any environment hands to sir_pyg.

Simulators (the embedded robosuite suite, the RoboCasa adapter) and dataset readers produce
:class:`Observation` objects; the scene-graph transforms consume them. Everything is numpy so
environments need not import torch. :func:`validate_observation` is the one place the
contract is checked; each violation raises :class:`ObservationError` naming the camera,
the field, the expected and the actual value.

Conventions:

- images are top row first (the OpenCV convention; flip MuJoCo's bottom-up renders);
- ``depth`` is metric (metres along the camera's optical axis, i.e. z-depth, not ray
  length); ``0``, negative or non-finite values mark invalid pixels only when
  :func:`validate_observation` is told to allow them (``allow_invalid_depth``);
- ``segmentation`` holds instance ids; ``0`` is background (no node), every other id that
  appears must be in ``id_to_name``; ``None`` where the camera has none (a real RGB-D
  camera), accepted only when :func:`validate_observation` is told so
  (``require_segmentation=False``, as the segmenter's transform does);
- ``intrinsics`` is the 3×3 pinhole matrix ``K`` of the image as stored (after flipping);
- ``extrinsics`` is the 4×4 camera-to-world transform in the OpenCV camera frame
  (x right, y down, z forward): a pixel ``(u, v)`` with depth ``d`` is at
  ``X_world = T[:3, :3] @ (d · K⁻¹ [u, v, 1]ᵀ) + T[:3, 3]``. MuJoCo/OpenGL cameras look
  down −z with y up: multiply their camera-to-world rotation by ``diag(1, −1, −1)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from sir_pyg import constants as c

_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


class ObservationError(ValueError):
    """An observation that breaks the contract (the message names camera and field)."""


@dataclass(frozen=True)
class CameraFrame:
    """One camera's images at one step.

    Attributes:
        rgb: ``[H, W, 3]`` uint8, top row first.
        depth: ``[H, W]`` float32 metric z-depth in metres.
        segmentation: ``[H, W]`` integer instance ids (0 = background), or ``None`` where
            the camera has no instance segmentation (see :func:`validate_observation`).
        intrinsics: ``[3, 3]`` float pinhole matrix ``K``.
        extrinsics: ``[4, 4]`` float camera-to-world transform (OpenCV camera frame).
    """

    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray | None
    intrinsics: np.ndarray
    extrinsics: np.ndarray

    @property
    def image_size(self) -> tuple[int, int]:
        """``(H, W)``."""
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])


@dataclass(frozen=True)
class Observation:
    """One control step: cameras, the id→name table, and the task's language.

    Attributes:
        cameras: camera name → :class:`CameraFrame` (at least one).
        id_to_name: instance id (> 0) → instance name, shared by all cameras of the frame.
        instruction: the language instruction, e.g. ``"lift the red cube"``.
        task: the task name, e.g. ``"lift"``.
        relevant: instance names relevant to the instruction (robot, gripper and the
            objects it names); feeds ``relevant``/``k`` of the scene graph.
        proprio: optional ``[P]`` float proprioception (joint/eef state).
    """

    cameras: Mapping[str, CameraFrame]
    id_to_name: Mapping[int, str]
    instruction: str
    task: str
    relevant: frozenset[str]
    proprio: np.ndarray | None = field(default=None)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.cameras)


def _fail(where: str, message: str) -> None:
    raise ObservationError(f"{where}: {message}" if where else message)


def validate_observation(
    obs: Observation,
    where: str = "",
    allow_invalid_depth: bool = False,
    require_segmentation: bool = True,
) -> Observation:
    """Check ``obs`` against the contract and return it unchanged.

    Args:
        obs: the observation.
        where: prefix for error messages (e.g. ``"demos.hdf5 demo_3 step 12"``).
        allow_invalid_depth: accept ``0``/negative/non-finite depth (treated as missing by
            the point-cloud transform) instead of raising. (default: ``False``)
        require_segmentation: refuse a camera whose ``segmentation`` is ``None``; with
            ``False`` such a camera is valid (a present segmentation is still checked).
            (default: ``True``)

    Raises:
        ObservationError: naming the camera and field that break the contract.
    """
    if not isinstance(obs, Observation):
        _fail(where, f"expected an Observation, got {type(obs).__name__}")
    if not obs.cameras:
        _fail(where, "the observation has no camera")
    if not isinstance(obs.instruction, str) or not obs.instruction.strip():
        _fail(where, f"`instruction` must be a non-empty string, got {obs.instruction!r}")
    if not isinstance(obs.task, str) or not obs.task:
        _fail(where, f"`task` must be a non-empty string, got {obs.task!r}")
    for key, name in obs.id_to_name.items():
        if not isinstance(key, (int, np.integer)) or key <= 0:
            _fail(where, f"`id_to_name` keys must be instance ids > 0, got {key!r}")
        if not isinstance(name, str) or not name:
            _fail(where, f"`id_to_name[{key}]` must be a non-empty name, got {name!r}")
    names = set(obs.id_to_name.values())
    missing = sorted(set(obs.relevant) - names)
    if missing:
        _fail(where, f"`relevant` names {missing} are not in `id_to_name`")
    if not obs.relevant:
        _fail(where, f"instruction {obs.instruction!r} has no relevant instance")
    known = np.array(sorted(int(k) for k in obs.id_to_name), dtype=np.int64)
    for cam, frame in obs.cameras.items():
        _validate_frame(
            f"{where} camera {cam!r}".strip(),
            frame,
            known,
            allow_invalid_depth,
            require_segmentation,
        )
    if obs.proprio is not None:
        p = np.asarray(obs.proprio)
        if p.ndim != 1 or not np.issubdtype(p.dtype, np.floating) or not np.isfinite(p).all():
            _fail(where, f"`proprio` must be a finite 1-D float array, got {p.dtype} {p.shape}")
    return obs


def _validate_frame(
    where: str,
    f: CameraFrame,
    known: np.ndarray,
    allow_invalid: bool,
    require_segmentation: bool = True,
) -> None:
    rgb, depth, seg = f.rgb, f.depth, f.segmentation
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
        _fail(where, f"`rgb` must be [H, W, 3], got {getattr(rgb, 'shape', type(rgb))}")
    if rgb.dtype != np.uint8:
        _fail(where, f"`rgb` must be uint8, got {rgb.dtype}")
    hw = rgb.shape[:2]
    if not isinstance(depth, np.ndarray) or depth.shape != hw:
        _fail(where, f"`depth` must be {list(hw)} like `rgb`, got {getattr(depth, 'shape', None)}")
    if depth.dtype != np.float32:
        _fail(where, f"`depth` must be float32 metres, got {depth.dtype}")
    if not allow_invalid:
        # NaN and inf fail both comparisons, so this one test covers non-finite depth too.
        bad = ~((depth > 0) & (depth <= c.MAX_DEPTH_M))
        if bad.any():
            v, u = np.argwhere(bad)[0]
            _fail(
                where,
                f"`depth` has {int(bad.sum())} invalid pixel(s) (<= 0, > {c.MAX_DEPTH_M:g} m "
                f"or non-finite), first at (row {v}, col {u}) = {depth[v, u]}",
            )
    if seg is None:
        if require_segmentation:
            _fail(
                where,
                "`segmentation` is missing (None) and required here; where the instances "
                "come from a segmenter (PredictedInstances) validate with "
                "require_segmentation=False",
            )
        _validate_camera_cached(where, f)
        return
    if not isinstance(seg, np.ndarray) or seg.shape != hw:
        _fail(
            where,
            f"`segmentation` must be {list(hw)} like `rgb`, got {getattr(seg, 'shape', None)}",
        )
    if seg.dtype.kind not in "iu":  # signed or unsigned integers
        _fail(where, f"`segmentation` must hold integer ids, got {seg.dtype}")
    if seg.dtype.kind == "i" and int(seg.min(initial=0)) < 0:
        _fail(where, f"`segmentation` has negative ids, min {int(seg.min())}")
    top = int(seg.max(initial=0))
    # `known` is sorted, unique and > 0: it holds every id 1..top iff known[top - 1] == top
    # (the usual case, contiguous ids), and then no pixel needs looking up.
    if top > 0 and not (top <= known.size and int(known[top - 1]) == top):
        lut = np.zeros(max(top, int(known.max(initial=0))) + 1, dtype=bool)
        lut[0] = True
        lut[known] = True
        unknown = ~lut[seg]
        if unknown.any():
            bad = np.unique(seg[unknown])[:10].tolist()
            _fail(where, f"`segmentation` ids {bad} are missing from `id_to_name`")
    _validate_camera_cached(where, f)


def _validate_camera_cached(where: str, f: CameraFrame) -> None:
    k, t = np.asarray(f.intrinsics), np.asarray(f.extrinsics)
    key = (k.dtype.str, k.shape, k.tobytes(), t.dtype.str, t.shape, t.tobytes())
    if key not in _GOOD_CAMERAS:  # fixed cameras: the same two matrices every frame
        _validate_camera(where, k, t)
        if len(_GOOD_CAMERAS) >= _GOOD_CAMERAS_MAX:
            _GOOD_CAMERAS.clear()
        _GOOD_CAMERAS.add(key)


#: Camera matrices (dtype, shape, bytes of K and of the extrinsics) that passed
#: :func:`_validate_camera`: the check is a pure function of them, and a demo's or a
#: rollout's fixed cameras repeat them every frame (a third of a frame's validation).
_GOOD_CAMERAS: set[tuple[object, ...]] = set()
_GOOD_CAMERAS_MAX = 4096


def _validate_camera(where: str, k: np.ndarray, t: np.ndarray) -> None:
    if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        _fail(
            where,
            f"`intrinsics` must be a finite 3×3 K with positive focal lengths, got {k.tolist()}",
        )
    if t.shape != (4, 4) or not np.isfinite(t).all():
        _fail(
            where, f"`extrinsics` must be a finite 4×4 camera-to-world matrix, got shape {t.shape}"
        )
    rot = t[:3, :3]
    if (
        float(np.abs(rot @ rot.T - _EYE3).max()) > 1e-4
        or not math.isclose(_det3(rot.tolist()), 1.0, abs_tol=1e-4)
        or float(np.abs(t[3] - _LAST_ROW).max()) > 1e-6
    ):
        _fail(
            where, "`extrinsics` must be a rigid transform (orthonormal rotation, last row 0 0 0 1)"
        )


def _det3(m: list[list[float]]) -> float:
    """Determinant of a 3×3 matrix (nested lists): ~10× cheaper than ``np.linalg.det``."""
    (a, b, c_), (d, e, f), (g, h, i) = m
    return a * (e * i - f * h) - b * (d * i - f * g) + c_ * (d * h - e * g)


#: HDF5 observation keys of one camera (robomimic layout: ``obs/<camera>_<suffix>``).
def camera_keys(camera: str) -> dict[str, str]:
    """The ``obs/`` dataset names of one camera in the demo HDF5 files."""
    return {
        "rgb": f"{camera}{c.OBS_RGB_SUFFIX}",
        "depth": f"{camera}{c.OBS_DEPTH_SUFFIX}",
        "segmentation": f"{camera}{c.OBS_SEGMENTATION_SUFFIX}",
        "intrinsics": f"{camera}{c.OBS_INTRINSICS_SUFFIX}",
        "extrinsics": f"{camera}{c.OBS_EXTRINSICS_SUFFIX}",
    }
