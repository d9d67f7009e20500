"""LightningDataModule over demo scene-graph windows: split by demo, PyG loaders, stats."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Subset
from torch_geometric.loader import DataLoader

from sir_pyg import constants as c
from sir_pyg.data.hdf5 import DemoReader
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.data.window_dataset import DemoWindowDataset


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
    ) -> None:
        super().__init__()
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
        self.dataset: DemoWindowDataset | None = None
        self.train_demos: list[str] = []
        self.val_demos: list[str] = []
        self.action_stats: ActionStats | None = None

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

    # Dimensions for LightningCLI.link_arguments (available after setup()).
    @property
    def node_dim(self) -> int:
        return self.scene_graph.node_dim

    @property
    def edge_dim(self) -> int:
        return self.scene_graph.edge_dim

    @property
    def goal_dim(self) -> int:
        assert self.dataset is not None, "call setup() first"
        return self.dataset.goal_dim

    @property
    def action_dim(self) -> int:
        assert self.dataset is not None, "call setup() first"
        return self.dataset.action_dim
