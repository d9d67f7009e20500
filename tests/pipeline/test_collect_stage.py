"""The collection stage: it collects only missing demo slots (so a finished file, and the
scene-graph cache keyed on it, stay untouched), names bad settings, and its collector
process reports failures and dies with its parent."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sir_pyg.data.datamodule import DemoDataModule
from sir_pyg.data.hdf5 import DemoReader, DemoWriter
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.envs.collect import check_collection_settings, collect_in_subprocess
from sir_pyg.envs.make_env import DEFAULT_CAMERAS
from sir_pyg.pipeline import DemoCollection, collect_demos

pytest.importorskip("robosuite")


def write(path: Path, episodes: int) -> None:
    with DemoWriter(path) as writer:
        for ep in range(episodes):
            obs = [
                dataclasses.replace(synthetic_observation(seed=t, size=32), task="lift_red_cube")
                for t in range(3)
            ]
            writer.append_demo(obs, np.zeros((3, 7), np.float32), extra_meta={"episode": ep})


def test_complete_file_is_not_reopened(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "demos.hdf5"
    write(path, 2)
    stamp = path.stat().st_mtime_ns
    calls: list[list[str]] = []

    def fake(out: Path, tasks: list[str], *args: object, **kwargs: object) -> bool:
        calls.append(tasks)
        return True

    monkeypatch.setattr("sir_pyg.pipeline.collect.collect_in_subprocess", fake)
    col = DemoCollection(tasks=("lift_red_cube",), demos_per_task=2)
    outcome = collect_demos(path, col, DEFAULT_CAMERAS, progress=False)
    assert calls == [] and path.stat().st_mtime_ns == stamp
    assert (outcome.ran, outcome.wanted, outcome.missing_before) == (False, 2, 0)
    more = DemoCollection(tasks=("lift_red_cube",), demos_per_task=3)
    outcome = collect_demos(path, more, DEFAULT_CAMERAS, progress=False)
    assert calls == [["lift_red_cube"]] and (outcome.ran, outcome.missing_before) == (True, 1)


def test_settings_are_checked_when_built() -> None:
    lift = DemoCollection(tasks=("lift",)).task_ids
    assert len(lift) == 5 and all(t.startswith("lift_") for t in lift)
    assert DemoCollection(tasks=("lift_red_cube", "lift")).task_ids[0] == "lift_red_cube"
    assert len(DemoCollection(tasks=("all",)).task_ids) == 21
    assert len(DemoCollection(tasks=("lift_red_cube",), demos_per_task=3).wanted_slots()) == 3
    with pytest.raises(ValueError, match=r"collect.tasks: .*unknown task or family 'jump'"):
        DemoCollection(tasks=("jump",))
    with pytest.raises(ValueError, match=r"collect.tasks must be a list of names"):
        DemoCollection(tasks="lift")  # type: ignore[arg-type]
    for key, value in (("demos_per_task", 0), ("workers", 1.5), ("image_size", True)):
        with pytest.raises(ValueError, match=rf"collect.{key} must be an int >= 1"):
            DemoCollection(**{key: value})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"collect.seed must be an int >= 0, got -1"):
        DemoCollection(seed=-1)
    for noise in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"collect.noise must be >= 0 and finite"):
            DemoCollection(noise=noise)


def test_cameras_outside_the_suite_are_refused_before_collecting(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"cameras must be among .* got \['robot0_eye'\]"):
        collect_demos(tmp_path / "d.hdf5", DemoCollection(), ["robot0_eye"], progress=False)
    assert not (tmp_path / "d.hdf5").exists()


def test_missing_file_is_an_error_naming_the_stage(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"does not exist; collect it with .*collect"):
        DemoDataModule(str(tmp_path / "none.hdf5")).prepare_data()
    with pytest.raises(FileNotFoundError, match="does not exist; collect it"):
        DemoDataModule(str(tmp_path / "none.hdf5")).setup()


def test_the_stage_collects_missing_demos_in_its_own_process(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """The real collection, through ``python -m sir_pyg.envs.collect`` (its workers then do
    not re-import the Lightning CLI): the file gets the demos, with the settings asked for."""
    path = tmp_path / "demos.hdf5"
    col = DemoCollection(
        tasks=("lift_red_cube",), demos_per_task=1, workers=1, noise=0.1, image_size=32
    )
    cameras = ("agentview_left", "agentview_right")
    outcome = collect_demos(path, col, cameras, progress=False)
    assert outcome.ran and outcome.missing_after == 0
    assert "total" in capfd.readouterr().out  # the collector's report is passed through
    with DemoReader(path) as r:
        (key,) = r.demo_keys
        meta = r.episode_meta(key)
        assert meta.task == "lift_red_cube" and meta.raw["noise"] == 0.1
        assert meta.raw["collector"] == "sir_pyg.envs.collect"  # not "__main__"
        assert r.cameras(key) == cameras
        frame = r.observation(key, 0).cameras[cameras[0]]
        assert frame.rgb.shape == (32, 32, 3)


def test_failed_collection_process_raises_with_its_error_and_command(tmp_path: Path) -> None:
    out = tmp_path / "demos.hdf5"
    with pytest.raises(RuntimeError) as info:
        collect_in_subprocess(out, ["lift_red_cube"], 1, image_size=0, progress=False)
    msg = str(info.value)
    assert f"demo collection into {str(out)!r} failed (exit code 2)" in msg
    assert "error: image_size must be an integer >= 1, got 0" in msg
    assert "-m sir_pyg.envs.collect --out" in msg and "--image-size 0" in msg
    with pytest.raises(RuntimeError, match=r"failed \(exit code 2\): .*unknown task or family"):
        collect_in_subprocess(out, ["lift_purple_blob"], 1, progress=False)
    assert not out.exists()


def _collectors_of(out: Path) -> list[int]:
    """Pids of the ``python -m sir_pyg.envs.collect --out <out>`` processes."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"sir_pyg.envs.collect" in argv and os.fsencode(out) in argv:
            pids.append(int(entry.name))
    return pids


