"""The robosuite tabletop suite: rendering, the observation contract, names, geometry."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

pytest.importorskip("robosuite")

import torch

from sir_pyg.data.observation import Observation, validate_observation
from sir_pyg.data.transforms import backproject
from sir_pyg.envs.make_env import CAMERAS, TabletopTask, make_env
from sir_pyg.envs.scene import SCENE_OBJECTS


@pytest.fixture(scope="module")
def env() -> Iterator[TabletopTask]:
    e = make_env("lift_red_cube", seed=0, cameras=CAMERAS)
    yield e
    e.close()


@pytest.fixture(scope="module")
def obs(env: TabletopTask) -> Observation:
    o = env.reset(seed=3)
    assert o is not None
    return o


def test_observation_passes_the_contract(obs: Observation) -> None:
    validate_observation(obs)
    assert set(obs.cameras) == set(CAMERAS)
    for frame in obs.cameras.values():
        assert frame.rgb.shape == (128, 128, 3) and frame.rgb.dtype == np.uint8
        assert frame.depth.dtype == np.float32
        assert frame.rgb.std() > 5  # not a blank image
    assert obs.instruction == "lift the red cube"
    assert obs.relevant == {"robot", "gripper", "red_cube"}


def test_segmentation_names_cover_table_robot_gripper_and_objects(obs: Observation) -> None:
    ids = sorted(obs.id_to_name)
    assert ids == list(range(1, len(ids) + 1))  # contiguous 1..K
    seen: set[str] = set()
    for cam in ("agentview_left", "agentview_right"):
        seen |= {obs.id_to_name[int(i)] for i in np.unique(obs.cameras[cam].segmentation) if i}
    expected = {"table", "robot", "gripper"} | {o.name for o in SCENE_OBJECTS}
    assert expected <= seen


def test_images_are_top_row_first(obs: Observation) -> None:
    # the fixed views look down at the table: the table fills the bottom rows, and the
    # world above the table (robot/background) the top rows.
    table_id = next(i for i, n in obs.id_to_name.items() if n == "table")
    seg = obs.cameras["agentview_left"].segmentation
    assert (seg[-10:] == table_id).mean() > (seg[:10] == table_id).mean()


@pytest.mark.parametrize("camera", ["agentview_left", "agentview_right", "robot0_eye_in_hand"])
def test_backprojection_lands_on_objects(env: TabletopTask, obs: Observation, camera: str) -> None:
    frame = obs.cameras[camera]
    points = backproject(
        torch.from_numpy(frame.depth),
        torch.from_numpy(frame.intrinsics),
        torch.from_numpy(frame.extrinsics),
    ).numpy()
    checked = 0
    for inst, name in obs.id_to_name.items():
        if name not in env.env.object_body_ids:
            continue
        mask = frame.segmentation == inst
        if mask.sum() < 5:
            continue
        centroid = points[mask].mean(axis=0)
        # visible surface points lie within an object's size (~2-3 cm) of its centre
        assert np.linalg.norm(centroid - env.env.object_pos(name)) < 0.035, name
        checked += 1
    assert checked >= 2


def test_seeded_placements_are_deterministic() -> None:
    a = make_env("lift_green_cube", seed=7, render=False)
    b = make_env("lift_green_cube", seed=7, render=False)
    try:
        a.reset(observe=False)
        b.reset(observe=False)
        names = [o.name for o in SCENE_OBJECTS]
        pa = np.stack([a.env.object_pos(n) for n in names])
        pb = np.stack([b.env.object_pos(n) for n in names])
        np.testing.assert_allclose(pa, pb)
        a.reset(seed=11, observe=False)
        pa2 = np.stack([a.env.object_pos(n) for n in names])
        b.reset(seed=11, observe=False)
        np.testing.assert_allclose(pa2, np.stack([b.env.object_pos(n) for n in names]))
        assert np.abs(pa2 - pa).max() > 1e-3  # another seed, another placement
        # no two objects overlap (centres further apart than the sum of their radii)
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                assert np.linalg.norm((pa2[i] - pa2[j])[:2]) > 0.04
    finally:
        a.close()
        b.close()


def test_distractors_are_added_and_named() -> None:
    e = make_env("lift_red_cube", seed=1, distractors=3, render=False)
    try:
        e.reset(observe=False)
        names = [o.name for o in e.env.objects]
        assert len(names) == len(SCENE_OBJECTS) + 3
        assert len(set(e.env.segmentation_table.names)) == len(names) + 3
    finally:
        e.close()


def test_unknown_task_and_camera_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="lift_red_cube"):
        make_env("fly_to_the_moon", seed=0)
    with pytest.raises(ValueError, match="agentview_left"):
        make_env("lift_red_cube", seed=0, cameras=("frontview_nope",))
    with pytest.raises(ValueError, match="distractors"):
        make_env("lift_red_cube", seed=0, distractors=99)


def test_step_without_observation_and_render_false() -> None:
    e = make_env("lift_red_cube", seed=0, render=False)
    try:
        assert e.reset() is None
        obs, reward, done, info = e.step(np.zeros(e.action_dim))
        assert obs is None and reward == 0.0 and not done and info["success"] is False
        with pytest.raises(RuntimeError, match="render=False"):
            e.observation()
    finally:
        e.close()


def test_closing_one_env_leaves_another_rendering_the_same() -> None:
    """robosuite frees a closing env's GL objects in whichever context is current: without
    making the closing env's own context current first, closing B deleted A's framebuffers
    and A's next depth image fell outside [0, 1] (robosuite's assertion)."""
    cam = "agentview_left"

    def frame(e: TabletopTask) -> Any:
        o = e.reset(seed=3)
        assert o is not None
        return o.cameras[cam]

    a = make_env("lift_red_cube", seed=0, cameras=[cam], image_size=32)
    try:
        before = frame(a)
        b = make_env("lift_blue_cylinder", seed=0, cameras=[cam], image_size=32)
        frame(b)
        frame(a)  # A renders last: its context is the current one when B closes
        b.close()
        after = frame(a)
    finally:
        a.close()
    np.testing.assert_array_equal(after.rgb, before.rgb)
    np.testing.assert_array_equal(after.depth, before.depth)
    np.testing.assert_array_equal(after.segmentation, before.segmentation)
