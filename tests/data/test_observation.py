"""Tests for sir_pyg.data.observation: the observation contract and its validator."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

from sir_pyg import constants as c
from sir_pyg.data.observation import (
    CameraFrame,
    Observation,
    ObservationError,
    camera_keys,
    validate_observation,
)
from sir_pyg.data.synthetic import synthetic_observation

SIZE = 24


@pytest.fixture(scope="module")
def obs() -> Observation:
    return synthetic_observation(seed=3, size=SIZE, cameras=("left", "right"))


def with_frame(obs: Observation, camera: str, **fields) -> Observation:
    """``obs`` with some fields of one camera's frame replaced."""
    cameras = dict(obs.cameras)
    cameras[camera] = replace(obs.cameras[camera], **fields)
    return replace(obs, cameras=cameras)


def expect(obs: Observation, camera: str | None, field: str, **kwargs) -> None:
    """``validate_observation`` raises naming ``camera`` (if any) and then ``field``."""
    where = f"camera {camera!r}: .*" if camera is not None else ""
    with pytest.raises(ObservationError, match=where + re.escape(field)):
        validate_observation(obs, **kwargs)


def snapshot(obs: Observation) -> dict:
    return {
        cam: {k: np.array(getattr(f, k), copy=True) for k in vars(f)}
        for cam, f in obs.cameras.items()
    }


# --- the valid case -------------------------------------------------------------------------


def test_valid_observation_passes_and_is_returned_unchanged(obs):
    before = snapshot(obs)
    out = validate_observation(obs)
    assert out is obs
    after = snapshot(obs)
    for cam in before:
        for key, value in before[cam].items():
            np.testing.assert_array_equal(after[cam][key], value)
    assert obs.camera_names == ("left", "right")
    assert obs.cameras["left"].image_size == (SIZE, SIZE)


def test_valid_with_proprio_and_unsigned_ids(obs):
    o = replace(obs, proprio=np.zeros(7, dtype=np.float32))
    o = with_frame(o, "left", segmentation=obs.cameras["left"].segmentation.astype(np.uint16))
    assert validate_observation(o) is o


# --- rgb ------------------------------------------------------------------------------------


def test_rgb_wrong_dtype(obs):
    rgb = obs.cameras["right"].rgb.astype(np.float32)
    expect(with_frame(obs, "right", rgb=rgb), "right", "`rgb` must be uint8")


@pytest.mark.parametrize("shape", [(SIZE, SIZE, 4), (SIZE, SIZE), (SIZE, SIZE, 3, 1)])
def test_rgb_wrong_shape(obs, shape):
    rgb = np.zeros(shape, dtype=np.uint8)
    expect(with_frame(obs, "left", rgb=rgb), "left", "`rgb` must be [H, W, 3]")


def test_error_names_the_broken_camera_only(obs):
    bad = with_frame(obs, "right", rgb=obs.cameras["right"].rgb.astype(np.int16))
    with pytest.raises(ObservationError) as err:
        validate_observation(bad)
    assert "'right'" in str(err.value) and "'left'" not in str(err.value)


def test_where_prefix(obs):
    bad = with_frame(obs, "left", rgb=obs.cameras["left"].rgb.astype(np.float64))
    with pytest.raises(ObservationError, match=r"^demo_3 step 12 camera 'left': `rgb`"):
        validate_observation(bad, where="demo_3 step 12")


# --- depth ----------------------------------------------------------------------------------


def test_depth_wrong_shape(obs):
    depth = np.ones((SIZE, SIZE + 1), dtype=np.float32)
    expect(with_frame(obs, "left", depth=depth), "left", f"`depth` must be [{SIZE}, {SIZE}]")


def test_depth_wrong_dtype(obs):
    depth = obs.cameras["left"].depth.astype(np.float64)
    expect(with_frame(obs, "left", depth=depth), "left", "`depth` must be float32")


