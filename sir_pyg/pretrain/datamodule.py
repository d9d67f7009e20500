"""LightningDataModule over the object crops or object point sets of a demo file."""

from __future__ import annotations

from typing import Literal

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch.utils.data import DataLoader, Subset

from sir_pyg.data.datamodule import split_demos
from sir_pyg.pretrain._frames import ObjectDatasetBase, check_demo_file
from sir_pyg.pretrain.object_crops import ObjectCropDataset
from sir_pyg.pretrain.object_points import ObjectPointDataset

__all__ = ["ObjectDataModule"]

KINDS = ("crops", "points")


class ObjectDataModule(L.LightningDataModule):
    r"""Object crops (:class:`ObjectCropDataset`) or object point sets
    (:class:`ObjectPointDataset`) of a demo file, for the encoder pre-training modules.

    The split is **by demo** (:func:`sir_pyg.data.datamodule.split_demos`, seeded): the
    samples of consecutive steps of one demo are near duplicates, so a split by sample would
    measure memorisation. With a single demo (or :obj:`val_fraction=0`) there is no
    validation demo and validation runs on the training samples (with a warning).

    Batches are ``(crops [B, 3, S, S], masks [B, 1, S, S])`` for ``"crops"`` and
    ``points [B, P, 3]`` for ``"points"``, from standard :class:`torch.utils.data.DataLoader`
    objects. The whole dataset is read into memory in :meth:`setup` (once); a missing
    :obj:`data_path` raises ``FileNotFoundError`` in :meth:`prepare_data`, before the trainer
    creates its log folder.

    Args:
        data_path (str): The demo HDF5 file.
        kind (str, optional): ``"crops"`` or ``"points"``. (default: :obj:`"crops"`)
        batch_size (int, optional): Samples per batch. (default: :obj:`128`)
        num_workers (int, optional): DataLoader workers (the data is in memory; 0 is usually
            fastest). (default: :obj:`0`)
        val_fraction (float, optional): Share of demos held out for validation.
            (default: :obj:`0.1`)
        seed (int, optional): Seed of the split, the shuffling and the point sampling.
            (default: :obj:`0`)
        every (int, optional): Use every ``every``-th step of each demo. (default: :obj:`10`)
        crop_size (int, optional): Crop side (``"crops"``). (default: :obj:`64`)
        num_points (int, optional): Points per set (``"points"``). (default: :obj:`256`)
        cameras (list[str], optional): Cameras to read. (default: :obj:`None`, all)
        dilation (int, optional): Mask dilation before cropping (``"crops"``).
            (default: :obj:`2`)
        min_pixels (int, optional): Smallest mask kept after cleaning. (default: :obj:`10`)
        opening (int, optional): Side of the mask-cleaning opening. (default: :obj:`3`)
        exclude (list[str], optional): Instance names or :mod:`fnmatch` patterns to leave
            out. (default: :obj:`None`, none)
        merge_views (bool, optional): Pool the views of an instance into one point set
            (``"points"``; see :class:`ObjectPointDataset`). (default: :obj:`False`)
        progress (bool, optional): Show a progress bar while reading. (default: :obj:`True`)
    """

    def __init__(
        self,
        data_path: str,
        kind: Literal["crops", "points"] = "crops",
        batch_size: int = 128,
        num_workers: int = 0,
        val_fraction: float = 0.1,
        seed: int = 0,
        every: int = 10,
        crop_size: int = 64,
        num_points: int = 256,
        cameras: list[str] | None = None,
        dilation: int = 2,
        min_pixels: int = 10,
        opening: int = 3,
        exclude: list[str] | None = None,
        merge_views: bool = False,
        progress: bool = True,
    ) -> None:
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"`kind` must be one of {KINDS}, got {kind!r}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"`batch_size` must be a positive int, got {batch_size!r}")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"`val_fraction` must be in [0, 1), got {val_fraction}")
        self.data_path = data_path
        self.kind = kind
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.val_fraction = val_fraction
        self.seed = seed
        self.every = every
        self.crop_size = crop_size
        self.num_points = num_points
        self.cameras = list(cameras) if cameras is not None else None
        self.dilation = dilation
        self.min_pixels = min_pixels
        self.opening = opening
        self.exclude = tuple(exclude or ())
        self.merge_views = merge_views
        self.progress = progress
        self.dataset: ObjectDatasetBase | None = None
        self.train_demos: list[str] = []
        self.val_demos: list[str] = []
        self.train_set: Subset | None = None
        self.val_set: Subset | None = None

    def _check_file(self) -> None:
        try:
            check_demo_file(self.data_path, type(self).__name__)
        except FileNotFoundError as err:
            raise FileNotFoundError(
                f"{err}; pass the demo file with --data.init_args.data_path PATH"
            ) from None

    def prepare_data(self) -> None:
        """Check that the demo file exists (before the trainer creates its log folder)."""
        self._check_file()

    def setup(self, stage: str | None = None) -> None:
        """Read the dataset (once) and split it by demo."""
        if self.dataset is not None:
            return
        self._check_file()
        dataset: ObjectDatasetBase
        if self.kind == "crops":
            dataset = ObjectCropDataset(
                self.data_path,
                cameras=self.cameras,
                every=self.every,
                crop_size=self.crop_size,
                dilation=self.dilation,
                min_pixels=self.min_pixels,
                opening=self.opening,
                exclude=self.exclude,
                progress=self.progress,
            )
        else:
            dataset = ObjectPointDataset(
                self.data_path,
                cameras=self.cameras,
                every=self.every,
                num_points=self.num_points,
                min_pixels=self.min_pixels,
                opening=self.opening,
                seed=self.seed,
                merge_views=self.merge_views,
                exclude=self.exclude,
                progress=self.progress,
            )
        # Demos without a sample play no part in the split.
        used = sorted(set(dataset.demo_index.tolist()))
        demos = [dataset.demos[i] for i in used]
        self.train_demos, self.val_demos = split_demos(demos, self.val_fraction, self.seed)
        self.train_set = Subset(dataset, dataset.indices_of_demos(self.train_demos))
        if self.val_demos:
            self.val_set = Subset(dataset, dataset.indices_of_demos(self.val_demos))
        else:
            rank_zero_warn(
                f"ObjectDataModule: no validation demo ({len(demos)} demo(s) with samples, "
                f"val_fraction={self.val_fraction}); validating on the training samples"
            )
            self.val_set = self.train_set
        self.dataset = dataset

    def _loader(self, subset: Subset | None, train: bool) -> DataLoader:
        if subset is None:
            raise RuntimeError("ObjectDataModule: call setup() before asking for a loader")
        # Drop a ragged last training batch (BatchNorm statistics of a handful of samples
        # are noisy) unless the split has no full batch at all.
        drop_last = train and len(subset) > self.batch_size
        return DataLoader(
            subset,
            batch_size=self.batch_size,
            shuffle=train,
            drop_last=drop_last,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            generator=torch.Generator().manual_seed(self.seed) if train else None,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, train=False)

    def describe(self) -> dict[str, object]:
        """Plain-data description of the data (stored in the exported encoder's meta)."""
        info: dict[str, object] = {
            "data_path": str(self.data_path),
            "kind": self.kind,
            "every": self.every,
            "cameras": self.cameras,
            "min_pixels": self.min_pixels,
            "opening": self.opening,
            "exclude": list(self.exclude),
        }
        if self.kind == "crops":
            info.update(crop_size=self.crop_size, dilation=self.dilation)
        else:
            info.update(num_points=self.num_points, merge_views=self.merge_views)
        if self.dataset is not None:
            info.update(
                num_samples=len(self.dataset),
                num_frames=self.dataset.num_frames,
                train_demos=len(self.train_demos),
                val_demos=len(self.val_demos),
            )
        return info
