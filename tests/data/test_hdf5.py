"""Tests for sir_pyg.data.hdf5: DemoWriter / DemoReader on robomimic-layout demo files."""

from __future__ import annotations

import json
import os
import pickle
import re
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from sir_pyg import constants as c
from sir_pyg.data import hdf5
from sir_pyg.data.hdf5 import DemoFileError, DemoReader, DemoWriter, EpisodeMeta
from sir_pyg.data.observation import CameraFrame, Observation, ObservationError, camera_keys

REPO_ROOT = Path(__file__).resolve().parents[2]
ID_TO_NAME = {1: "robot0", 2: "gripper0", 3: "cube", 7: "table"}
CAMERAS = {"agentview": (8, 10), "robot0_eye_in_hand": (6, 7)}

# --- helpers ------------------------------------------------------------------------------


def rigid(rng: np.random.Generator) -> np.ndarray:
    """A random camera-to-world rigid transform."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    t = np.eye(4)
    t[:3, :3] = q
    t[:3, 3] = rng.normal(size=3)
    return t


def make_frame(rng: np.random.Generator, h: int, w: int) -> CameraFrame:
    ids = np.array([0, *ID_TO_NAME], dtype=np.int32)
    k = np.array([[50.0 + rng.random(), 0, w / 2], [0, 51.0 + rng.random(), h / 2], [0, 0, 1]])
    return CameraFrame(
        rgb=rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
        depth=rng.uniform(0.1, 3.0, size=(h, w)).astype(np.float32),
        segmentation=rng.choice(ids, size=(h, w)).astype(np.int32),
        intrinsics=k,
        extrinsics=rigid(rng),
    )


def make_steps(
    seed: int,
    n: int,
    proprio: bool = True,
    instruction: str = "lift the cube",
    cameras: dict[str, tuple[int, int]] | None = None,
) -> list[Observation]:
    rng = np.random.default_rng(seed)
    cams = CAMERAS if cameras is None else cameras
    return [
        Observation(
            cameras={cam: make_frame(rng, h, w) for cam, (h, w) in cams.items()},
            id_to_name=dict(ID_TO_NAME),
            instruction=instruction,
            task="lift",
            relevant=frozenset({"robot0", "gripper0", "cube"}),
            proprio=rng.normal(size=9) if proprio else None,
        )
        for _ in range(n)
    ]


def make_actions(seed: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed + 100).normal(size=(n, 7)).astype(np.float32)


def make_states(seed: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed + 200).normal(size=(n, 32))


def assert_obs_equal(a: Observation, b: Observation) -> None:
    """Bit-for-bit equality, dtypes and camera order included."""
    assert tuple(a.cameras) == tuple(b.cameras)
    for cam in a.cameras:
        fa, fb = a.cameras[cam], b.cameras[cam]
        for name in ("rgb", "depth", "segmentation", "intrinsics", "extrinsics"):
            xa, xb = getattr(fa, name), getattr(fb, name)
            assert xa.dtype == xb.dtype, (cam, name)
            assert xa.shape == xb.shape, (cam, name)
            assert xa.tobytes() == xb.tobytes(), (cam, name)
    assert dict(a.id_to_name) == dict(b.id_to_name)
    assert a.instruction == b.instruction
    assert a.task == b.task
    assert a.relevant == b.relevant
    if a.proprio is None:
        assert b.proprio is None
    else:
        assert b.proprio is not None
        assert a.proprio.dtype == b.proprio.dtype
        assert a.proprio.tobytes() == b.proprio.tobytes()


DEMOS = [(0, 3, True), (1, 4, False), (2, 2, True)]  # (seed, T, proprio)


def write_demos(path: Path, **kwargs: Any) -> list[str]:
    keys = []
    with DemoWriter(path, env_args={"env_name": "Lift", "robots": ["Panda"]}, **kwargs) as w:
        for seed, T, proprio in DEMOS:
            keys.append(
                w.append_demo(
                    make_steps(seed, T, proprio),
                    make_actions(seed, T),
                    make_states(seed, T),
                    extra_meta={"seed": seed},
                )
            )
    return keys


@pytest.fixture
def demo_file(tmp_path: Path) -> Path:
    path = tmp_path / "demos.hdf5"
    write_demos(path)
    return path


def esc(path: Path) -> str:
    return re.escape(str(path))


# --- round trip ---------------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["lzf", "gzip", None])
def test_round_trip_bit_for_bit(tmp_path: Path, compression: str | None) -> None:
    path = tmp_path / "demos.hdf5"
    keys = write_demos(path, compression=compression)
    assert keys == ["demo_0", "demo_1", "demo_2"]
    with DemoReader(path) as r:
        assert r.demo_keys == tuple(keys)
        assert len(r) == 3
        assert list(r) == keys
        assert "demo_1" in r and "demo_9" not in r
        assert r.env_args == {"env_name": "Lift", "robots": ["Panda"]}
        for key, (seed, T, proprio) in zip(keys, DEMOS):
            assert r.num_steps(key) == T
            acts = r.actions(key)
            assert acts.dtype == np.float32
            assert acts.tobytes() == make_actions(seed, T).tobytes()
            sts = r.states(key)
            assert sts.dtype == np.float64
            assert sts.tobytes() == make_states(seed, T).tobytes()
            meta = r.episode_meta(key)
            assert isinstance(meta, EpisodeMeta)
            assert meta.instruction == "lift the cube"
            assert meta.task == "lift"
            assert meta.relevant == frozenset({"robot0", "gripper0", "cube"})
            assert meta.id_to_name == ID_TO_NAME
            assert all(isinstance(i, int) for i in meta.id_to_name)
            assert meta.raw["seed"] == seed
            assert r.cameras(key) == tuple(CAMERAS)
            assert r.has_scene_graph_keys(key)
            assert r.missing_scene_graph_keys(key) == ()
            expected = make_steps(seed, T, proprio)
            got = list(r.iter_observations(key))
            assert len(got) == T
            for a, b in zip(expected, got):
                assert_obs_equal(a, b)
    with h5py.File(path, "r") as f:
        data = f[c.HDF5_DATA]
        assert int(data.attrs["total"]) == sum(T for _, T, _ in DEMOS)
        for key, (_, T, _) in zip(keys, DEMOS):
            assert int(data[key].attrs["num_samples"]) == T
            # Fixed-length (checksummed) bytes that robomimic's json.loads reads as is.
            raw = data[key].attrs[c.HDF5_EP_META]
            assert isinstance(raw, bytes) and json.loads(raw)["lang"]
        assert not [k for k in data if k.startswith("_tmp_")]


def test_image_datasets_are_chunked_per_step(demo_file: Path) -> None:
    with h5py.File(demo_file, "r") as f:
        obs = f[c.HDF5_DATA]["demo_0"][c.HDF5_OBS]
        for cam, (h, w) in CAMERAS.items():
            keys = camera_keys(cam)
            assert obs[keys["rgb"]].chunks == (1, h, w, 3)
            assert obs[keys["rgb"]].dtype == np.uint8
            assert obs[keys["depth"]].chunks == (1, h, w)
            assert obs[keys["depth"]].dtype == np.float32
            assert obs[keys["segmentation"]].chunks == (1, h, w)
            assert obs[keys["segmentation"]].dtype == np.int32
            assert obs[keys["intrinsics"]].shape == (3, 3, 3)
            assert obs[keys["intrinsics"]].dtype == np.float64
            assert obs[keys["extrinsics"]].shape == (3, 4, 4)
            assert obs[keys["extrinsics"]].dtype == np.float64
        assert obs[c.OBS_PROPRIO].shape == (3, 9)


def test_read_one_step(demo_file: Path) -> None:
    expected = make_steps(1, 4, proprio=False)
    with DemoReader(demo_file) as r:
        assert_obs_equal(expected[2], r.observation("demo_1", 2))
        assert_obs_equal(expected[3], r.observation("demo_1", -1))
        only = r.observation("demo_1", 0, cameras=["robot0_eye_in_hand"])
        assert tuple(only.cameras) == ("robot0_eye_in_hand",)
        ref = expected[0].cameras["robot0_eye_in_hand"]
        assert only.cameras["robot0_eye_in_hand"].rgb.tobytes() == ref.rgb.tobytes()
        with pytest.raises(IndexError, match=r"demo_1 step 4 out of range"):
            r.observation("demo_1", 4)
        strided = list(r.iter_observations("demo_1", stride=2))
        assert len(strided) == 2
        assert_obs_equal(expected[2], strided[1])
        with pytest.raises(ValueError, match="stride"):
            r.iter_observations("demo_1", stride=0)


def test_read_many_steps_equals_step_by_step(demo_file: Path) -> None:
    with DemoReader(demo_file) as r:
        for demo, steps in (
            ("demo_1", [0, 1, 2, 3]),  # one slice
            ("demo_1", [1, 3]),  # every other step: row by row
            ("demo_1", [3, 0, -1, 0]),  # any order, repeats, from the end: row by row
            ("demo_0", [2]),
            ("demo_2", [0, 1]),  # with proprio
        ):
            many = r.observations(demo, steps)
            assert len(many) == len(steps)
            for t, obs in zip(steps, many):
                assert_obs_equal(r.observation(demo, t), obs)
        only = r.observations("demo_1", [0, 2], cameras=["robot0_eye_in_hand"])
        assert [tuple(o.cameras) for o in only] == [("robot0_eye_in_hand",)] * 2
        assert r.observations("demo_1", []) == []
        with pytest.raises(IndexError, match=r"demo_1 step 4 out of range"):
            r.observations("demo_1", [0, 4])
        with pytest.raises(DemoFileError, match="no demo 'demo_9'"):
            r.observations("demo_9", [0])


def test_read_many_steps_names_the_bad_step(demo_file: Path) -> None:
    with h5py.File(demo_file, "r+") as f:  # corrupt one stored step behind the writer
        f[c.HDF5_DATA]["demo_1"][c.HDF5_OBS][camera_keys(CAM)["depth"]][2, 0, 0] = np.nan
    with DemoReader(demo_file) as r:
        where = rf"{esc(demo_file)} demo_1 step 2 camera '{CAM}': `depth` has 1 invalid"
        with pytest.raises(ObservationError, match=where):
            r.observations("demo_1", [0, 1, 2, 3])
        assert len(r.observations("demo_1", [0, 1, 2, 3], validate=False)) == 4
        steps = r.iter_observations("demo_1")  # read in groups, still checked step by step:
        for t in (0, 1):  # the good steps before the bad one come out first
            assert_obs_equal(r.observation("demo_1", t), next(steps))
        with pytest.raises(ObservationError, match=where):
            next(steps)


# --- resumability and crash safety --------------------------------------------------------


def test_numbering_resumes_in_existing_file(demo_file: Path) -> None:
    with DemoWriter(demo_file, env_args={"env_name": "Lift", "robots": ["Panda"]}) as w:
        assert w.demo_keys == ("demo_0", "demo_1", "demo_2")
        assert w.next_demo_key() == "demo_3"
        assert w.append_demo(make_steps(5, 2), make_actions(5, 2)) == "demo_3"
    with DemoWriter(demo_file) as w:  # env_args=None keeps the stored ones
        assert w.append_demo(make_steps(6, 1), make_actions(6, 1)) == "demo_4"
    with DemoReader(demo_file) as r:
        assert r.demo_keys == ("demo_0", "demo_1", "demo_2", "demo_3", "demo_4")
        assert r.env_args == {"env_name": "Lift", "robots": ["Panda"]}
        assert_obs_equal(make_steps(5, 2)[1], r.observation("demo_3", 1))
        with pytest.raises(DemoFileError, match=rf"{esc(demo_file)}: demo_3 has no 'states'"):
            r.states("demo_3")
    with h5py.File(demo_file, "r") as f:
        assert int(f[c.HDF5_DATA].attrs["total"]) == 9 + 2 + 1


def test_env_args_mismatch_raises(demo_file: Path) -> None:
    with pytest.raises(ValueError, match="env_args differ"):
        DemoWriter(demo_file, env_args={"env_name": "Stack"})
    with pytest.raises(ValueError, match="compression"):
        DemoWriter(demo_file, compression="zstd")


def test_leftover_tmp_group_is_invisible_and_cleaned(demo_file: Path) -> None:
    with h5py.File(demo_file, "a") as f:  # what a writer killed mid-demo leaves behind
        g = f[c.HDF5_DATA].create_group("_tmp_demo_3")
        g.create_dataset(c.HDF5_ACTIONS, data=np.zeros((5, 7), np.float32))
        g.create_group(c.HDF5_OBS).create_dataset(
            "agentview_image", data=np.zeros((2, 8, 10, 3), np.uint8)
        )
    with DemoReader(demo_file) as r:
        assert r.demo_keys == ("demo_0", "demo_1", "demo_2")
        with pytest.raises(DemoFileError, match="no demo '_tmp_demo_3'"):
            r.actions("_tmp_demo_3")
    with DemoWriter(demo_file) as w:
        assert w.next_demo_key() == "demo_3"
    with h5py.File(demo_file, "r") as f:
        assert "_tmp_demo_3" not in f[c.HDF5_DATA]
    with DemoReader(demo_file) as r:
        assert_obs_equal(make_steps(0, 3)[2], r.observation("demo_0", 2))


def test_error_mid_write_leaves_no_partial_demo(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "demos.hdf5"
    real = hdf5._write_step

    def failing(group: h5py.Group, t: int, obs: Observation) -> None:
        if t == 1:
            raise RuntimeError("disk full")
        real(group, t, obs)

    with DemoWriter(path) as w:
        monkeypatch.setattr(hdf5, "_write_step", failing)
        with pytest.raises(RuntimeError, match="disk full"):
            w.append_demo(make_steps(0, 3), make_actions(0, 3))
        monkeypatch.setattr(hdf5, "_write_step", real)
        assert w.demo_keys == ()
        assert w.append_demo(make_steps(0, 3), make_actions(0, 3)) == "demo_0"
    with h5py.File(path, "r") as f:
        assert list(f[c.HDF5_DATA]) == ["demo_0"]


def test_killed_writer_process(tmp_path: Path) -> None:
    """A writer killed (os._exit) mid-demo: earlier demos intact, the partial one invisible."""
    path = tmp_path / "demos.hdf5"
    steps_file = tmp_path / "steps.pkl"
    with steps_file.open("wb") as fh:
        pickle.dump((make_steps(0, 3), make_actions(0, 3), make_steps(1, 4)), fh)
    script = textwrap.dedent(
        f"""
        import os, pickle
        from sir_pyg.data import hdf5
        steps0, act0, steps1 = pickle.load(open({str(steps_file)!r}, "rb"))
        w = hdf5.DemoWriter({str(path)!r})
        w.append_demo(steps0, act0)
        real = hdf5._write_step
        def dying(group, t, obs):
            if t == 2:
                group.file.flush()  # make the partial demo reach the disk, then die
                os._exit(17)
            real(group, t, obs)
        hdf5._write_step = dying
        w.append_demo(steps1, act0[:1].repeat(4, axis=0))
        """
    )
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, timeout=60)
    assert proc.returncode == 17, proc.stderr.decode()
    with h5py.File(path, "r") as f:
        assert "_tmp_demo_1" in f[c.HDF5_DATA]  # the partial demo is on disk ...
    with DemoReader(path) as r:  # ... but readers do not see it
        assert r.demo_keys == ("demo_0",)
        assert_obs_equal(make_steps(0, 3)[2], r.observation("demo_0", 2))
    with DemoWriter(path) as w:  # the restarted collector cleans it and reuses the number
        assert w.demo_keys == ("demo_0",)
        assert w.append_demo(make_steps(1, 4), make_actions(1, 4)) == "demo_1"
    with h5py.File(path, "r") as f:
        assert sorted(f[c.HDF5_DATA]) == ["demo_0", "demo_1"]
        assert int(f[c.HDF5_DATA].attrs["total"]) == 7


def test_demo_keys_sorted_numerically(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group(c.HDF5_DATA)
        for key in ("demo_10", "demo_2", "demo_1", "demo_100", "mask", "demo_x"):
            data.create_group(key).create_dataset(c.HDF5_ACTIONS, data=np.zeros((1, 2)))
    with DemoReader(path) as r:
        assert r.demo_keys == ("demo_1", "demo_2", "demo_10", "demo_100")
    with DemoWriter(path) as w:
        assert w.next_demo_key() == "demo_101"


# --- errors -------------------------------------------------------------------------------

CAM = "agentview"


@pytest.mark.parametrize(
    ("dataset", "call"),
    [
        (c.HDF5_ACTIONS, "actions"),
        (c.HDF5_ACTIONS, "num_steps"),
        (c.HDF5_STATES, "states"),
        (f"{c.HDF5_OBS}/{CAM}{c.OBS_DEPTH_SUFFIX}", "observation"),
        (f"{c.HDF5_OBS}/{CAM}{c.OBS_SEGMENTATION_SUFFIX}", "observation"),
        (f"{c.HDF5_OBS}/{CAM}{c.OBS_INTRINSICS_SUFFIX}", "observation"),
        (f"{c.HDF5_OBS}/{CAM}{c.OBS_EXTRINSICS_SUFFIX}", "observation"),
        (f"{c.HDF5_OBS}/{CAM}{c.OBS_RGB_SUFFIX}", "observation_cam"),
        (c.HDF5_OBS, "observation"),
        (c.HDF5_OBS, "cameras"),
    ],
)
def test_missing_dataset_names_file_demo_key(demo_file: Path, dataset: str, call: str) -> None:
    with h5py.File(demo_file, "a") as f:
        del f[c.HDF5_DATA]["demo_1"][dataset]
    with DemoReader(demo_file) as r:
        match = rf"{esc(demo_file)}: demo_1 has no '{re.escape(dataset)}'"
        with pytest.raises(DemoFileError, match=match) as info:
            if call == "observation":
                r.observation("demo_1", 0)
            elif call == "observation_cam":
                r.observation("demo_1", 0, cameras=[CAM])
            else:
                getattr(r, call)("demo_1")
        assert isinstance(info.value, KeyError) and isinstance(info.value, ValueError)
        assert not str(info.value).startswith(("'", '"'))
        r.observation("demo_0", 0)  # other demos unaffected


@pytest.mark.parametrize(
    ("ep_meta", "match"),
    [
        (None, r"demo_1 has no 'ep_meta' attribute"),
        ("{not json", r"demo_1 'ep_meta' is not valid JSON"),
        ('["a list"]', r"demo_1 'ep_meta' must be a JSON object"),
        ('{"task": "lift"}', r"demo_1 'ep_meta' has no 'lang'"),
        ('{"lang": "  "}', r"demo_1 'ep_meta' 'lang' must be a non-empty string"),
        ('{"lang": "x", "id_to_name": {"a": "cube"}}', r"demo_1 'ep_meta' 'id_to_name'.*'a'"),
        ('{"lang": "x", "id_to_name": {"0": "cube"}}', r"demo_1 'ep_meta' 'id_to_name'.*> 0"),
        ('{"lang": "x", "relevant": "cube"}', r"demo_1 'ep_meta' 'relevant' must be a list"),
    ],
)
def test_bad_ep_meta(demo_file: Path, ep_meta: str | None, match: str) -> None:
    with h5py.File(demo_file, "a") as f:
        attrs = f[c.HDF5_DATA]["demo_1"].attrs
        if ep_meta is None:
            del attrs[c.HDF5_EP_META]
        else:
            attrs[c.HDF5_EP_META] = ep_meta
    with DemoReader(demo_file) as r:
        for call in (lambda: r.episode_meta("demo_1"), lambda: r.observation("demo_1", 0)):
            with pytest.raises(DemoFileError, match=rf"{esc(demo_file)}: {match}"):
                call()


def test_meta_without_scene_graph_entries(demo_file: Path) -> None:
    with h5py.File(demo_file, "a") as f:
        f[c.HDF5_DATA]["demo_1"].attrs[c.HDF5_EP_META] = json.dumps(
            {"lang": "lift", "task": "lift", "relevant": ["cube"]}
        )
    with DemoReader(demo_file) as r:
        assert r.missing_scene_graph_keys("demo_1") == ("ep_meta.id_to_name",)
        assert not r.has_scene_graph_keys("demo_1")
        with pytest.raises(DemoFileError, match=r"demo_1 'ep_meta' has no 'id_to_name'"):
            r.observation("demo_1", 0)


def test_missing_demo_and_file(demo_file: Path, tmp_path: Path) -> None:
    with (
        DemoReader(demo_file) as r,
        pytest.raises(DemoFileError, match=rf"{esc(demo_file)}: no demo 'demo_9'.*data/demo_9"),
    ):
        r.actions("demo_9")
    with pytest.raises(FileNotFoundError):
        DemoReader(tmp_path / "nope.hdf5")
    empty = tmp_path / "empty.hdf5"
    h5py.File(empty, "w").close()
    with pytest.raises(DemoFileError, match=rf"{esc(empty)}: no 'data' group"):
        DemoReader(empty)
    r = DemoReader(demo_file)
    r.close()
    r.close()
    with pytest.raises(ValueError, match="closed"):
        r.actions("demo_0")


# --- RoboCasa-style files -----------------------------------------------------------------


def write_robocasa_file(path: Path, env_args: bool) -> dict[str, Any]:
    rng = np.random.default_rng(3)
    meta = {"lang": "pick the apple from the counter", "layout_id": 2, "style_id": 5}
    actions = rng.normal(size=(5, 12))
    with h5py.File(path, "w") as f:
        data = f.create_group(c.HDF5_DATA)
        if env_args:
            data.attrs["env_args"] = json.dumps({"env_name": "PnPCounterToCab", "type": 1})
        demo = data.create_group("demo_0")
        demo.attrs[c.HDF5_EP_META] = json.dumps(meta)
        demo.attrs["num_samples"] = 5
        demo.create_dataset(c.HDF5_ACTIONS, data=actions)
        demo.create_dataset(c.HDF5_STATES, data=rng.normal(size=(5, 40)))
        obs = demo.create_group(c.HDF5_OBS)
        for cam in ("robot0_agentview_left", "robot0_eye_in_hand"):
            obs.create_dataset(
                f"{cam}{c.OBS_RGB_SUFFIX}", data=rng.integers(0, 256, (5, 8, 8, 3), np.uint8)
            )
        obs.create_dataset("robot0_eef_pos", data=rng.normal(size=(5, 3)))
    return {"meta": meta, "actions": actions}


@pytest.mark.parametrize("env_args", [True, False])
def test_robocasa_rgb_only_file(tmp_path: Path, env_args: bool) -> None:
    path = tmp_path / "robocasa.hdf5"
    ref = write_robocasa_file(path, env_args)
    with DemoReader(path) as r:
        assert r.demo_keys == ("demo_0",)
        assert r.num_steps("demo_0") == 5
        assert np.array_equal(r.actions("demo_0"), ref["actions"])
        assert r.states("demo_0").shape == (5, 40)
        meta = r.episode_meta("demo_0")
        assert meta.instruction == ref["meta"]["lang"]
        assert meta.task == ("PnPCounterToCab" if env_args else None)
        assert meta.relevant == frozenset()
        assert meta.id_to_name == {}
        assert meta.raw == ref["meta"]
        assert r.env_args == ({"env_name": "PnPCounterToCab", "type": 1} if env_args else None)
        assert r.cameras("demo_0") == ("robot0_agentview_left", "robot0_eye_in_hand")
        assert not r.has_scene_graph_keys("demo_0")
        missing = r.missing_scene_graph_keys("demo_0")
        assert "obs/robot0_agentview_left_depth" in missing
        assert "obs/robot0_eye_in_hand_segmentation_instance" in missing
        assert "ep_meta.id_to_name" in missing
        match = (
            rf"{esc(path)}: demo_0 has RGB only \(missing .*"
            r"'obs/robot0_agentview_left_depth'.*segmentation.*re-rendered from 'states'"
        )
        with pytest.raises(DemoFileError, match=match):
            r.observation("demo_0", 0)
        with pytest.raises(DemoFileError, match="re-rendered from 'states'"):
            r.iter_observations("demo_0")


# --- writer input validation --------------------------------------------------------------


def _assert_empty(path: Path) -> None:
    with h5py.File(path, "r") as f:
        assert list(f[c.HDF5_DATA]) == []


def test_invalid_observation_names_the_step(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    steps = make_steps(0, 3)
    frame = steps[1].cameras[CAM]
    depth = frame.depth.copy()
    depth[2, 3] = 0.0
    steps[1] = replace(steps[1], cameras={**steps[1].cameras, CAM: replace(frame, depth=depth)})
    seg_steps = make_steps(0, 3)
    frame = seg_steps[2].cameras[CAM]
    seg = frame.segmentation.copy()
    seg[0, 0] = 42
    seg_steps[2] = replace(
        seg_steps[2], cameras={**seg_steps[2].cameras, CAM: replace(frame, segmentation=seg)}
    )
    with DemoWriter(path) as w:
        where = rf"{esc(path)} demo_0 step 1 camera '{CAM}': `depth` has 1 invalid"
        with pytest.raises(ObservationError, match=where):
            w.append_demo(steps, make_actions(0, 3))
        with pytest.raises(ObservationError, match=r"demo_0 step 2 .*ids \[42\]"):
            w.append_demo(seg_steps, make_actions(0, 3))
        with pytest.raises(ObservationError, match=r"demo_0 step 0: expected an Observation"):
            w.append_demo([{"rgb": None}], make_actions(0, 1))  # type: ignore[list-item]
    _assert_empty(path)


def test_inconsistent_steps_raise(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    other_lang = make_steps(0, 2) + make_steps(1, 1, instruction="stack the cube")
    other_cams = make_steps(0, 2) + make_steps(1, 1, cameras={CAM: (8, 10)})
    other_size = make_steps(0, 2) + make_steps(
        1, 1, cameras={CAM: (8, 10), "robot0_eye_in_hand": (6, 8)}
    )
    no_proprio = make_steps(0, 2) + make_steps(1, 1, proprio=False)
    other_ids = make_steps(0, 3)
    other_ids[1] = replace(other_ids[1], id_to_name={**ID_TO_NAME, 9: "bowl"})
    with DemoWriter(path) as w:
        for steps, match in [
            (other_lang, r"demo_0 step 2: `instruction`"),
            (other_cams, r"demo_0 step 2: cameras"),
            (other_size, r"demo_0 step 2 camera 'robot0_eye_in_hand': shapes"),
            (no_proprio, r"demo_0 step 2: `proprio`"),
            (other_ids, r"demo_0 step 1: `id_to_name`"),
        ]:
            with pytest.raises(ObservationError, match=match):
                w.append_demo(steps, make_actions(0, 3))
    _assert_empty(path)


def test_mismatched_lengths_raise(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    steps = make_steps(0, 3)
    with DemoWriter(path) as w:
        with pytest.raises(ValueError, match=r"demo_0: `actions` has 2 rows but the demo has 3"):
            w.append_demo(steps, make_actions(0, 2))
        with pytest.raises(ValueError, match=r"demo_0: `states` has 4 rows but the demo has 3"):
            w.append_demo(steps, make_actions(0, 3), make_states(0, 4))
        with pytest.raises(ValueError, match=r"`actions` must be \[T, D\]"):
            w.append_demo(steps, make_actions(0, 3)[:, 0])
        bad = make_actions(0, 3)
        bad[1, 2] = np.nan
        with pytest.raises(ValueError, match=r"`actions` has non-finite"):
            w.append_demo(steps, bad)
        with pytest.raises(ValueError, match="at least one step"):
            w.append_demo([], np.zeros((0, 7), np.float32))
        with pytest.raises(ValueError, match="reserved ep_meta keys \\['lang'\\]"):
            w.append_demo(steps, make_actions(0, 3), extra_meta={"lang": "x"})
        with pytest.raises(ValueError, match="not JSON-serialisable"):
            w.append_demo(steps, make_actions(0, 3), extra_meta={"obj": object()})
    _assert_empty(path)
    with pytest.raises(ValueError, match="closed"):
        w.append_demo(steps, make_actions(0, 3))


def test_actions_cast_to_float32(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    actions = np.random.default_rng(0).normal(size=(2, 7))  # float64 in
    with DemoWriter(path) as w:
        w.append_demo(make_steps(0, 2), actions)
    with DemoReader(path) as r:
        got = r.actions("demo_0")
        assert got.dtype == np.float32
        assert np.array_equal(got, actions.astype(np.float32))
        assert r.env_args is None
