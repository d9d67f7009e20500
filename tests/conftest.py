"""Shared fixtures: a tiny generated demo file in the embedded suite's layout (camera
names, proprioception, 7-d actions) and an untrained crop encoder checkpoint."""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from sir_pyg.data.hdf5 import DemoWriter
from sir_pyg.data.observation import Observation
from sir_pyg.data.synthetic import synthetic_observation

_TMPDIR_KEY = pytest.StashKey[tuple[str, str | None]]()


def pytest_configure(config: pytest.Config) -> None:
    """Point this run's temporary files (and its subprocesses', through ``TMPDIR``) at one
    folder that :func:`pytest_unconfigure` removes: PyG writes each ``MessagePassing``
    subclass's generated module to a named temporary file it never deletes
    (``torch_geometric.template``), once per class and process, and the tests start many
    processes."""
    folder = tempfile.mkdtemp(prefix="sir_pyg_tests_")
    config.stash[_TMPDIR_KEY] = (folder, os.environ.get("TMPDIR"))
    os.environ["TMPDIR"] = folder
    tempfile.tempdir = folder


def pytest_unconfigure(config: pytest.Config) -> None:
    if _TMPDIR_KEY not in config.stash:
        return
    folder, before = config.stash[_TMPDIR_KEY]
    if before is None:
        os.environ.pop("TMPDIR", None)
    else:
        os.environ["TMPDIR"] = before
    tempfile.tempdir = None
    shutil.rmtree(folder, ignore_errors=True)


TINY_CAMERAS = ("agentview_left", "agentview_right")
TINY_STEPS = 14
TINY_DEMOS = 3


class WritesAFile:
    """Unpickling this runs ``Path.touch`` on the marker: code executed by a load."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (Path.touch, (self.marker,))


def complete_edges(sizes: list[int], gen: torch.Generator | None = None) -> torch.Tensor:
    """Block-diagonal complete digraphs without self loops (PyG's batch layout), shuffled
    when ``gen`` is given."""
    parts, offset = [], 0
    for size in sizes:
        idx = torch.arange(offset, offset + size)
        src, dst = torch.meshgrid(idx, idx, indexing="ij")
        off_diag = src != dst
        parts.append(torch.stack([src[off_diag], dst[off_diag]]))
        offset += size
    edge_index = torch.cat(parts, dim=1) if parts else torch.empty(2, 0, dtype=torch.long)
    if gen is not None:
        edge_index = edge_index[:, torch.randperm(edge_index.size(1), generator=gen)]
    return edge_index


def tiny_observation(seed: int, t: int, instruction: str = "lift the cube") -> Observation:
    """A ray-cast observation renamed to the suite's cameras, with proprioception."""
    obs = synthetic_observation(seed=seed, num_objects=3, size=48)
    frames = dict(zip(TINY_CAMERAS, obs.cameras.values()))
    proprio = np.linspace(0.0, 1.0, 9, dtype=np.float32) * (t + 1) / TINY_STEPS
    return dataclasses.replace(
        obs, cameras=frames, proprio=proprio, instruction=instruction, task="lift_cube"
    )


def write_tiny_demos(path: Path) -> Path:
    rng = np.random.default_rng(0)
    with DemoWriter(path) as writer:
        for demo in range(TINY_DEMOS):
            instruction = ["lift the cube", "stack the cube"][demo % 2]
            obs = [tiny_observation(100 * demo + t, t, instruction) for t in range(TINY_STEPS)]
            actions = rng.uniform(-1, 1, size=(TINY_STEPS, 7)).astype(np.float32)
            writer.append_demo(obs, actions)
    return path


@pytest.fixture(scope="session")
def tiny_demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_demos(tmp_path_factory.mktemp("tiny_demos") / "demos.hdf5")


@pytest.fixture(scope="session")
def tiny_crop_encoder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from sir_pyg.encoders import ResNet8, save_encoder

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("tiny_encoders") / "crop_resnet8.pt"
    save_encoder(ResNet8(embedding_dim=37), path)
    return path


@pytest.fixture
def data_work(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The stages that would collect, pre-train or build the cache, and the data module's
    hooks: a call is recorded and stops the run (for tests of settings that must be
    refused before any data work)."""
    from sir_pyg.data.datamodule import DemoDataModule

    calls: list[str] = []

    def refuse(name: str) -> Callable[..., None]:
        def hook(*args: object, **kwargs: object) -> None:
            calls.append(name)
            raise AssertionError(f"{name} ran for a refused setting")

        return hook

    monkeypatch.setattr(DemoDataModule, "prepare_data", refuse("prepare_data"))
    monkeypatch.setattr(DemoDataModule, "setup", refuse("setup"))
    for stage in ("collect_demos", "pretrain_encoders", "build_cache"):  # what the CLI calls
        monkeypatch.setattr(f"sir_pyg.pipeline.{stage}", refuse(stage))
    return calls


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """One torch thread for a module: on a machine shared with other jobs, OpenMP's
    spinning threads make small networks many times slower with two."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