@pytest.mark.parametrize("value", [np.nan, 0.0, -1.0, np.inf])
def test_invalid_depth_rejected_unless_allowed(obs, value):
    depth = obs.cameras["right"].depth.copy()
    depth[5, 7] = value
    bad = with_frame(obs, "right", depth=depth)
    with pytest.raises(ObservationError, match=r"camera 'right'.*`depth` has 1 invalid.*row 5"):
        validate_observation(bad)
    assert validate_observation(bad, allow_invalid_depth=True) is bad


# --- segmentation ---------------------------------------------------------------------------


def test_segmentation_shape_mismatch(obs):
    seg = np.zeros((SIZE - 1, SIZE), dtype=np.int32)
    expect(with_frame(obs, "left", segmentation=seg), "left", "`segmentation` must be")


@pytest.mark.parametrize("dtype", [np.float32, np.bool_])
def test_segmentation_must_be_integer(obs, dtype):
    seg = obs.cameras["left"].segmentation.astype(dtype)
    expect(with_frame(obs, "left", segmentation=seg), "left", "`segmentation` must hold integer")


def test_segmentation_negative_ids(obs):
    seg = obs.cameras["left"].segmentation.copy()
    seg[0, 0] = -2
    expect(with_frame(obs, "left", segmentation=seg), "left", "negative ids, min -2")


def test_segmentation_ids_missing_from_id_to_name(obs):
    seg = obs.cameras["right"].segmentation.copy()
    seg[0, :2] = 99
    seg[1, 0] = 42
    expect(
        with_frame(obs, "right", segmentation=seg),
        "right",
        "`segmentation` ids [42, 99] are missing from `id_to_name`",
    )


def test_segmentation_id_in_a_gap_of_id_to_name(obs):
    # When ids 1..max are all known the per-pixel lookup is skipped; an id missing below
    # the largest known one must still be found.
    gap = next(k for k, v in sorted(obs.id_to_name.items()) if v not in obs.relevant)
    assert gap < max(obs.id_to_name)
    table = {k: v for k, v in obs.id_to_name.items() if k != gap}
    frames = {}
    for cam, f in obs.cameras.items():
        seg = f.segmentation.copy()
        seg[seg == gap] = 0
        frames[cam] = replace(f, segmentation=seg)
    good = replace(obs, cameras=frames, id_to_name=table)
    assert validate_observation(good) is good
    seg = frames["right"].segmentation.copy()
    seg[3, 3] = gap
    expect(
        with_frame(good, "right", segmentation=seg),
        "right",
        f"`segmentation` ids [{gap}] are missing from `id_to_name`",
    )


# --- intrinsics / extrinsics ----------------------------------------------------------------


@pytest.mark.parametrize(
    "k",
    [
        np.eye(4),
        np.diag([0.0, 10.0, 1.0]),
        np.diag([10.0, -1.0, 1.0]),
        np.array([[10.0, 0, np.nan], [0, 10, 5], [0, 0, 1]]),
    ],
)
def test_bad_intrinsics(obs, k):
    expect(with_frame(obs, "left", intrinsics=k), "left", "`intrinsics`")


def _bad_extrinsics(obs) -> list[np.ndarray]:
    t = obs.cameras["left"].extrinsics
    scaled = t.copy()
    scaled[:3, :3] *= 1.1
    reflected = t.copy()
    reflected[:3, 0] *= -1
    sheared = t.copy()
    sheared[0, 1] += 0.1
    last_row = t.copy()
    last_row[3] = [0.0, 0.0, 0.1, 1.0]
    nan = t.copy()
    nan[0, 3] = np.nan
    return [scaled, reflected, sheared, last_row, nan, t[:3]]


@pytest.mark.parametrize("which", range(6))
def test_bad_extrinsics(obs, which):
    t = _bad_extrinsics(obs)[which]
    expect(with_frame(obs, "left", extrinsics=t), "left", "`extrinsics`")


