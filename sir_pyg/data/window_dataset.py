"""Training windows from demo files: the scene graph at step t and the action chunk t..t+T-1."""

from __future__ import annotations

import copy
import hashlib
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeAlias, cast

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset
from torch_geometric.data import Data, InMemoryDataset
from torch_geometric.data.separate import separate
from torch_geometric.transforms import Compose

from sir_pyg import constants as c
from sir_pyg.data.hdf5 import DemoFileError, DemoReader
from sir_pyg.data.observation import Observation, ObservationError
from sir_pyg.data.scene_graph import set_fields
from sir_pyg.data.scene_graph_config import SceneGraphConfig, source_fingerprint
from sir_pyg.data.transforms import apply_many
from sir_pyg.processes import no_full_gc
from sir_pyg.progress import progress_bar
from sir_pyg.text import TextEncoder, make_text_encoder
from sir_pyg.text.base import EmbeddingCache
from sir_pyg.worker_pool import WorkerPool, WorkerStartupError

#: Bump when the cache layout changes (old caches are then rebuilt, never misread).
CACHE_VERSION = 2
#: Default of ``build_timeout``: seconds a build worker may spend on one demo before it
#: counts as hung. A demo is at most a few hundred frames (tens of seconds through the crop
#: encoder on 2 cores), but a worker's first demo also compiles the encoders
#: (``torch.compile``: minutes on a slow CPU). Half an hour ends a hang without ever
#: cutting off a slow first demo.
BUILD_TIMEOUT_S = 1800.0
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
    rollout agent, so both build identical samples. The copies are shallow: ``out`` keeps
    its fields, and its tensors are shared, not cloned (the collate into a batch or into
    the cache copies them anyway; cloning took 15 % of a label+box cache build)."""
    views = {FUSION_KEY: out} if fusion else out
    if not isinstance(views, dict):
        raise TypeError(f"expected a dict of per-view graphs, got {type(out).__name__}")
    result: dict[str, Data] = {}
    for cam, g in views.items():
        g = copy.copy(g)
        fields = {c.GOAL: goal.view(1, -1).float()}
        if proprio is not None:
            fields[c.PROPRIO] = torch.as_tensor(np.asarray(proprio), dtype=torch.float32).view(
                1, -1
            )
        if action is not None:
            fields[c.ACTION] = torch.from_numpy(np.asarray(action, dtype=np.float32)).unsqueeze(0)
        if action_mask is not None:
            fields[c.ACTION_MASK] = torch.from_numpy(np.asarray(action_mask, dtype=bool)).unsqueeze(
                0
            )
        if step is not None:
            fields[c.STEP] = torch.tensor([step])
        set_fields(g, fields)
        if "present" in g:
            del g.present
        result[cam] = g
    return result[FUSION_KEY] if fusion else result


def check_build_workers(value: object, name: str) -> int:
    """Raise naming ``name`` unless ``value`` is an ``int >= 0``; return it."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be an int >= 0, got {value!r}")
    return value


