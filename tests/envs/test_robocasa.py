"""RoboCasa adapter, pure parts: labels, relevant sets, k, lookup table, v0.2 HDF5 and v1
LeRobot layouts on small files written here (RoboCasa itself cannot run here)."""

from __future__ import annotations

import gzip
import importlib.util
import json
import pickle
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from sir_pyg.data.hdf5 import DemoFileError, DemoReader
from sir_pyg.data.observation import CameraFrame, Observation
from sir_pyg.envs.protocol import EnvFactory, conformance_errors
from sir_pyg.envs.robocasa import (
    ATOMIC_TASKS,
    DEFAULT_CAMERAS,
    RELEVANT_NODES,
    ROLLOUT_HORIZON,
    TASK_FAMILIES,
    TASK_K,
    RoboCasaDemoReader,
    RoboCasaEnv,
    RoboCasaEnvFactory,
    RoboCasaLeRobotReader,
    SegmentationLabels,
    node_label,
    relevant_nodes,
    task_k,
)

#: An instruction per door task, as RoboCasa's ManipulateDoor words them.
DOOR_LANG = {
    "OpenSingleDoor": "open the microwave door",
    "CloseSingleDoor": "close the cabinet door",
    "OpenDoubleDoor": "open the cabinet doors",
    "CloseDoubleDoor": "close the cabinet doors",
}
#: k per task as in the authors' release.
EXPECTED_K = {
    "PnPCabToCounter": 6,
    "PnPCounterToCab": 6,
    **{
        t: 5
        for t in (
            "PnPCounterToSink",
            "PnPSinkToCounter",
            "PnPCounterToMicrowave",
            "PnPMicrowaveToCounter",
            "PnPCounterToStove",
            "PnPStoveToCounter",
            "CoffeeServeMug",
            "CoffeeSetupMug",
        )
    },
    "OpenDrawer": 4,
    "CloseDrawer": 4,
    **dict.fromkeys(DOOR_LANG, 3),
    **{
        t: 3
        for t in (
            "TurnOnStove",
            "TurnOffStove",
            "TurnOnSinkFaucet",
            "TurnOffSinkFaucet",
            "TurnSinkSpout",
            "TurnOnMicrowave",
            "TurnOffMicrowave",
            "CoffeePressButton",
        )
    },
}


