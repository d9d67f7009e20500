"""Reading the frames of a demo file for pre-training: every ``every``-th step of every demo,
split into per-view object masks by :class:`~sir_pyg.data.transforms.ExtractInstances`."""

from __future__ import annotations

import fnmatch
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from sir_pyg.data.hdf5 import DemoReader
from sir_pyg.data.observation import ObservationError, validate_observation
from sir_pyg.data.transforms.extract_instances import ExtractInstances, Views

__all__ = [
    "Frame",
    "ObjectDatasetBase",
    "check_demo_file",
    "check_every",
    "is_excluded",
    "iter_frames",
    "name_filter",
]


@dataclass(frozen=True)
class Frame:
    """One step of one demo, split into per-view node sets (``views`` may be empty)."""

    demo_index: int
    demo: str
    step: int
    views: Views


def check_every(every: object) -> int:
    """Raise unless ``every`` is a positive ``int``; return it."""
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"`every` must be a positive int, got {every!r}")
    return every


def name_filter(exclude: Sequence[str]) -> tuple[str, ...]:
    """Check ``exclude`` (instance names or :mod:`fnmatch` patterns) and return it as a tuple."""
    if isinstance(exclude, str):
        raise ValueError(f"`exclude` must be a sequence of names, not a string: {exclude!r}")
    patterns = tuple(exclude)
    for p in patterns:
        if not isinstance(p, str) or not p:
            raise ValueError(f"`exclude` entries must be non-empty strings, got {p!r}")
    return patterns


def is_excluded(name: str, patterns: tuple[str, ...]) -> bool:
    """Whether ``name`` matches one of the :mod:`fnmatch` ``patterns`` (case-sensitive)."""
    return any(fnmatch.fnmatchcase(name, p) for p in patterns)


def check_demo_file(path: str | os.PathLike[str], who: str) -> Path:
    """Raise a ``FileNotFoundError`` naming ``who`` unless ``path`` is an existing file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"{who}: demo file '{path}' does not exist (write one with "
            "sir_pyg.data.hdf5.DemoWriter or the simulator's demo collector)"
        )
    if path.is_dir():
        raise IsADirectoryError(f"{who}: demo file '{path}' is a directory, not an HDF5 file")
    return path


def iter_frames(
    path: str | os.PathLike[str],
    cameras: Sequence[str] | None,
    every: int,
    min_pixels: int,
    opening: int,
    desc: str,
    progress: bool,
) -> Iterator[Frame]:
    """Yield steps ``0, every, 2·every, ...`` of every demo of ``path`` as :class:`Frame`.

    Observations are validated (invalid depth allowed: the point datasets skip those pixels);
    a frame in which no instance survives the mask cleaning in any camera comes back with
    empty ``views`` instead of raising. A tqdm bar counts the frames.

    Args:
        path: the demo file.
        cameras: cameras to read (``None``: all cameras of each demo).
        every: step stride.
        min_pixels: masks with fewer pixels after cleaning are dropped.
        opening: side of the opening's structuring element (``0``/``1``: none).
        desc: the progress bar's label.
        progress: show the progress bar.
    """
    extract = ExtractInstances(
        list(cameras) if cameras is not None else None, min_pixels, opening, True
    )
    with DemoReader(path) as reader:
        demos = reader.demo_keys
        total = sum(len(range(0, reader.num_steps(d), every)) for d in demos)
        with tqdm(total=total, desc=desc, unit="frame", disable=not progress) as bar:
            for i, demo in enumerate(demos):
                steps = range(0, reader.num_steps(demo), every)
                observations = reader.iter_observations(demo, every, cameras, validate=False)
                for t, obs in zip(steps, observations):
                    where = f"{reader.path} {demo} step {t}"
                    validate_observation(obs, where, allow_invalid_depth=True)
                    try:
                        views = extract.forward(obs, where)
                    except ObservationError:
                        # The observation is valid (checked above): no instance is visible.
                        views = {}
                    yield Frame(i, demo, t, views)
                    bar.update(1)


class ObjectDatasetBase(Dataset):
    """Bookkeeping shared by the object datasets: where each sample comes from.

    Attributes:
        path: the demo file.
        demos: the demo keys of the file, in file order.
        demo_index: ``[M]`` long, index into :attr:`demos` of each sample's demo.
        steps: ``[M]`` long, each sample's step.
        camera_names: the cameras that gave samples; :attr:`camera_index` ``[M]`` indexes it.
        names: each sample's instance name.
        num_frames: frames read (``every``-th steps of all demos).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = check_demo_file(path, type(self).__name__)
        with DemoReader(self.path) as reader:
            self.demos: list[str] = list(reader.demo_keys)
        self.demo_index = torch.zeros(0, dtype=torch.long)
        self.steps = torch.zeros(0, dtype=torch.long)
        self.camera_names: list[str] = []
        self.camera_index = torch.zeros(0, dtype=torch.long)
        self.names: list[str] = []
        self.num_frames = 0

    def _set_sources(
        self,
        demo_index: list[int],
        steps: list[int],
        cameras: list[str],
        names: list[str],
    ) -> None:
        self.demo_index = torch.tensor(demo_index, dtype=torch.long)
        self.steps = torch.tensor(steps, dtype=torch.long)
        self.camera_names = list(dict.fromkeys(cameras))
        lookup = {cam: i for i, cam in enumerate(self.camera_names)}
        self.camera_index = torch.tensor([lookup[c] for c in cameras], dtype=torch.long)
        self.names = list(names)

    def _no_sample(self, what: str, settings: str) -> ValueError:
        return ValueError(
            f"{type(self).__name__}: '{self.path}' yields no {what} ({self.num_frames} frames "
            f"read from {len(self.demos)} demos with {settings}); check the file's demos, "
            "cameras and instance segmentation, or lower `min_pixels`/`every`"
        )

    def indices_of_demos(self, demos: Sequence[str]) -> list[int]:
        """Indices of the samples taken from ``demos`` (keys of :attr:`demos`)."""
        unknown = sorted(set(demos) - set(self.demos))
        if unknown:
            raise ValueError(f"{type(self).__name__}: unknown demos {unknown}")
        wanted = torch.tensor([self.demos.index(d) for d in demos], dtype=torch.long)
        return torch.isin(self.demo_index, wanted).nonzero().view(-1).tolist()

    def __len__(self) -> int:
        return int(self.demo_index.numel())

    def _check_index(self, index: int) -> int:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"{type(self).__name__}: index {index} out of range ({n} samples)")
        return index % n

    def source(self, index: int) -> dict[str, object]:
        """``{"demo", "step", "camera", "name"}`` of sample ``index``."""
        i = self._check_index(index)
        return {
            "demo": self.demos[int(self.demo_index[i])],
            "step": int(self.steps[i]),
            "camera": self.camera_names[int(self.camera_index[i])],
            "name": self.names[i],
        }