def test_non_rigid_message(obs):
    t = obs.cameras["left"].extrinsics * 2.0
    t[3] = [0, 0, 0, 1]
    expect(with_frame(obs, "left", extrinsics=t), "left", "must be a rigid transform")


def test_camera_matrices_are_checked_once_per_distinct_pair(obs, monkeypatch):
    """Fixed cameras repeat their matrices: each distinct (K, extrinsics) is checked once;
    a bad pair is never remembered, and a changed value or dtype is checked again."""
    from sir_pyg.data import observation as module

    monkeypatch.setattr(module, "_GOOD_CAMERAS", set())
    calls: list[str] = []
    real = module._validate_camera

    def counting(where, k, t):
        calls.append(where)
        real(where, k, t)

    monkeypatch.setattr(module, "_validate_camera", counting)
    for _ in range(3):
        validate_observation(obs)
    assert len(calls) == 2  # left and right, once each
    bad = _bad_extrinsics(obs)[0]
    for _ in range(2):  # a failing pair fails every time
        expect(with_frame(obs, "left", extrinsics=bad), "left", "`extrinsics`")
    assert len(calls) == 4
    k = obs.cameras["left"].intrinsics
    validate_observation(with_frame(obs, "left", intrinsics=k.astype(np.float32)))
    assert len(calls) == 5  # another dtype: checked again
    moved = obs.cameras["left"].extrinsics.copy()
    moved[0, 3] += 0.5
    validate_observation(with_frame(obs, "left", extrinsics=moved))
    assert len(calls) == 6


# --- observation-level fields ---------------------------------------------------------------


@pytest.mark.parametrize("instruction", ["", "   ", None])
def test_empty_instruction(obs, instruction):
    expect(replace(obs, instruction=instruction), None, "`instruction` must be a non-empty")


def test_empty_task(obs):
    expect(replace(obs, task=""), None, "`task` must be a non-empty")


def test_relevant_names_not_in_id_to_name(obs):
    bad = replace(obs, relevant=frozenset({"robot", "ghost", "phantom"}))
    expect(bad, None, "`relevant` names ['ghost', 'phantom'] are not in `id_to_name`")


def test_empty_relevant_set(obs):
    expect(replace(obs, relevant=frozenset()), None, "has no relevant instance")


def test_no_camera(obs):
    expect(replace(obs, cameras={}), None, "the observation has no camera")


@pytest.mark.parametrize(
    "proprio",
    [np.zeros((2, 3)), np.arange(4), np.array([0.0, np.nan]), np.array([np.inf])],
)
def test_bad_proprio(obs, proprio):
    expect(replace(obs, proprio=proprio), None, "`proprio` must be a finite 1-D float")


@pytest.mark.parametrize("table", [{0: "table"}, {-1: "robot"}, {1: ""}, {"1": "robot"}])
def test_bad_id_to_name(obs, table):
    with pytest.raises(ObservationError, match="`id_to_name"):
        validate_observation(replace(obs, id_to_name={**obs.id_to_name, **table}))


def test_not_an_observation():
    with pytest.raises(ObservationError, match="expected an Observation, got dict"):
        validate_observation({"cameras": {}})


def test_frames_are_frozen(obs):
    frame: CameraFrame = obs.cameras["left"]
    with pytest.raises(AttributeError):
        frame.rgb = None  # type: ignore[misc]


def test_camera_keys():
    keys = camera_keys("agentview")
    assert keys == {
        "rgb": "agentview" + c.OBS_RGB_SUFFIX,
        "depth": "agentview" + c.OBS_DEPTH_SUFFIX,
        "segmentation": "agentview" + c.OBS_SEGMENTATION_SUFFIX,
        "intrinsics": "agentview" + c.OBS_INTRINSICS_SUFFIX,
        "extrinsics": "agentview" + c.OBS_EXTRINSICS_SUFFIX,
    }
    assert keys["rgb"] == "agentview_image"