def _children_of(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        try:
            stat = (entry / "stat").read_text() if entry.name.isdigit() else ""
        except OSError:
            continue
        if stat and int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(entry.name))
    return out


def _alive(pids: list[int]) -> list[int]:
    return [p for p in pids if Path(f"/proc/{p}").exists()]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_collection_processes_die_with_the_process_that_started_them(tmp_path: Path) -> None:
    """A trainer killed with ``kill -9`` must leave no collection behind: the orphan would
    go on writing the file that a re-run opens too, and orphaned pool workers would wait
    for their next job forever (~1 GB each, seen)."""
    out = tmp_path / "demos.hdf5"
    script = (
        "from sir_pyg.envs.collect import collect_in_subprocess\n"
        f"collect_in_subprocess({str(out)!r}, ['lift'], 50, workers=2, image_size=32,"
        " progress=False)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.DEVNULL)
    procs: list[int] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            collectors = _collectors_of(out)
            procs = collectors + [w for c in collectors for w in _children_of(c)]
            if len(procs) >= 3:  # the collection process and its two workers
                break
            time.sleep(0.2)
        assert len(procs) >= 3, f"the collection did not start its workers: {procs}"
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 20
    while _alive(procs) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = _alive(procs)
    for pid in left:  # do not leave orphans behind when the test fails
        os.kill(pid, signal.SIGKILL)
    assert left == []


def test_crashed_collection_is_an_error_not_a_partial_success(tmp_path: Path) -> None:
    """A collector that dies on an exception used to exit 1, the code of "some slots stayed
    empty": the caller took the crash for a partial collection and went on."""
    out = tmp_path / "demos.hdf5"
    write(out, 2)
    with open(out, "r+b") as f:
        f.truncate(out.stat().st_size - 1)
    with pytest.raises(RuntimeError) as info:
        collect_in_subprocess(out, ["lift_red_cube"], 3, workers=1, progress=False)
    msg = str(info.value)
    assert f"demo collection into {str(out)!r} failed" in msg
    assert "cannot be opened as an HDF5 demo file" in msg and "sir_pyg.data.repair" in msg
    a_dir = tmp_path / "a_dir"
    a_dir.mkdir()
    with pytest.raises(RuntimeError, match=r"a_dir.*is a directory, not a demo file"):
        collect_in_subprocess(a_dir, ["lift_red_cube"], 1, workers=1, progress=False)


def test_partial_collection_stops_the_run_unless_asked_for(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "demos.hdf5"
    write(path, 1)  # slot 0 of 2; the "collection" below leaves slot 1 empty
    monkeypatch.setattr(
        "sir_pyg.pipeline.collect.collect_in_subprocess", lambda *args, **kwargs: False
    )
    col = DemoCollection(tasks=("lift_red_cube",), demos_per_task=2)
    with pytest.raises(RuntimeError, match=r"1 of 2 demo slots stayed empty.*allow_partial=true"):
        collect_demos(path, col, DEFAULT_CAMERAS, progress=False)
    partial = dataclasses.replace(col, allow_partial=True)
    with pytest.warns(UserWarning, match=r"1 of 2 demo slots stayed empty; going on"):
        outcome = collect_demos(path, partial, DEFAULT_CAMERAS, progress=False)
    assert outcome.missing_after == 1


def test_resuming_with_another_seed_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    with DemoWriter(path) as writer:
        obs = [
            dataclasses.replace(synthetic_observation(seed=t, size=32), task="lift_red_cube")
            for t in range(3)
        ]
        meta = {"episode": 0, "base_seed": 3, "noise": 0.0, "collector": "sir_pyg.envs.collect"}
        writer.append_demo(obs, np.zeros((3, 7), np.float32), extra_meta=meta)
    check_collection_settings(path, 0.0, 3)
    check_collection_settings(path, 0.0)  # no seed asked: not compared
    with pytest.raises(
        ValueError, match=r"demo 'demo_0' was collected with base seed 3; .* seed 4"
    ):
        check_collection_settings(path, 0.0, 4)
    col = DemoCollection(tasks=("lift_red_cube",), demos_per_task=2, seed=4)
    with pytest.raises(ValueError, match="base seed 3"):
        collect_demos(path, col, DEFAULT_CAMERAS, progress=False)
