"""Training windows from demo files: the scene graph at step t and the action chunk t..t+T-1."""

from __future__ import annotations

import copy
import hashlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset
from torch_geometric.data import Data, InMemoryDataset
from torch_geometric.data.separate import separate
from torch_geometric.transforms import Compose
from tqdm.auto import tqdm

from sir_pyg import constants as c
from sir_pyg.data.hdf5 import DemoReader
from sir_pyg.data.observation import Observation
from sir_pyg.data.scene_graph_config import SceneGraphConfig, source_fingerprint
from sir_pyg.data.transforms import apply_many
from sir_pyg.text import TextEncoder, make_text_encoder
from sir_pyg.text.base import EmbeddingCache

#: Bump when the cache layout changes (old caches are then rebuilt, never misread).
CACHE_VERSION = 2
FUSION_KEY = "fusion"

Sample: TypeAlias = "dict[str, Data] | Data"


def action_chunk(actions: np.ndarray, t: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """``(actions[t : t + chunk], valid [chunk] bool)``; past the episode's end the last
    action is repeated and marked invalid."""
    window = actions[t : t + chunk]
    valid = np.ones(chunk, dtype=bool)
    if len(window) < chunk:
        valid[len(window) :] = False
        pad = np.repeat(actions[-1:], chunk - len(window), axis=0)
        window = np.concatenate([window, pad], axis=0)
    return window.astype(np.float32), valid


def with_sample_fields(
    out: dict[str, Data] | Data,
    fusion: bool,
    goal: Tensor,
    proprio: np.ndarray | None = None,
    action: np.ndarray | None = None,
    action_mask: np.ndarray | None = None,
    step: int | None = None,
) -> Sample:
    """Copies of the transform's graph(s) with the graph-level fields every view carries:
    ``goal [1, G]``, ``proprio [1, P]`` (when given), ``action [1, T, Da]``,
    ``action_mask [1, T]`` and ``step [1]`` (training only). Shared by the dataset and the
    rollout agent, so both build identical samples."""
    views = {FUSION_KEY: out} if fusion else out
    if not isinstance(views, dict):
        raise TypeError(f"expected a dict of per-view graphs, got {type(out).__name__}")
    result: dict[str, Data] = {}
    for cam, g in views.items():
        g = g.clone()
        g[c.GOAL] = goal.view(1, -1).float()
        if proprio is not None:
            g[c.PROPRIO] = torch.as_tensor(np.asarray(proprio), dtype=torch.float32).view(1, -1)
        if action is not None:
            g[c.ACTION] = torch.from_numpy(np.asarray(action, dtype=np.float32)).unsqueeze(0)
        if action_mask is not None:
            g[c.ACTION_MASK] = torch.from_numpy(np.asarray(action_mask, dtype=bool)).unsqueeze(0)
        if step is not None:
            g[c.STEP] = torch.tensor([step])
        if "present" in g:
            del g.present
        result[cam] = g
    return result[FUSION_KEY] if fusion else result


class DemoWindowDataset(Dataset):
    """Scene-graph training windows of a demo HDF5 file, processed once and cached.

    Sample ``i`` is the scene graph(s) of step ``t`` of one demo — a ``dict`` camera →
    ``Data`` (Split-View) or one ``Data`` (Fusion) — with graph-level ``action [1, T, Da]``
    (steps ``t .. t + T - 1``, the last action repeated past the end), ``action_mask
    [1, T]`` (``False`` on that padding), ``goal [1, G]`` (the instruction's embedding,
    computed once per distinct instruction) and ``step [1]``; every view carries them.

    The processed samples are cached in ``cache_dir`` under a key that hashes the source
    file's identity (path, size, mtime), the :class:`SceneGraphConfig` (including the
    encoder checkpoints' contents), the text encoder and the window settings: any change
    rebuilds. The cache is written to a temporary file and renamed, so a killed build
    never leaves a cache that loads.

    Args:
        path: demo HDF5 file (:mod:`sir_pyg.data.hdf5` layout).
        config: how observations become scene graphs.
        text_encoder: a :class:`~sir_pyg.text.TextEncoder` or a registry name.
            (default: ``"minilm"``)
        chunk: action chunk length ``T``. (default: ``10``)
        stride: use every ``stride``-th step. (default: ``1``)
        cache_dir: where processed samples go (default: ``<path>.cache/`` beside the file).
        progress: show a progress bar while processing. (default: ``True``)
        frames_per_batch: frames whose nodes go through the frozen encoders together.
            (default: ``32``)
    """

    def __init__(
        self,
        path: str | Path,
        config: SceneGraphConfig,
        text_encoder: TextEncoder | str = "minilm",
        chunk: int = c.ACTION_CHUNK,
        stride: int = 1,
        cache_dir: str | Path | None = None,
        progress: bool = True,
        frames_per_batch: int = 32,
    ) -> None:
        if chunk < 1 or stride < 1:
            raise ValueError(f"`chunk` and `stride` must be >= 1, got {chunk} and {stride}")
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"demo file {str(self.path)!r} does not exist")
        self.config = config
        self.text_encoder = (
            make_text_encoder(text_encoder) if isinstance(text_encoder, str) else text_encoder
        )
        self.chunk = chunk
        self.stride = stride
        self.frames_per_batch = max(1, frames_per_batch)
        self.cache_dir = Path(cache_dir) if cache_dir else self.path.with_suffix(".cache")
        self.cache_file = self.cache_dir / f"{self.path.stem}-windows-{self._key()}.pt"
        if self.cache_file.is_file():
            payload = torch.load(self.cache_file, weights_only=True)
        else:
            payload = self._process(progress)
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            tmp = self.cache_file.with_suffix(f".tmp{os.getpid()}")
            torch.save(payload, tmp)
            os.replace(tmp, self.cache_file)
        self._load(payload)

    # ------------------------------------------------------------------------------------
    def _key(self) -> str:
        parts = [
            f"v{CACHE_VERSION}",
            source_fingerprint(self.path),
            self.config.digest(),
            f"{self.text_encoder.name}:{self.text_encoder.dim}",
            f"chunk={self.chunk}",
            f"stride={self.stride}",
        ]
        return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]

    def _process(self, progress: bool) -> dict[str, Any]:
        transform = self.config.build_transform()
        fusion = self.config.single
        graphs: dict[str, list[Data]] = {}
        demo_of: list[int] = []
        steps: list[int] = []
        with DemoReader(self.path) as reader:
            demos = list(reader.demo_keys)
            if not demos:
                raise ValueError(f"{self.path}: the file has no demo")
            metas = [reader.episode_meta(d) for d in demos]
            cache = EmbeddingCache(self.text_encoder)
            cache.add(m.instruction for m in metas)
            total = sum(len(range(0, reader.num_steps(d), self.stride)) for d in demos)
            bar = tqdm(total=total, desc=f"scene graphs {self.path.name}", disable=not progress)
            for i, (demo, meta) in enumerate(zip(demos, metas)):
                actions = np.asarray(reader.actions(demo))
                goal = cache[meta.instruction].view(1, -1).float()
                steps_of_demo = list(range(0, reader.num_steps(demo), self.stride))
                for first in range(0, len(steps_of_demo), self.frames_per_batch):
                    group = steps_of_demo[first : first + self.frames_per_batch]
                    cams = list(self.config.cameras)
                    frames = [reader.observation(demo, t, cameras=cams) for t in group]
                    outputs = self._transform_frames(transform, frames, demo, group)
                    for t, frame, out in zip(group, frames, outputs):
                        window, valid = action_chunk(actions, t, self.chunk)
                        sample = with_sample_fields(
                            out,
                            fusion,
                            goal,
                            proprio=frame.proprio,
                            action=window,
                            action_mask=valid,
                            step=t,
                        )
                        views = {FUSION_KEY: sample} if fusion else sample
                        for cam, g in views.items():
                            graphs.setdefault(cam, []).append(g)
                        demo_of.append(i)
                        steps.append(t)
                    bar.update(len(group))
            bar.close()
        storage = {}
        for cam, items in graphs.items():
            data, slices = InMemoryDataset.collate(items)
            storage[cam] = {"data": data.to_dict(), "slices": dict(slices)}
        return {
            "version": CACHE_VERSION,
            "views": list(storage),
            "fusion": fusion,
            "demos": demos,
            "instructions": [m.instruction for m in metas],
            "tasks": [m.task or "" for m in metas],
            "demo_of_sample": torch.tensor(demo_of, dtype=torch.long),
            "step": torch.tensor(steps, dtype=torch.long),
            "storage": storage,
        }

    def _transform_frames(
        self, transform: Compose, frames: list[Observation], demo: str, steps: list[int]
    ) -> list[Any]:
        """Graphs of many frames with the encoders batched across them; on bad input, find
        the frame and raise naming file, demo and step."""
        try:
            return apply_many(transform, frames)
        except ValueError:
            for t, frame in zip(steps, frames):
                try:
                    transform(frame)
                except ValueError as err:
                    raise ValueError(f"{self.path} {demo} step {t}: {err}") from err
            raise

    def _load(self, payload: dict[str, Any]) -> None:
        if payload.get("version") != CACHE_VERSION:
            raise ValueError(f"{self.cache_file}: cache version {payload.get('version')} is stale")
        self.views: list[str] = list(payload["views"])
        self.fusion: bool = bool(payload["fusion"])
        self.demos: list[str] = list(payload["demos"])
        self.instructions: list[str] = list(payload["instructions"])
        self.tasks: list[str] = list(payload["tasks"])
        self.demo_of_sample: Tensor = payload["demo_of_sample"]
        self.steps: Tensor = payload["step"]
        self._storage = {
            cam: (Data.from_dict(s["data"]), s["slices"]) for cam, s in payload["storage"].items()
        }
        # Separated samples, filled on first access (as PyG's InMemoryDataset does): they
        # hold views of the storage, so the cache costs only the Data objects, and later
        # epochs skip `separate` (≈ 0.5 ms per sample and view on 2 cores).
        self._separated: dict[str, list[Data | None]] = {
            cam: [None] * len(self) for cam in self._storage
        }

    # ------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.demo_of_sample.numel())

    def get_view(self, camera: str, idx: int) -> Data:
        """Sample ``idx`` of one view: a shallow copy (setting fields on it never touches
        the dataset)."""
        cached = self._separated[camera]
        view = cached[idx]
        if view is None:
            data, slices = self._storage[camera]
            view = cached[idx] = separate(Data, data, idx, slices, decrement=False)
        return copy.copy(view)

    def __getitem__(self, idx: int) -> Sample:
        if not 0 <= idx < len(self):
            raise IndexError(f"sample {idx} out of range [0, {len(self)})")
        if self.fusion:
            return self.get_view(FUSION_KEY, idx)
        return {cam: self.get_view(cam, idx) for cam in self.views}

    def indices_of_demos(self, demos: Sequence[str]) -> list[int]:
        """Sample indices belonging to the named demos (for splits by demo)."""
        wanted = {self.demos.index(d) for d in demos}
        return [i for i, d in enumerate(self.demo_of_sample.tolist()) if d in wanted]

    @property
    def goal_dim(self) -> int:
        return int(self.text_encoder.dim)

    @property
    def action_dim(self) -> int:
        data, _ = self._storage[self.views[0]]
        return int(data[c.ACTION].size(-1))

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.path.name}, {len(self)} windows, "
            f"{len(self.demos)} demos, views={self.views})"
        )
