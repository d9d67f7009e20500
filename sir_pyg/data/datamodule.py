"""LightningDataModule over demo scene-graph windows: split by demo, PyG loaders, stats."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch import Tensor
from torch.utils.data import Subset
from torch_geometric.loader import DataLoader

from sir_pyg import constants as c
from sir_pyg.data.hdf5 import DemoReader
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.data.window_dataset import DemoWindowDataset, check_build_workers
from sir_pyg.text import make_text_encoder

#: The embedded suite's OSC_POSE action size and proprioception size (eef position 3,
#: quaternion 4, finger joints 2), used for model sizes before the demo file exists.
SUITE_ACTION_DIM = 7
SUITE_PROPRIO_DIM = 9


@dataclass(frozen=True)
class DemoCollection:
    """Settings for creating (or completing) the demo file with the embedded suite's
    scripted experts when the data module prepares its data (see
    :func:`sir_pyg.envs.collect.collect`; resumable).

    Args:
        tasks: task ids or family names (``"lift"``) or ``"all"``.
        demos_per_task: successful demos per task.
        workers: rendering processes. (default: ``2``)
        seed: base collection seed. (default: ``0``)
        noise: std of the noise added to the executed arm actions; the stored labels are
            the expert's clean actions (DART-style recovery data). (default: ``0.0``)
        image_size: square image side. (default: ``128``)
        max_steps: control steps per attempt. (default: ``200``)
        allow_partial: train on the demos collected when some slots stay empty after every
            attempt (said in one warning); otherwise that stops the run with an error
            naming the file and the count. A crashed collection always stops it.
            (default: ``False``)
    """

    tasks: tuple[str, ...] = ("lift",)
    demos_per_task: int = 20
    workers: int = 2
    seed: int = 0
    noise: float = 0.0
    image_size: int = 128
    max_steps: int = 200
    allow_partial: bool = False


@dataclass(frozen=True)
class EncoderPretraining:
    """How :func:`ensure_encoder` trains a missing encoder.

    Args:
        max_epochs: training epochs. (default: ``5``)
        batch_size: objects per batch. (default: ``128``)
        every: use every ``every``-th demo step (the paper: 10). (default: ``10``)
        crop_encoder: ``resnet8`` or ``resnet18``. (default: ``"resnet8"``)
        seed: training seed. (default: ``0``)
    """

    max_epochs: int = 5
    batch_size: int = 128
    every: int = 10
    crop_encoder: str = "resnet8"
    seed: int = 0


@dataclass(frozen=True)
class ActionStats:
    """Per-dimension action statistics of the training split (saved with the model)."""

    mean: Tensor
    std: Tensor
    min: Tensor
    max: Tensor

    def to_dict(self) -> dict[str, Tensor]:
        return {"mean": self.mean, "std": self.std, "min": self.min, "max": self.max}


def suite_tasks(names: tuple[str, ...] | list[str]) -> list[str]:
    """Embedded-suite task ids from task ids, family names (``"lift"``) or ``"all"``
    (:func:`sir_pyg.envs.tasks.resolve_tasks`)."""
    from sir_pyg.envs.tasks import resolve_tasks

    return resolve_tasks(names, what="data.collect.tasks")


def split_demos(demos: list[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Seeded split by demo (no window of a validation demo is ever trained on); at least
    one training demo, and one validation demo when ``val_fraction > 0`` and there are two."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"`val_fraction` must be in [0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(len(demos))
    n_val = round(val_fraction * len(demos))
    if val_fraction > 0 and len(demos) >= 2:
        n_val = min(max(n_val, 1), len(demos) - 1)
    val = sorted((demos[i] for i in order[:n_val]), key=demos.index)
    train = [d for d in demos if d not in set(val)]
    return train, val


class DemoDataModule(L.LightningDataModule):
    """Scene-graph windows of a demo HDF5 file for Lightning.

    Args:
        data_path: the demo file.
        scene_graph: how observations become graphs. (default: label + box, Split-View)
        text_encoder: goal encoder name (``minilm``, ``clip``, ``hashing``).
            (default: ``"minilm"``)
        chunk: action chunk length. (default: ``10``)
        stride: use every ``stride``-th step. (default: ``1``)
        val_fraction: share of demos held out for validation. (default: ``0.1``)
        batch_size: samples per batch. (default: ``64``)
        num_workers: DataLoader workers. (default: ``0``)
        seed: split seed. (default: ``0``)
        cache_dir: processed-sample cache (default: beside the data file).
        collect: create/complete the demo file with the embedded suite when set.
            (default: ``None``: the file must exist)
        pretrain: train missing crop/point encoder checkpoints named by ``scene_graph``
            from the demos when set. (default: ``None``: they must exist)
        proprio: give the model proprioception (``proprio_dim`` > 0). (default: ``False``)
        progress: progress bars while collecting/processing. (default: ``True``)
        build_workers: processes that build the scene-graph cache
            (:class:`~sir_pyg.data.window_dataset.DemoWindowDataset`); ``0`` builds in
            this process. (default: ``0``)
        skip_bad_demos: build the scene-graph cache without demos that cannot be read or
            break the observation contract, listing them in one warning; otherwise the
            first such demo stops the run with its error. (default: ``False``)
    """

    def __init__(
        self,
        data_path: str,
        scene_graph: SceneGraphConfig | None = None,
        text_encoder: str = "minilm",
        chunk: int = c.ACTION_CHUNK,
        stride: int = 1,
        val_fraction: float = 0.1,
        batch_size: int = 64,
        num_workers: int = 0,
        seed: int = 0,
        cache_dir: str | None = None,
        collect: DemoCollection | None = None,
        pretrain: EncoderPretraining | None = None,
        proprio: bool = False,
        progress: bool = True,
        build_workers: int = 0,
        skip_bad_demos: bool = False,
    ) -> None:
        super().__init__()
        # Every setting is checked here, when the CLI builds the data module (before any
        # data work): prepare_data collects demos and pre-trains encoders for minutes
        # before setup() would read val_fraction or the loaders batch_size.
        from sir_pyg.text import TEXT_ENCODERS

        if not str(data_path).strip():
            raise ValueError(f"data.data_path must name the demo file, got {data_path!r}")
        if not isinstance(text_encoder, str) or text_encoder.strip().lower() not in TEXT_ENCODERS:
            raise ValueError(
                f"data.text_encoder must be one of {tuple(sorted(TEXT_ENCODERS))}, "
                f"got {text_encoder!r}"
            )
        for name, count in (("chunk", chunk), ("stride", stride), ("batch_size", batch_size)):
            if isinstance(count, bool) or not isinstance(count, int) or count < 1:
                raise ValueError(f"data.{name} must be an int >= 1, got {count!r}")
        if isinstance(val_fraction, bool) or not 0.0 < float(val_fraction) < 1.0:
            raise ValueError(f"data.val_fraction must be in (0, 1), got {val_fraction!r}")
        check_build_workers(num_workers, "data.num_workers")
        check_build_workers(build_workers, "data.build_workers")
        if collect is not None:
            from sir_pyg.envs import CAMERAS

            suite_tasks(collect.tasks)  # names data.collect.tasks when one is unknown
            for name, count in (
                ("demos_per_task", collect.demos_per_task),
                ("workers", collect.workers),
                ("image_size", collect.image_size),
                ("max_steps", collect.max_steps),
            ):
                if isinstance(count, bool) or not isinstance(count, int) or count < 1:
                    raise ValueError(f"data.collect.{name} must be an int >= 1, got {count!r}")
            for name, value in (("seed", collect.seed), ("noise", collect.noise)):
                if value < 0:
                    raise ValueError(f"data.collect.{name} must be >= 0, got {value!r}")
            cameras = (scene_graph or SceneGraphConfig()).cameras
            if not cameras or any(cam not in CAMERAS for cam in cameras):
                raise ValueError(
                    f"data.scene_graph.cameras must be among {CAMERAS} to collect demos, "
                    f"got {list(cameras)!r}"
                )
        if pretrain is not None:
            from sir_pyg.pretrain.crop_autoencoder import ENCODERS

            for name, count in (
                ("max_epochs", pretrain.max_epochs),
                ("batch_size", pretrain.batch_size),
                ("every", pretrain.every),
            ):
                if isinstance(count, bool) or not isinstance(count, int) or count < 1:
                    raise ValueError(f"data.pretrain.{name} must be an int >= 1, got {count!r}")
            if pretrain.crop_encoder not in ENCODERS:
                raise ValueError(
                    f"data.pretrain.crop_encoder must be one of {ENCODERS}, "
                    f"got {pretrain.crop_encoder!r}"
                )
        self.data_path = Path(data_path)
        self.scene_graph = scene_graph or SceneGraphConfig()
        self.text_encoder = text_encoder
        self.chunk = chunk
        self.stride = stride
        self.val_fraction = val_fraction
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.seed = seed
        self.cache_dir = cache_dir
        self.collect = collect
        self.pretrain = pretrain
        self.proprio = proprio
        self.progress = progress
        self.build_workers = build_workers
        self.skip_bad_demos = skip_bad_demos
        self.dataset: DemoWindowDataset | None = None
        self.train_demos: list[str] = []
        self.val_demos: list[str] = []
        self.action_stats: ActionStats | None = None

    def prepare_data(self) -> None:
        """Collect missing demos (``collect``), then pre-train missing encoders
        (``pretrain``); both keep what an earlier, killed run finished."""
        if self.collect is not None:
            from sir_pyg.envs.collect import check_collection_settings, existing_slots

            col = self.collect
            check_collection_settings(self.data_path, col.noise, col.seed)
            tasks = suite_tasks(col.tasks)
            wanted = {(t, i) for t in tasks for i in range(col.demos_per_task)}
            # Opening the file to continue it changes its mtime (and the scene-graph cache
            # key): only collect when slots are missing.
            if wanted - existing_slots(self.data_path):
                self._collect(tasks)
        if not self.data_path.is_file():
            raise FileNotFoundError(
                f"demo file {str(self.data_path)!r} does not exist; collect it with "
                "`python -m sir_pyg.envs.collect --out ...` or set data.collect"
            )
        sg = self.scene_graph
        for kind, key, path, dim in (
            ("crops", "crop_encoder", sg.crop_encoder, sg.crop_dim),
            ("points", "point_encoder", sg.point_encoder, sg.point_dim),
        ):
            if path is None or not sg.uses(key) or Path(path).is_file():
                continue
            if self.pretrain is None:
                raise FileNotFoundError(
                    f"encoder checkpoint {path!r} (scene_graph) does not exist; pre-train it "
                    "(conf/pretrain/) or set data.pretrain"
                )
            from sir_pyg.pretrain.ensure import ensure_encoder

            rank_zero_info(f"pre-training the {kind} encoder -> {path}")
            ensure_encoder(kind, path, self.data_path, dim, self.pretrain, list(sg.cameras))

    def _collect(self, tasks: list[str]) -> None:
        # In a process of its own, so the collection workers do not re-import this
        # process's __main__ (the Lightning CLI): 1 GB less per worker (measured).
        from sir_pyg.envs.collect import collect_in_subprocess

        col = self.collect
        assert col is not None
        complete = collect_in_subprocess(
            self.data_path,
            tasks,
            col.demos_per_task,
            seed=col.seed,
            workers=col.workers,
            cameras=list(self.scene_graph.cameras),
            image_size=col.image_size,
            noise=col.noise,
            max_steps=col.max_steps,
            progress=self.progress,
        )
        if complete:
            return
        from sir_pyg.envs.collect import existing_slots

        wanted = {(t, i) for t in tasks for i in range(col.demos_per_task)}
        empty = len(wanted - existing_slots(self.data_path))
        if not col.allow_partial:
            raise RuntimeError(
                f"{self.data_path}: {empty} of {len(wanted)} demo slots stayed empty after "
                "every attempt (see the collection report above); set "
                "data.collect.allow_partial=true to train on the demos collected"
            )
        rank_zero_warn(
            f"{self.data_path}: {empty} of {len(wanted)} demo slots stayed empty; training on "
            "the demos collected (data.collect.allow_partial)"
        )

    def __getstate__(self) -> dict[str, Any]:
        # The Trainer of an earlier fit is not part of the data module: Lightning attaches
        # the current one in every process, but `ddp_spawn` pickles the module before that,
        # and an old Trainer drags its finished data loaders' shared-memory batches along
        # (the spawned processes then fail with "unable to resize file").
        state = self.__dict__.copy()
        state["trainer"] = None
        return state

    def setup(self, stage: str | None = None) -> None:
        if self.dataset is not None:
            return
        self.dataset = DemoWindowDataset(
            self.data_path,
            self.scene_graph,
            text_encoder=self.text_encoder,
            chunk=self.chunk,
            stride=self.stride,
            cache_dir=self.cache_dir,
            progress=self.progress,
            build_workers=self.build_workers,
            skip_bad_demos=self.skip_bad_demos,
        )
        self.train_demos, self.val_demos = split_demos(
            self.dataset.demos, self.val_fraction, self.seed
        )
        self.action_stats = self._action_stats(self.train_demos)

    def _action_stats(self, demos: list[str]) -> ActionStats:
        with DemoReader(self.data_path) as reader:
            actions = torch.from_numpy(
                np.concatenate([np.asarray(reader.actions(d), dtype=np.float32) for d in demos])
            )
        return ActionStats(
            mean=actions.mean(0),
            std=actions.std(0, unbiased=False).clamp_min(1e-6),
            min=actions.amin(0),
            max=actions.amax(0),
        )

    def _loader(self, demos: list[str], shuffle: bool) -> DataLoader:
        assert self.dataset is not None, "call setup() first"
        subset = Subset(self.dataset, self.dataset.indices_of_demos(demos))
        return DataLoader(
            subset,
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            generator=torch.Generator().manual_seed(self.seed) if shuffle else None,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_demos, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_demos or self.train_demos[:1], shuffle=False)

    def test_dataloader(self) -> DataLoader:
        """The validation demos (``lightning test`` reports their losses; the rollout
        callback evaluates the policy in the simulator)."""
        return self.val_dataloader()

    # Dimensions for LightningCLI.link_arguments (available after setup()).
    @property
    def node_dim(self) -> int:
        return self.scene_graph.node_dim

    @property
    def edge_dim(self) -> int:
        return self.scene_graph.edge_dim

    @property
    def views(self) -> list[str]:
        sg = self.scene_graph
        if sg.representation != "graph":
            return list(sg.cameras)
        return ["fusion"] if sg.views == "fusion" else list(sg.cameras)

    @property
    def goal_dim(self) -> int:
        if self.dataset is not None:
            return self.dataset.goal_dim
        return int(make_text_encoder(self.text_encoder).dim)

    @property
    def action_dim(self) -> int:
        """From the demo file when it exists, else the embedded suite's OSC_POSE size."""
        if self.dataset is not None:
            return self.dataset.action_dim
        shape = self._file_shape(c.HDF5_ACTIONS)
        return shape[-1] if shape else SUITE_ACTION_DIM

    @property
    def proprio_dim(self) -> int:
        """0 unless ``proprio``; then from the demo file, else the embedded suite's size."""
        if not self.proprio:
            return 0
        if not self.data_path.is_file():
            return SUITE_PROPRIO_DIM
        shape = self._file_shape(f"{c.HDF5_OBS}/{c.OBS_PROPRIO}")
        if shape is None:
            raise ValueError(
                f"data.proprio is true but {self.data_path} has no "
                f"'{c.HDF5_OBS}/{c.OBS_PROPRIO}' in its first demo"
            )
        return shape[-1]

    def _file_shape(self, key: str) -> tuple[int, ...] | None:
        if not self.data_path.is_file():
            return None
        with DemoReader(self.data_path) as reader:
            demos = reader.demo_keys
            if not demos:
                return None
            return reader.dataset_shape(demos[0], key)