def test_importing_the_adapter_imports_no_simulator() -> None:
    code = (
        "import sys, sir_pyg.envs.robocasa; "
        "print(any(m.split('.')[0] in ('robocasa', 'robosuite', 'mujoco') for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.skipif(importlib.util.find_spec("robocasa") is not None, reason="robocasa present")
def test_env_without_robocasa_says_how_to_install() -> None:
    with pytest.raises(ImportError, match=r"RoboCasa is not installed.*pip install -e robocasa"):
        RoboCasaEnv("PnPCounterToCab")
    with pytest.raises(ValueError, match="unknown RoboCasa atomic task 'PnPFridge'"):
        RoboCasaEnv("PnPFridge")


# --- the environment protocol (structurally: RoboCasa itself cannot run here) ---------------


def test_robocasa_env_implements_the_protocol() -> None:
    """Every member of RolloutEnv, with its parameters (``task`` is set per instance)."""
    assert conformance_errors(RoboCasaEnv) == []
    assert "task" in RoboCasaEnv.__annotations__ and isinstance(RoboCasaEnv.action_dim, property)


def test_robocasa_factory_describes_the_atomic_tasks() -> None:
    factory = RoboCasaEnvFactory()
    assert isinstance(factory, EnvFactory) and conformance_errors(factory, EnvFactory) == []
    tuned = RoboCasaEnvFactory(robot="PandaOmron", env_kwargs={"use_distractors": True})
    for f in (factory, tuned):
        assert pickle.loads(pickle.dumps(f)) == f
    assert hash(factory) == hash(RoboCasaEnvFactory()) and factory != tuned
    assert list(factory.tasks) == list(ATOMIC_TASKS)
    for task, info in factory.tasks.items():
        assert (info.name, info.family, info.instruction) == (task, TASK_FAMILIES[task], "")
        assert info.relevant == RELEVANT_NODES[task] and info.horizon == ROLLOUT_HORIZON
    sizes = {f: sum(v == f for v in TASK_FAMILIES.values()) for f in set(TASK_FAMILIES.values())}
    assert sizes == {
        "pnp": 8,
        "doors": 4,
        "drawers": 2,
        "knobs": 2,
        "levers": 3,
        "buttons": 3,
        "insertion": 2,
    }
    assert factory.resolve_tasks("doors") == sorted(DOOR_LANG)
    assert factory.resolve_tasks(["OpenDrawer", "drawers"]) == ["OpenDrawer", "CloseDrawer"]
    assert factory.resolve_tasks("all") == sorted(ATOMIC_TASKS)
    with pytest.raises(ValueError, match="unknown task or family 'lift'"):
        factory.resolve_tasks("lift")
    assert factory.default_cameras == DEFAULT_CAMERAS and factory.max_distractors == 0
    assert factory.distractor_names(0) == []
    with pytest.raises(ValueError, match=r"distractors must be in 0\.\.0 for RoboCasa"):
        factory.distractor_names(1)


def test_runner_settings_resolve_against_robocasa_tasks() -> None:
    from sir_pyg.eval.runner import resolve_distractors, resolve_horizons

    factory = RoboCasaEnvFactory()
    got = resolve_horizons(["PnPCounterToCab", "OpenDrawer"], {"pnp": 300}, factory)
    assert got == {"PnPCounterToCab": 300, "OpenDrawer": ROLLOUT_HORIZON}
    with pytest.raises(ValueError, match=r"horizons: unknown key\(s\) \['lift'\]"):
        resolve_horizons(["OpenDrawer"], {"lift": 100}, factory)
    assert resolve_distractors([0], factory) == [0]
    with pytest.raises(ValueError, match=r"distractors must be in 0\.\.0, got 1"):
        resolve_distractors([0, 1], factory)


class _IdleAgent:
    def reset(self) -> None: ...

    def plan(self, obs: Observation) -> Any:
        raise AssertionError("no RoboCasa kitchen can be made here")


@pytest.mark.skipif(importlib.util.find_spec("robocasa") is not None, reason="robocasa present")
def test_runner_evaluates_robocasa_through_its_factory(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tasks, horizons and cameras resolve; making the kitchen is where RoboCasa is needed."""
    from sir_pyg.eval.runner import run

    monkeypatch.setenv("MUJOCO_GL", "egl")  # prepare() then looks for no GL library
    with pytest.raises(ImportError, match=r"RoboCasa is not installed.*pip install -e robocasa"):
        run(_IdleAgent, "drawers", 1, env_factory=RoboCasaEnvFactory(), progress=False)


def test_the_24_atomic_tasks_and_their_k() -> None:
    assert len(ATOMIC_TASKS) == len(set(ATOMIC_TASKS)) == 24
    assert set(ATOMIC_TASKS) == set(RELEVANT_NODES) == set(TASK_K) == set(EXPECTED_K)
    for task in ATOMIC_TASKS:
        assert task_k(task) == EXPECTED_K[task], task
        nodes = relevant_nodes(task, DOOR_LANG.get(task))
        assert len(nodes) == task_k(task), (task, sorted(nodes))
        assert {"PandaMobile", "PandaGripper"} <= nodes
    with pytest.raises(ValueError, match="choose from"):
        task_k("MakeCoffee")


def test_relevant_sets_name_the_task_fixtures_and_object() -> None:
    assert relevant_nodes("PnPCounterToMicrowave") == {
        "PandaMobile",
        "PandaGripper",
        "Microwave",
        "Counter",
        "obj",
    }
    assert relevant_nodes("PnPCabToCounter") >= {"HingeCabinet", "SingleCabinet", "Counter", "obj"}
    assert relevant_nodes("OpenDrawer") == {"PandaMobile", "PandaGripper", "Drawer", "Counter"}
    assert relevant_nodes("TurnSinkSpout") == {"PandaMobile", "PandaGripper", "Sink"}
    assert relevant_nodes("CoffeeSetupMug") == {
        "PandaMobile",
        "PandaGripper",
        "Counter",
        "CoffeeMachine",
        "obj",
    }


def test_door_tasks_take_their_door_from_the_instruction() -> None:
    base = {"PandaMobile", "PandaGripper"}
    assert relevant_nodes("OpenSingleDoor", "open the microwave door") == base | {"Microwave"}
    assert relevant_nodes("CloseSingleDoor", "Close the cabinet door") == base | {"SingleCabinet"}
    assert relevant_nodes("OpenDoubleDoor", "open the cabinet doors") == base | {"HingeCabinet"}
    assert relevant_nodes("CloseDoubleDoor", "close the drawer doors") == base | {"Drawer"}
    with pytest.raises(ValueError, match="give it"):
        relevant_nodes("OpenSingleDoor")
    with pytest.raises(ValueError, match="names no door"):
        relevant_nodes("OpenSingleDoor", "open the fridge")


def test_node_labels_follow_the_papers_naming() -> None:
    assert node_label("robot0", "PandaMobile") == "PandaMobile"
    assert node_label("robot0", "PandaOmron") == "PandaMobile"  # RoboCasa v1's robot
    assert node_label("gripper0_right", "PandaGripper") == "PandaGripper"
    assert node_label("mobilebase0", "OmronMobileBase") == "OmronMobileBase"
    for inst in ("obj", "container", "obj_container", "distr_counter_1", "distr_sink"):
        assert node_label(inst, "MJCFObject") == inst
    assert node_label("counter_main_main_group", "Counter") == "Counter"
    assert node_label("upper_cab_2", "HingeCabinet") == "HingeCabinet"
    assert node_label("floor_room", "Floor") == "Floor"
    with pytest.raises(ValueError, match="non-empty"):
        node_label("", "Counter")


def test_segmentation_labels_merge_classes_and_map_renders() -> None:
    table = SegmentationLabels(
        {
            0: ("robot0", "PandaMobile"),
            1: ("gripper0_right", "PandaGripper"),
            2: ("upper_cab_1", "HingeCabinet"),
            3: ("upper_cab_2", "HingeCabinet"),
            5: ("obj", "MJCFObject"),
        },
        ngeom=7,
    )
    assert table.names == ["HingeCabinet", "PandaGripper", "PandaMobile", "obj"]
    ids = {n: i for i, n in table.id_to_name.items()}
    assert table.lut.tolist() == [0, ids["PandaMobile"], ids["PandaGripper"], 1, 1, 0, 4, 0]
    geom, site = 5, 6  # mjOBJ_GEOM, mjOBJ_SITE
    seg = np.array([[[geom, 2], [geom, 3], [site, 2]], [[geom, 5], [-1, -1], [geom, 99]]])
    out = table.map(seg, geom_type=geom)
    assert out.dtype == np.int32
    assert out.tolist() == [[1, 1, 0], [4, 0, 0]]
    assert "4 labels" in repr(table)
    with pytest.raises(ValueError, match=r"\[H, W, 2\]"):
        table.map(np.zeros((2, 2)), geom_type=geom)
    with pytest.raises(ValueError, match="out of range"):
        SegmentationLabels({9: ("obj", "MJCFObject")}, ngeom=4)


# --- v0.2 HDF5 -------------------------------------------------------------------------------

CAMS = ("robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand")
T, H, W, S = 4, 8, 10, 30


def _write_v02(path: Path, env_name: str = "PnPCounterToCab") -> dict[str, Any]:
    rng = np.random.default_rng(0)
    stored: dict[str, Any] = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": env_name, "type": 1, "env_kwargs": {}})
        data.attrs["total"] = 2 * T
        for k in (2, 1):  # RoboCasa's human demos start at demo_1; written out of order
            demo = data.create_group(f"demo_{k}")
            actions = rng.normal(size=(T, 12)).astype(np.float32)
            states = rng.normal(size=(T, S))
            demo.create_dataset("actions", data=actions)
            demo.create_dataset("states", data=states)
            obs = demo.create_group("obs")
            images = {cam: rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8) for cam in CAMS}
            for cam, img in images.items():
                obs.create_dataset(f"{cam}_image", data=img)
            obs.create_dataset("robot0_gripper_qpos", data=rng.normal(size=(T, 2)))
            meta: dict[str, Any] = {
                "lang": f"pick the apple {k} from the counter and place it in the cabinet",
                "layout_id": k,
                "style_id": 3,
                "object_cfgs": [{"name": "obj"}],
            }
            demo.attrs["ep_meta"] = json.dumps(meta)
            demo.attrs["model_file"] = f"<mujoco model='kitchen{k}'/>"
            demo.attrs["num_samples"] = T
            stored[f"demo_{k}"] = {"actions": actions, "states": states, "images": images}
    return stored


class _FakeRenderer:
    """Stands in for RoboCasaEnv.render_state and records its calls."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, dict[str, Any], np.ndarray, str]] = []

    def render_state(
        self, model_xml: str, ep_meta: Mapping[str, Any], state: np.ndarray, task: str
    ) -> Observation:
        self.calls.append((model_xml, dict(ep_meta), np.array(state), task))
        frame = CameraFrame(
            rgb=np.zeros((H, W, 3), np.uint8),
            depth=np.ones((H, W), np.float32),
            segmentation=np.ones((H, W), np.int32),
            intrinsics=np.eye(3),
            extrinsics=np.eye(4),
        )
        return Observation(
            cameras={CAMS[0]: frame},
            id_to_name={1: "PandaMobile", 2: "PandaGripper"},
            instruction=str(ep_meta["lang"]),
            task=task,
            relevant=frozenset({"PandaMobile", "PandaGripper"}),
        )


def test_v02_hdf5_layout_reads_language_actions_states_and_rgb(tmp_path: Path) -> None:
    path = tmp_path / "PnPCounterToCab.hdf5"
    stored = _write_v02(path)
    with RoboCasaDemoReader(path) as reader:
        assert reader.task == "PnPCounterToCab" and reader.k() == 6
        assert reader.demo_keys == ("demo_1", "demo_2") and len(reader) == 2
        assert reader.cameras("demo_1") == CAMS
        assert reader.instruction("demo_2").startswith("pick the apple 2 from the counter")
        assert reader.relevant("demo_2") == relevant_nodes("PnPCounterToCab")
        for demo, want in stored.items():
            np.testing.assert_array_equal(reader.actions(demo), want["actions"])
            np.testing.assert_array_equal(reader.states(demo), want["states"])
            for cam in CAMS:
                np.testing.assert_array_equal(reader.rgb(demo, 2, cam), want["images"][cam][2])
        assert reader.model_xml("demo_1") == "<mujoco model='kitchen1'/>"
        assert "demos=2" in repr(reader)
        with pytest.raises(IndexError, match="out of range"):
            reader.rgb("demo_1", T, CAMS[0])
        with pytest.raises(DemoFileError, match="has no 'obs/robot0_frontview_image'"):
            reader.rgb("demo_1", 0, "robot0_frontview")


def test_v02_rgb_only_files_need_a_renderer(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    stored = _write_v02(path)
    with DemoReader(path) as plain:  # the shared reader detects RoboCasa's RGB-only files
        assert not plain.has_scene_graph_keys("demo_1")
    with RoboCasaDemoReader(path) as reader:
        with pytest.raises(DemoFileError, match=r"RGB only.*re-rendered.*RoboCasaEnv"):
            reader.observation("demo_1", 0)
        fake = _FakeRenderer()
        obs = reader.observation("demo_2", 3, renderer=fake)
        xml, meta, state, task = fake.calls[0]
        assert xml == "<mujoco model='kitchen2'/>" and task == "PnPCounterToCab"
        assert meta["layout_id"] == 2 and obs.instruction == meta["lang"]
        np.testing.assert_array_equal(state, stored["demo_2"]["states"][3])
        with pytest.raises(IndexError):
            reader.observation("demo_2", T, renderer=fake)


def test_v02_reader_rejects_unknown_tasks(tmp_path: Path) -> None:
    path = tmp_path / "lift.hdf5"
    _write_v02(path, env_name="Lift")
    with pytest.raises(DemoFileError, match=r"'Lift'.*not a RoboCasa atomic task"):
        RoboCasaDemoReader(path)
    with RoboCasaDemoReader(path, task="TurnOnStove") as reader:  # an explicit task wins
        assert reader.k() == 3


# --- v1 LeRobot ------------------------------------------------------------------------------


def _write_lerobot(root: Path, version: str = "v2.1", task: str = "OpenDoubleDoor") -> np.ndarray:
    (root / "meta").mkdir(parents=True)
    info = {
        "codebase_version": version,
        "fps": 20,
        "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": (
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        ),
        "features": {
            "observation.images.robot0_agentview_left": {"dtype": "video", "shape": [H, W, 3]},
            "observation.images.robot0_agentview_right": {"dtype": "video", "shape": [H, W, 3]},
            "action": {"dtype": "float32", "shape": [12]},
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "episodes.jsonl").write_text(
        "\n".join(
            json.dumps({"episode_index": i, "tasks": ["open the cabinet doors"], "length": T})
            for i in (0, 1)
        )
    )
    (root / "meta" / "tasks.jsonl").write_text(
        json.dumps({"task_index": 0, "task": "open the cabinet doors"})
    )
    extras = root / "extras"
    extras.mkdir()
    (extras / "dataset_meta.json").write_text(json.dumps({"env_args": {"env_name": task}}))
    states = np.arange(T * S, dtype=np.float64).reshape(T, S)
    ep = extras / "episode_000000"
    ep.mkdir()
    np.savez_compressed(ep / "states.npz", states=states)
    (ep / "ep_meta.json").write_text(json.dumps({"lang": "open the cabinet doors", "style_id": 1}))
    with gzip.open(ep / "model.xml.gz", "wb") as f:
        f.write(b"<mujoco model='kitchen'/>")
    return states


def test_lerobot_layout_metadata_states_and_paths(tmp_path: Path) -> None:
    states = _write_lerobot(tmp_path)
    reader = RoboCasaLeRobotReader(tmp_path)
    assert reader.task == "OpenDoubleDoor" and len(reader) == 2 and reader.fps == 20
    assert reader.cameras == ("robot0_agentview_left", "robot0_agentview_right")
    assert reader.data_path(1) == tmp_path / "data/chunk-000/episode_000001.parquet"
    assert reader.video_path(0, "robot0_agentview_right") == (
        tmp_path / "videos/chunk-000/observation.images.robot0_agentview_right/episode_000000.mp4"
    )
    assert reader.instruction(0) == "open the cabinet doors"
    assert reader.instruction(1) == "open the cabinet doors"  # from episodes.jsonl's tasks
    assert "HingeCabinet" in reader.relevant(0) and len(reader.relevant(0)) == 3
    np.testing.assert_array_equal(reader.states(0), states)
    assert reader.model_xml(0) == "<mujoco model='kitchen'/>"
    with pytest.raises(KeyError, match="no episode 7"):
        reader.states(7)
    with pytest.raises(ValueError, match="no camera 'robot0_frontview'"):
        reader.video_path(0, "robot0_frontview")
    with pytest.raises(FileNotFoundError, match=r"states\.npz: missing"):
        reader.states(1)
    with pytest.raises(DemoFileError, match="RoboCasaEnv"):
        reader.observation(0, 0)
    fake = _FakeRenderer()
    reader.observation(0, 1, renderer=fake)
    np.testing.assert_array_equal(fake.calls[0][2], states[1])
    assert fake.calls[0][1]["style_id"] == 1 and fake.calls[0][3] == "OpenDoubleDoor"


def test_lerobot_v3_layout_is_refused(tmp_path: Path) -> None:
    _write_lerobot(tmp_path, version="v3.0")
    with pytest.raises(ValueError, match=r"only the LeRobot v2\.x layout"):
        RoboCasaLeRobotReader(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"info\.json: missing"):
        RoboCasaLeRobotReader(tmp_path / "nowhere")


def test_lerobot_video_frames_decode(tmp_path: Path) -> None:
    cv2 = pytest.importorskip("cv2")
    _write_lerobot(tmp_path)
    reader = RoboCasaLeRobotReader(tmp_path)
    path = reader.video_path(0, "robot0_agentview_left")
    path.parent.mkdir(parents=True)
    size = (32, 32)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 20, size)
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write mp4")
    colours = [(200, 30, 30), (30, 200, 30), (30, 30, 200)]  # RGB
    for rgb in colours:
        writer.write(np.full((*size, 3), rgb[::-1], np.uint8))  # OpenCV writes BGR
    writer.release()
    frames = reader.frames(0, "robot0_agentview_left")
    assert frames.shape == (3, 32, 32, 3) and frames.dtype == np.uint8
    for frame, rgb in zip(frames, colours, strict=True):
        assert np.abs(frame.reshape(-1, 3).mean(0) - rgb).max() < 20  # lossy codec


def test_lerobot_actions_from_parquet(tmp_path: Path) -> None:
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    _write_lerobot(tmp_path)
    reader = RoboCasaLeRobotReader(tmp_path)
    actions = np.arange(T * 12, dtype=np.float32).reshape(T, 12)
    path = reader.data_path(0)
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table({"action": list(actions), "frame_index": list(range(T))}), path)
    np.testing.assert_array_equal(reader.actions(0), actions)