@dataclass(frozen=True)
class _DemoJob:
    """How one demo's frames become training samples (sent to the build workers)."""

    path: Path
    config: SceneGraphConfig
    chunk: int
    stride: int
    frames_per_batch: int

    def run(
        self, reader: DemoReader, transform: Compose, demo: str, goal: Tensor
    ) -> list[tuple[int, dict[str, Data]]]:
        """``(step, camera → sample)`` of every ``stride``-th step of ``demo`` (one key,
        :data:`FUSION_KEY`, for a Fusion Graph); frames go through the transform in groups
        of ``frames_per_batch``."""
        fusion = self.config.single
        actions = np.asarray(reader.actions(demo))
        cams = list(self.config.cameras)
        steps = list(range(0, reader.num_steps(demo), self.stride))
        out: list[tuple[int, dict[str, Data]]] = []
        for first in range(0, len(steps), self.frames_per_batch):
            group = steps[first : first + self.frames_per_batch]
            frames = reader.observations(demo, group, cameras=cams)
            for t, frame, graphs in zip(
                group, frames, self._transform(transform, frames, demo, group)
            ):
                window, valid = action_chunk(actions, t, self.chunk)
                sample = with_sample_fields(
                    graphs,
                    fusion,
                    goal,
                    proprio=frame.proprio,
                    action=window,
                    action_mask=valid,
                    step=t,
                )
                out.append((t, {FUSION_KEY: sample} if fusion else sample))
        return out

    def _transform(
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
                    # the same kind of error, so a bad frame stays a bad demo (skip_bad_demos)
                    kind = ObservationError if isinstance(err, ObservationError) else ValueError
                    raise kind(f"{self.path} {demo} step {t}: {err}") from err
            raise


#: The build worker's job settings, open demo file and transform (set by its initializer).
_BUILD_WORKER: tuple[_DemoJob, DemoReader, Compose] | None = None


def _init_build_worker(job: _DemoJob) -> None:
    global _BUILD_WORKER
    _BUILD_WORKER = (job, DemoReader(job.path), job.config.build_transform())


def _build_demo(item: tuple[str, np.ndarray]) -> list[tuple[int, dict[str, dict[str, Any]]]]:
    """One demo's samples, their tensors as numpy arrays (``item``: demo key and goal)."""
    if _BUILD_WORKER is None:
        raise RuntimeError("scene-graph build worker not initialised")
    job, reader, transform = _BUILD_WORKER
    demo, goal = item
    # Tensors go back as numpy arrays: a pickled tensor loads at ~0.3 ms (20× slower than
    # an array), and a demo has thousands of them.
    with no_full_gc():
        samples = job.run(reader, transform, demo, torch.from_numpy(goal))
        return [
            (t, {cam: {k: _to_array(v) for k, v in g.items()} for cam, g in views.items()})
            for t, views in samples
        ]


def _to_array(value: Any) -> Any:
    if isinstance(value, Tensor) and value.dtype not in _NOT_NUMPY:
        return value.numpy()
    return value


_NOT_NUMPY = (torch.bfloat16, torch.float8_e4m3fn, torch.float8_e5m2)


def _samples_from_worker(
    plain: list[tuple[int, dict[str, dict[str, Any]]]],
) -> list[tuple[int, dict[str, Data]]]:
    """Inverse of :func:`_build_demo`'s packing."""
    return [
        (
            t,
            {
                cam: Data(
                    **{
                        k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v
                        for k, v in fields.items()
                    }
                )
                for cam, fields in views.items()
            },
        )
        for t, views in plain
    ]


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
        build_workers: processes that build the cache, one demo per job (spawned; each
            runs ``torch.get_num_threads() // build_workers`` threads); ``0`` builds in
            this process. The samples are the same either way, and so is the cache key.
            Label and box features gain almost 2× from 2 workers on 2 cores; crop features,
            bound by the encoder's convolutions, ~15 %. As with spawned DataLoader
            workers, a script that builds with workers needs the
            ``if __name__ == "__main__":`` guard (the ``lightning`` command has it).
            (default: ``0``)
        skip_bad_demos: leave out demos that cannot be read or break the observation
            contract (damaged chunks, wrong lengths, non-finite actions), listing them in
            one warning and in :attr:`skipped_demos`; otherwise the first such demo stops
            the build with its error (naming file, demo and key). (default: ``False``)
        build_timeout: seconds a build worker may spend on one demo before it is killed
            as hung (the demo is then built once more in a new worker; a second failure
            stops the build naming the demo); ``None``: no limit; unused with
            ``build_workers=0``. (default: :data:`BUILD_TIMEOUT_S`)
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
        build_workers: int = 0,
        skip_bad_demos: bool = False,
        build_timeout: float | None = BUILD_TIMEOUT_S,
    ) -> None:
        if chunk < 1 or stride < 1:
            raise ValueError(f"`chunk` and `stride` must be >= 1, got {chunk} and {stride}")
        self.build_workers = check_build_workers(build_workers, "`build_workers`")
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
        self.skip_bad_demos = bool(skip_bad_demos)
        if build_timeout is not None and not build_timeout > 0:
            raise ValueError(f"`build_timeout` must be > 0 seconds or None, got {build_timeout!r}")
        self.build_timeout = build_timeout
        self.cache_dir = Path(cache_dir) if cache_dir else self.path.with_suffix(".cache")
        self.cache_file = self.cache_dir / f"{self.path.stem}-windows-{self._key()}.pt"
        with no_full_gc():  # tens of thousands of small objects made and dropped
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
        if self.skip_bad_demos:  # a cache without the bad demos is not the full file's
            parts.append("skip_bad_demos")
        return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]

    def _process(self, progress: bool) -> dict[str, Any]:
        fusion = self.config.single
        graphs: dict[str, list[Data]] = {}
        demo_of: list[int] = []
        steps: list[int] = []
        skipped: dict[str, str] = {}
        with DemoReader(self.path) as reader:
            if not reader.demo_keys:
                raise ValueError(f"{self.path}: the file has no demo")
            all_demos = reader.demo_keys
            demos, metas, lengths = [], [], []
            for d in all_demos:
                try:
                    meta, T = reader.episode_meta(d), reader.num_steps(d)
                    reader.actions(d)  # dtype, shape and finiteness, before any graph work
                except (DemoFileError, ObservationError) as err:
                    if not self.skip_bad_demos:
                        raise
                    skipped[d] = str(err)
                    continue
                demos.append(d)
                metas.append(meta)
                lengths.append(len(range(0, T, self.stride)))
        cache = EmbeddingCache(self.text_encoder)
        cache.add(m.instruction for m in metas)
        goals = [cache[m.instruction].view(1, -1).float() for m in metas]
        bar = progress_bar(sum(lengths), f"scene graphs {self.path.name}", enabled=progress)
        try:
            built = self._build(demos, goals, lambda i: bar.update(lengths[i]))
        finally:
            bar.close()
        for d, result in zip(demos, built):
            if isinstance(result, BaseException):
                skipped[d] = str(result)
        keep = [i for i, b in enumerate(built) if not isinstance(b, BaseException)]
        if not keep:
            raise ValueError(f"{self.path}: every demo was skipped as bad: {skipped}")
        demos = [demos[i] for i in keep]
        metas = [metas[i] for i in keep]
        per_demo = [cast("list[tuple[int, dict[str, Data]]]", built[i]) for i in keep]
        for i, samples in enumerate(per_demo):
            for t, views in samples:
                for cam, g in views.items():
                    graphs.setdefault(cam, []).append(g)
                demo_of.append(i)
                steps.append(t)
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
            "skipped": {d: skipped[d] for d in all_demos if d in skipped},  # file order
        }

    def _build(
        self, demos: list[str], goals: list[Tensor], done: Callable[[int], None]
    ) -> list[list[tuple[int, dict[str, Data]]] | BaseException]:
        """Every demo's samples, in demo order, here or in :attr:`build_workers` processes
        (one demo per job; ``done(i)`` after demo ``i``). With :attr:`skip_bad_demos`, a
        bad demo's entry is its error instead."""
        job = _DemoJob(self.path, self.config, self.chunk, self.stride, self.frames_per_batch)
        bad_demo = (DemoFileError, ObservationError) if self.skip_bad_demos else ()
        if self.build_workers == 0:
            transform = self.config.build_transform()
            out: list[list[tuple[int, dict[str, Data]]] | BaseException] = []
            with DemoReader(self.path) as reader:
                for i, (demo, goal) in enumerate(zip(demos, goals)):
                    try:
                        out.append(job.run(reader, transform, demo, goal))
                    except bad_demo as err:
                        out.append(err)
                    done(i)
            return out
        threads = max(1, torch.get_num_threads() // self.build_workers)
        results: list[list[tuple[int, dict[str, Data]]] | BaseException | None]
        results = [None] * len(demos)
        # goals as arrays: they pickle as plain buffers
        items = [(d, g.numpy()) for d, g in zip(demos, goals)]
        try:
            with WorkerPool(
                min(self.build_workers, len(demos)),
                _init_build_worker,
                (job,),
                timeout=self.build_timeout,
                threads=threads,
                name="scene-graph build",
                job_name="a demo",
            ) as pool:
                for outcome in pool.run(_build_demo, items):
                    i = outcome.index
                    if outcome.crashed:
                        raise RuntimeError(
                            f"{self.path}: a scene-graph build worker died while processing "
                            f"{demos[i]} ({'; '.join(outcome.crashes)}; killed, or out of "
                            "memory?); nothing was cached"
                        ) from outcome.error
                    if outcome.error is None:
                        results[i] = _samples_from_worker(outcome.unwrap())
                    elif isinstance(outcome.error, bad_demo):
                        results[i] = outcome.error
                    else:  # the demo's own error, raised as a build here raises it
                        raise outcome.error
                    done(i)
        except WorkerStartupError as err:
            raise RuntimeError(
                f"{self.path}: the scene-graph build workers could not start: {err}"
            ) from err
        return cast("list[list[tuple[int, dict[str, Data]]] | BaseException]", results)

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
        #: demo → why it was left out (``skip_bad_demos``); empty when none was.
        self.skipped_demos: dict[str, str] = dict(payload.get("skipped", {}))
        if self.skipped_demos:
            shown = "; ".join(f"{d}: {why}" for d, why in self.skipped_demos.items())
            warnings.warn(
                f"{self.path}: {len(self.skipped_demos)} bad demo(s) left out "
                f"(skip_bad_demos): {shown}",
                UserWarning,
                stacklevel=3,
            )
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
