"""Tests for :class:`sir_pyg.data.transforms.point_cloud_observation.PointCloudObservation`.

The synthetic observations are ray-cast boxes with known geometry, so every back-projected
point must project back onto its pixel and lie on the surface of the box it shows.
"""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from sir_pyg import constants as c
from sir_pyg.data.observation import ObservationError
from sir_pyg.data.synthetic import synthetic_observation, synthetic_scene
from sir_pyg.data.transforms.point_cloud_observation import PointCloudObservation

CAMS = ("left", "right")


def obs(seed: int = 0, size: int = 32, cameras=CAMS):
    return synthetic_observation(seed=seed, size=size, cameras=cameras)


def foreground(o, cameras=CAMS) -> int:
    return sum(int((o.cameras[cam].segmentation != 0).sum()) for cam in cameras)


def test_round_trip_through_the_camera():
    o = obs(cameras=("left",))
    frame = o.cameras["left"]
    pts = PointCloudObservation(["left"], num_points=300)(o)[c.POINTS][0].double().numpy()
    assert pts.shape == (300, 6)
    t = frame.extrinsics
    cam = (pts[:, :3] - t[:3, 3]) @ t[:3, :3]  # world -> camera (R^T (X - t))
    uvw = cam @ frame.intrinsics.T
    u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
    col, row = np.rint(u).astype(int), np.rint(v).astype(int)
    assert np.abs(u - col).max() < 1e-3 and np.abs(v - row).max() < 1e-3
    assert np.allclose(cam[:, 2], frame.depth[row, col], atol=1e-4)  # z-depth
    assert np.allclose(pts[:, 3:], frame.rgb[row, col] / 255.0, atol=1e-6)
    assert (frame.segmentation[row, col] != 0).all()  # background dropped
    assert len({(r, q) for r, q in zip(row, col)}) == 300  # no pixel twice


def test_points_lie_on_the_boxes_they_show():
    o = obs(seed=3)
    boxes = synthetic_scene(3)
    pts = PointCloudObservation(num_points=512)(o)[c.POINTS][0].double().numpy()
    xyz, rgb = pts[:, :3], np.rint(pts[:, 3:] * 255)
    eps = 1e-4
    on_a_box = np.zeros(len(pts), bool)
    for b in boxes:
        low, high = np.array(b.low), np.array(b.high)
        inside = ((xyz >= low - eps) & (xyz <= high + eps)).all(1)
        surface = (np.abs(xyz - low) < eps) | (np.abs(xyz - high) < eps)
        mine = inside & (rgb == b.rgb).all(1)
        assert surface[mine].any(1).all(), b.name  # on a face, not inside the box
        on_a_box |= mine
    assert on_a_box.all()


def test_bounds_crop_to_the_workspace():
    o = obs(seed=0, size=48)
    cube = next(b for b in synthetic_scene(0) if b.name == "cube_0")
    low, high = np.array(cube.low) - 0.01, np.array(cube.high) + 0.01
    low[2] = 0.002  # above the table top
    t = PointCloudObservation(num_points=64, bounds=[low.tolist(), high.tolist()])
    pts = t(o)[c.POINTS][0].double().numpy()
    assert ((pts[:, :3] >= low) & (pts[:, :3] <= high)).all()
    assert (np.rint(pts[:, 3:] * 255) == cube.rgb).all()  # only the cube is left
    assert "bounds=[[" in repr(t)


def test_padding_by_repetition_and_subsampling():
    o = obs(size=12)
    n = foreground(o)
    pts = PointCloudObservation(num_points=3 * n + 5)(o)[c.POINTS][0]
    assert pts.shape == (3 * n + 5, 6) and pts.dtype == torch.float32
    uniq, counts = pts.unique(dim=0, return_counts=True)
    assert len(uniq) == n and set(counts.tolist()) <= {3, 4}
    few = PointCloudObservation(num_points=n - 3)(o)[c.POINTS][0]
    assert len(few.unique(dim=0)) == n - 3  # a subset, no point twice
    assert len({tuple(r) for r in few.tolist()} - {tuple(r) for r in uniq.tolist()}) == 0


def test_keep_background():
    o = obs(size=12)
    all_pixels = 2 * 12 * 12
    pts = PointCloudObservation(num_points=all_pixels, keep_background=True)(o)[c.POINTS][0]
    assert len(pts.unique(dim=0)) == all_pixels  # every pixel once
    assert (pts[:, 3:] == 0).all(1).sum() == all_pixels - foreground(o)  # black background


def test_invalid_depth_is_dropped():
    o = obs(size=12)
    depth = o.cameras["left"].depth.copy()
    seg = o.cameras["left"].segmentation
    rows, cols = np.nonzero(seg)
    depth[rows[:5], cols[:5]] = [0.0, -1.0, np.nan, np.inf, 0.0]
    bad = replace(o, cameras={**o.cameras, "left": replace(o.cameras["left"], depth=depth)})
    n = foreground(o) - 5
    pts = PointCloudObservation(num_points=n)(bad)[c.POINTS][0]
    assert torch.isfinite(pts).all() and len(pts.unique(dim=0)) == n


def test_deterministic_by_seed_and_batches():
    o = obs()
    a = PointCloudObservation(num_points=100, seed=1)(o)[c.POINTS]
    b = PointCloudObservation(num_points=100, seed=1)(o)[c.POINTS]
    d = PointCloudObservation(num_points=100, seed=2)(o)[c.POINTS]
    assert torch.equal(a, b) and not torch.equal(a, d)
    t = PointCloudObservation(num_points=100)
    batch = Batch.from_data_list([t(obs(0)), t(obs(1))])
    assert batch[c.POINTS].shape == (2, 100, 6)


def test_input_not_mutated():
    o = obs()
    before = copy.deepcopy(o)
    out = PointCloudObservation(num_points=100)(o)
    out[c.POINTS].zero_()
    for cam in CAMS:
        for f in ("rgb", "depth", "segmentation", "intrinsics", "extrinsics"):
            assert np.array_equal(getattr(o.cameras[cam], f), getattr(before.cameras[cam], f))


def test_bad_input():
    o = obs()
    with pytest.raises(ObservationError, match=r"cameras \['top'\] are not in the observation"):
        PointCloudObservation(["left", "top"])(o)
    short = replace(o.cameras["left"], depth=np.ones((5, 5), np.float32))
    with pytest.raises(ObservationError, match=r"camera 'left': `depth` must be \[32, 32\]"):
        PointCloudObservation()(replace(o, cameras={**o.cameras, "left": short}))
    with pytest.raises(ObservationError, match="have no valid foreground depth pixel inside"):
        PointCloudObservation(bounds=[[5, 5, 5], [6, 6, 6]])(o)
    with pytest.raises(ValueError, match="`bounds` must be"):
        PointCloudObservation(bounds=[[0, 0], [1, 1]])
    with pytest.raises(ValueError, match="minimum above its maximum"):
        PointCloudObservation(bounds=[[0, 0, 1], [1, 1, 0]])
    with pytest.raises(ValueError, match="`num_points` must be a positive int"):
        PointCloudObservation(num_points=0)
