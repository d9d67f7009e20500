"""LightningDataModule over demo scene-graph windows: split by demo, PyG loaders, stats."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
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
class ActionStats:
    """Per-dimension action statistics of the training split (saved with the model)."""

    mean: Tensor
    std: Tensor
    min: Tensor
    max: Tensor

    def to_dict(self) -> dict[str, Tensor]:
        return {"mean": self.mean, "std": self.std, "min": self.min, "max": self.max}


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

    The data module reads files only: the demo file, the encoder checkpoints its
    ``scene_graph`` names, and the scene-graph cache (built from those when missing).
    Collecting demos and pre-training encoders are stages of their own
    (:mod:`sir_pyg.pipeline`), which ``lightning fit`` runs before fitting.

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
        proprio: give the model proprioception (``proprio_dim`` > 0). (default: ``False``)
        progress: progress bar while building the scene-graph cache. (default: ``True``)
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
        proprio: bool = False,
        progress: bool = True,
        build_workers: int = 0,
        skip_bad_demos: bool = False,
    ) -> None:
        super().__init__()
        # Every setting is checked here, when the CLI builds the data module: the stages
        # that run before fitting (collection, pre-training, the cache) take minutes
        # before setup() would read val_fraction or the loaders' batch_size.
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
        self.proprio = proprio
        self.progress = progress
        self.build_workers = build_workers
        self.skip_bad_demos = skip_bad_demos
        self.dataset: DemoWindowDataset | None = None
        self.train_demos: list[str] = []
        self.val_demos: list[str] = []
        self.action_stats: ActionStats | None = None

    def prepare_data(self) -> None:
        """Check that the files exist (the stages of :mod:`sir_pyg.pipeline` make them)."""
        if not self.data_path.is_file():
            raise FileNotFoundError(
                f"demo file {str(self.data_path)!r} does not exist; collect it with "
                "`python -m sir_pyg.pipeline collect -c <config>` (or set `collect:` in the "
                "config of `lightning fit`)"
            )
        sg = self.scene_graph
        for key, path in (("crop_encoder", sg.crop_encoder), ("point_encoder", sg.point_encoder)):
            if path is not None and sg.uses(key) and not Path(path).is_file():
                raise FileNotFoundError(
                    f"encoder checkpoint {path!r} (data.scene_graph.{key}) does not exist; "
                    "pre-train it with `python -m sir_pyg.pipeline pretrain -c <config>` (or "
                    "set `pretrain:` in the config of `lightning fit`)"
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
        self.prepare_data()  # the same named errors when setup() is called on its own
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
