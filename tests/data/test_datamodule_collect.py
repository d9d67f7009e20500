"""DemoDataModule.prepare_data: collects only missing demo slots (so a finished file, and
the scene-graph cache keyed on it, stay untouched) and names bad task lists."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from sir_pyg.data.datamodule import DemoCollection, DemoDataModule, suite_tasks
from sir_pyg.data.hdf5 import DemoWriter
from sir_pyg.data.synthetic import synthetic_observation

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
    monkeypatch.setattr(DemoDataModule, "_collect", lambda self, tasks: calls.append(tasks))
    col = DemoCollection(tasks=("lift_red_cube",), demos_per_task=2)
    DemoDataModule(str(path), collect=col, progress=False).prepare_data()
    assert calls == [] and path.stat().st_mtime_ns == stamp
    more = DemoCollection(tasks=("lift_red_cube",), demos_per_task=3)
    DemoDataModule(str(path), collect=more, progress=False).prepare_data()
    assert calls == [["lift_red_cube"]]


def test_suite_tasks() -> None:
    lift = suite_tasks(["lift"])
    assert len(lift) == 5 and all(t.startswith("lift_") for t in lift)
    assert suite_tasks(["lift_red_cube", "lift"])[0] == "lift_red_cube"
    assert len(suite_tasks(["all"])) == 21
    with pytest.raises(ValueError, match=r"unknown task or family 'jump'"):
        suite_tasks(["jump"])


def test_missing_file_without_collection_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist; collect it"):
        DemoDataModule(str(tmp_path / "none.hdf5")).prepare_data()
