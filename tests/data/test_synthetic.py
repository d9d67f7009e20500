"""Tests for sir_pyg.data.synthetic: the ray-cast renderer behind the geometry tests."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sir_pyg.data.observation import validate_observation
from sir_pyg.data.synthetic import (
    SyntheticBox,
    look_at,
    render,
    synthetic_observation,
    synthetic_scene,
)
from sir_pyg.data.transforms import backproject

EYES = [(0.9, 0.9, 0.9), (0.9, -0.9, 0.9), (1.3, 0.0, 0.7), (0.05, 0.0, 1.6), (-2.0, 1.0, 0.3)]


def world_points(depth: np.ndarray, k: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Independent numpy back-projection, float64: ``[H, W, 3]``."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    x = (u - k[0, 2]) / k[0, 0] * depth
    y = (v - k[1, 2]) / k[1, 1] * depth
    cam = np.stack([x, y, depth.astype(float)], -1)
    return cam @ t[:3, :3].T + t[:3, 3]


# --- look_at --------------------------------------------------------------------------------


@pytest.mark.parametrize("eye", EYES)
def test_look_at_is_rigid_and_points_at_target(eye):
    target = np.array([0.1, -0.2, 0.05])
    k, t = look_at(eye, target, size=33, fov_deg=70.0)
    rot = t[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_array_equal(t[3], [0, 0, 0, 1])
    np.testing.assert_allclose(t[:3, 3], eye)
    forward = (target - np.asarray(eye)) / np.linalg.norm(target - np.asarray(eye))
    np.testing.assert_allclose(rot[:, 2], forward, atol=1e-12)  # camera z -> target
    assert abs(rot[2, 0]) < 1e-12  # camera x is horizontal (no roll)
    assert rot[2, 1] < 0  # camera y points down (OpenCV frame)
    # the target projects onto the principal point
    p = k @ (rot.T @ (target - np.asarray(eye)))
    np.testing.assert_allclose(p[:2] / p[2], [k[0, 2], k[1, 2]], atol=1e-9)


def test_look_at_intrinsics_match_the_field_of_view():
    k, _ = look_at((1, 0, 0), (0, 0, 0), size=64, fov_deg=90.0)
    np.testing.assert_allclose(k, [[32.0, 0, 31.5], [0, 32.0, 31.5], [0, 0, 1]], atol=1e-12)
    k, _ = look_at((1, 0, 0), (0, 0, 0), size=40, fov_deg=60.0)
    # the image edge (u = -0.5, the left border of pixel 0) is at half the field of view
    assert np.degrees(np.arctan((k[0, 2] + 0.5) / k[0, 0])) == pytest.approx(30.0)


def test_look_at_vertical_view_is_rejected():
    with pytest.raises(ValueError, match="vertical view direction"):
        look_at((0.0, 0.0, 2.0), (0.0, 0.0, 0.0), size=16)


# --- render: a scene with known answers -----------------------------------------------------


NEAR = SyntheticBox("near", (2.0, -0.5, -0.5), (3.0, 0.5, 0.5), (255, 0, 0))
FAR = SyntheticBox("far", (4.0, -2.0, -2.0), (5.0, 2.0, 2.0), (0, 0, 255))


@pytest.mark.parametrize("order", [(NEAR, FAR), (FAR, NEAR)])
def test_render_known_answers_and_occlusion(order):
    # camera at the origin looking along +x, 90° field of view: f = 16.5, c = 16
    k, t = look_at((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), size=33, fov_deg=90.0)
    rgb, depth, ids = render(list(order), k, t, 33)
    assert rgb.dtype == np.uint8 and depth.dtype == np.float32 and ids.dtype == np.int32
    near_id, far_id = order.index(NEAR) + 1, order.index(FAR) + 1
    # the near front face x = 2 spans |u - 16| <= 16.5 * 0.5 / 2 = 4.125 -> pixels 12..20
    want = np.zeros((33, 33), np.int32)
    want[8:25, 8:25] = far_id  # |u - 16| <= 16.5 * 2 / 4 = 8.25 -> pixels 8..24
    want[12:21, 12:21] = near_id
    np.testing.assert_array_equal(ids, want)
    # fronto-parallel faces: z-depth is constant on each
    np.testing.assert_array_equal(depth[ids == near_id], 2.0)
    np.testing.assert_array_equal(depth[ids == far_id], 4.0)
    np.testing.assert_array_equal(depth[ids == 0], 10.0)
    assert (rgb[ids == near_id] == NEAR.rgb).all()
    assert (rgb[ids == far_id] == FAR.rgb).all()
    assert (rgb[ids == 0] == 0).all()


def test_render_nothing_behind_the_camera():
    k, t = look_at((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), size=16)
    behind = SyntheticBox("behind", (-3.0, -1.0, -1.0), (-2.0, 1.0, 1.0), (9, 9, 9))
    _, depth, ids = render([behind], k, t, 16)
    assert (ids == 0).all() and (depth == 10.0).all()


# --- the synthetic scene and observation ----------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_synthetic_scene_layout(seed):
    boxes = synthetic_scene(seed, num_objects=6)
    assert [b.name for b in boxes] == [
        "table",
        "robot",
        "gripper",
        *(f"cube_{j}" for j in range(6)),
    ]
    cubes = boxes[3:]
    centres = []
    for b in cubes:
        low, high = np.asarray(b.low), np.asarray(b.high)
        side = high - low
        assert low[2] == 0.0  # resting on the table top
        np.testing.assert_allclose(side, side[0])  # a cube
        assert 0.05 <= side[0] <= 0.09
        assert (np.abs(low[:2]) <= 0.6).all() and (np.abs(high[:2]) <= 0.6).all()
        centres.append((low[:2] + high[:2]) / 2)
    for i in range(len(centres)):
        for j in range(i):
            assert np.linalg.norm(centres[i] - centres[j]) > 0.12
    assert synthetic_scene(seed, 6) == boxes  # deterministic
    assert synthetic_scene(seed + 1, 6) != boxes


@pytest.fixture(scope="module")
def obs():
    return synthetic_observation(seed=0, size=64, cameras=("left", "right", "front", "top"))


def test_synthetic_observation_fields(obs):
    assert validate_observation(obs) is obs
    boxes = synthetic_scene(0)
    assert obs.id_to_name == {i + 1: b.name for i, b in enumerate(boxes)}
    assert obs.camera_names == ("left", "right", "front", "top")
    assert obs.relevant == frozenset({"robot", "gripper", "cube_0"})
    assert obs.instruction == "lift the cube" and obs.task == "lift"
    for frame in obs.cameras.values():
        assert frame.image_size == (64, 64)
        assert set(np.unique(frame.segmentation)) <= {0, *obs.id_to_name}
        assert frame.depth.min() > 0


def test_synthetic_observation_is_deterministic(obs):
    again = synthetic_observation(seed=0, size=64, cameras=("left",))
    np.testing.assert_array_equal(again.cameras["left"].depth, obs.cameras["left"].depth)
    np.testing.assert_array_equal(
        again.cameras["left"].segmentation, obs.cameras["left"].segmentation
    )
    other = synthetic_observation(seed=1, size=64, cameras=("left",))
    assert not np.array_equal(other.cameras["left"].segmentation, obs.cameras["left"].segmentation)


def test_unknown_synthetic_camera():
    with pytest.raises(ValueError, match="unknown synthetic camera 'back'"):
        synthetic_observation(cameras=("left", "back"))


@pytest.mark.parametrize("camera", ["left", "right", "front", "top"])
def test_ids_and_depth_are_consistent(obs, camera):
    frame = obs.cameras[camera]
    boxes = synthetic_scene(0)
    k, t, depth, ids = frame.intrinsics, frame.extrinsics, frame.depth, frame.segmentation
    world = world_points(depth, k, t)
    # background: depth 10 exactly
    np.testing.assert_array_equal(depth[ids == 0], 10.0)
    # every labelled pixel back-projects onto the surface of its own box
    for i, b in enumerate(boxes, start=1):
        pts = world[ids == i]
        if pts.size == 0:
            continue
        low, high = np.asarray(b.low), np.asarray(b.high)
        assert ((pts >= low - 1e-5) & (pts <= high + 1e-5)).all(), b.name
        on_face = np.minimum(np.abs(pts - low), np.abs(pts - high)).min(axis=1)
        assert on_face.max() < 1e-5, b.name
    # table pixels whose ray meets the top face inside the table: depth = plane distance
    origin = t[:3, 3]
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    d = rays @ t[:3, :3].T  # world direction per unit z-depth
    plane = -origin[2] / d[..., 2]  # z-depth where the ray meets z = 0
    hit = origin + plane[..., None] * d
    top = (ids == 1) & (np.abs(hit[..., 0]) < 0.6 - 1e-6) & (np.abs(hit[..., 1]) < 0.6 - 1e-6)
    assert top.sum() > 0.5 * (ids == 1).sum()
    np.testing.assert_allclose(depth[top], plane[top], rtol=1e-6)
    # background pixels see nothing of the table top
    bg = (ids == 0) & (plane > 0)
    assert not ((np.abs(hit[bg][:, :2]) < 0.6 - 1e-6).all(axis=1)).any()


@pytest.mark.parametrize("camera", ["left", "top"])
def test_backproject_matches_the_renderer(obs, camera):
    frame = obs.cameras[camera]
    got = backproject(
        torch.from_numpy(frame.depth),
        torch.from_numpy(frame.intrinsics),
        torch.from_numpy(frame.extrinsics),
    )
    want = world_points(frame.depth, frame.intrinsics, frame.extrinsics)
    assert got.dtype == torch.float32 and got.shape == (64, 64, 3)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-5)
