"""Synthetic, geometrically exact observations: boxes on a table seen by pinhole cameras.

Ray-cast (not rasterised) with numpy, so depth, segmentation, intrinsics and extrinsics
agree exactly with :func:`sir_pyg.data.transforms.backproject`. Used by tests and
benchmarks that need observations without a simulator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sir_pyg.data.observation import CameraFrame, Observation


@dataclass(frozen=True)
class SyntheticBox:
    """An axis-aligned box: ``name``, ``low``/``high`` corners (world, metres), ``rgb``."""

    name: str
    low: tuple[float, float, float]
    high: tuple[float, float, float]
    rgb: tuple[int, int, int]


def look_at(eye: Sequence[float], target: Sequence[float], size: int, fov_deg: float = 60.0):
    """``(K [3, 3], T [4, 4])`` of a camera at ``eye`` looking at ``target`` (OpenCV frame)."""
    eye_a, target_a = np.asarray(eye, float), np.asarray(target, float)
    z = target_a - eye_a
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: a vertical view direction leaves the camera roll undefined")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, :3] = np.stack([x, y, z], axis=1)
    t[:3, 3] = eye_a
    f = (size / 2) / np.tan(np.radians(fov_deg) / 2)
    k = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    return k, t


def render(boxes: Sequence[SyntheticBox], k: np.ndarray, t: np.ndarray, size: int):
    """Ray-cast ``boxes`` → ``(rgb uint8 [S, S, 3], depth float32 [S, S], ids int32 [S, S])``;
    box ``i`` gets instance id ``i + 1``; pixels that hit nothing get depth 10 m, id 0."""
    v, u = np.meshgrid(np.arange(size, dtype=float), np.arange(size, dtype=float), indexing="ij")
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T  # z-component 1
    d = rays_cam @ t[:3, :3].T  # world directions; ray parameter == z-depth
    o = t[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
    depth = np.full((size, size), 10.0)
    ids = np.zeros((size, size), dtype=np.int32)
    rgb = np.zeros((size, size, 3), dtype=np.uint8)
    for i, b in enumerate(boxes):
        t1 = (np.asarray(b.low) - o) * inv
        t2 = (np.asarray(b.high) - o) * inv
        tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0) & (tmin < depth)
        depth[hit] = tmin[hit]
        ids[hit] = i + 1
        rgb[hit] = b.rgb
    return rgb, depth.astype(np.float32), ids


def synthetic_scene(seed: int, num_objects: int = 4) -> list[SyntheticBox]:
    """A table, a robot, a gripper and ``num_objects`` random cubes on the table."""
    rng = np.random.default_rng(seed)
    boxes = [
        SyntheticBox("table", (-0.6, -0.6, -0.05), (0.6, 0.6, 0.0), (120, 90, 60)),
        SyntheticBox("robot", (-0.75, -0.1, 0.0), (-0.6, 0.1, 0.6), (200, 200, 210)),
        SyntheticBox("gripper", (-0.35, -0.04, 0.25), (-0.27, 0.04, 0.33), (40, 40, 40)),
    ]
    colours = [
        (220, 30, 30),
        (30, 200, 40),
        (30, 60, 220),
        (230, 200, 30),
        (150, 40, 180),
        (30, 200, 200),
        (240, 120, 20),
        (250, 250, 250),
    ]
    centres: list[np.ndarray] = []
    while len(centres) < num_objects:
        p = rng.uniform(-0.45, 0.45, size=2)
        if all(np.linalg.norm(p - q) > 0.12 for q in centres):
            centres.append(p)
    for j, p in enumerate(centres):
        half = rng.uniform(0.025, 0.045)
        boxes.append(
            SyntheticBox(
                f"cube_{j}",
                (p[0] - half, p[1] - half, 0.0),
                (p[0] + half, p[1] + half, 2 * half),
                colours[j % len(colours)],
            )
        )
    return boxes


def synthetic_observation(
    seed: int = 0,
    num_objects: int = 4,
    size: int = 128,
    cameras: Sequence[str] = ("left", "right"),
    relevant: Sequence[str] = ("robot", "gripper", "cube_0"),
) -> Observation:
    """An :class:`Observation` of :func:`synthetic_scene` from fixed left/right views."""
    boxes = synthetic_scene(seed, num_objects)
    eyes = {
        "left": (0.9, 0.9, 0.9),
        "right": (0.9, -0.9, 0.9),
        "front": (1.3, 0.0, 0.7),
        "top": (0.05, 0.0, 1.6),
    }
    frames = {}
    for cam in cameras:
        if cam not in eyes:
            raise ValueError(f"unknown synthetic camera {cam!r}; choose from {sorted(eyes)}")
        k, t = look_at(eyes[cam], (0.0, 0.0, 0.0), size)
        rgb, depth, ids = render(boxes, k, t, size)
        frames[cam] = CameraFrame(
            rgb=rgb, depth=depth, segmentation=ids, intrinsics=k, extrinsics=t
        )
    return Observation(
        cameras=frames,
        id_to_name={i + 1: b.name for i, b in enumerate(boxes)},
        instruction="lift the cube",
        task="lift",
        relevant=frozenset(relevant),
    )
