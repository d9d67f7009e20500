"""ObjectDataModule: split by demo, standard loaders for crops and point sets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from sir_pyg.data.hdf5 import DemoWriter
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.pretrain import ObjectCropDataset, ObjectDataModule, ObjectPointDataset


def write_demos(path: Path, num_demos: int, steps: int = 11) -> Path:
    with DemoWriter(path) as writer:
        for demo in range(num_demos):
            obs = [
                synthetic_observation(seed=100 * demo + t, num_objects=4, size=48)
                for t in range(steps)
            ]
            writer.append_demo(obs, np.zeros((steps, 4), np.float32))
    return path


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_demos(tmp_path_factory.mktemp("demos") / "demos.hdf5", num_demos=4)


def test_crop_batches_and_split_by_demo(demo_file: Path) -> None:
    dm = ObjectDataModule(str(demo_file), batch_size=4, val_fraction=0.25, progress=False)
    dm.setup("fit")
    assert isinstance(dm.dataset, ObjectCropDataset)
    assert len(dm.val_demos) == 1 and len(dm.train_demos) == 3
    assert not set(dm.train_demos) & set(dm.val_demos)
    assert dm.train_set is not None and dm.val_set is not None
    assert len(dm.train_set) + len(dm.val_set) == len(dm.dataset)
    for subset, demos in ((dm.train_set, dm.train_demos), (dm.val_set, dm.val_demos)):
        seen = {dm.dataset.demos[int(dm.dataset.demo_index[i])] for i in subset.indices}
        assert seen == set(demos)
    loader = dm.train_dataloader()
    assert isinstance(loader, DataLoader) and loader.drop_last
    crops, masks = next(iter(loader))
    assert crops.shape == (4, 3, 64, 64) and masks.shape == (4, 1, 64, 64)
    assert crops.dtype == masks.dtype == torch.float32
    val = list(dm.val_dataloader())
    assert sum(b[0].size(0) for b in val) == len(dm.val_set)
    info = dm.describe()
    assert info["num_samples"] == len(dm.dataset) and info["every"] == 10
    dm.setup("validate")  # a second setup keeps the data
    assert dm.describe() == info


def test_shuffling_is_seeded(demo_file: Path) -> None:
    def first_batch(seed: int) -> torch.Tensor:
        dm = ObjectDataModule(str(demo_file), batch_size=4, seed=seed, progress=False)
        dm.setup()
        return next(iter(dm.train_dataloader()))[0]

    assert torch.equal(first_batch(0), first_batch(0))


def test_point_batches(demo_file: Path) -> None:
    dm = ObjectDataModule(
        str(demo_file), kind="points", batch_size=5, num_points=64, every=5, progress=False
    )
    dm.setup("fit")
    assert isinstance(dm.dataset, ObjectPointDataset)
    assert sorted(set(dm.dataset.steps.tolist())) == [0, 5, 10]
    points = next(iter(dm.train_dataloader()))
    assert points.shape == (5, 64, 3) and points.dtype == torch.float32
    assert dm.describe()["num_points"] == 64


def test_a_single_demo_validates_on_the_training_samples(tmp_path: Path) -> None:
    path = write_demos(tmp_path / "one.hdf5", num_demos=1)
    dm = ObjectDataModule(str(path), batch_size=64, progress=False)
    with pytest.warns(UserWarning, match="no validation demo"):
        dm.setup("fit")
    assert dm.val_set is dm.train_set and dm.val_demos == []
    assert not dm.train_dataloader().drop_last  # fewer samples than one batch


def test_bad_arguments_and_missing_file(demo_file: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="`kind` must be one of"):
        ObjectDataModule(str(demo_file), kind="images")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="`val_fraction`"):
        ObjectDataModule(str(demo_file), val_fraction=1.0)
    dm = ObjectDataModule(str(tmp_path / "nope.hdf5"))
    for step in (dm.prepare_data, dm.setup):
        with pytest.raises(FileNotFoundError, match=r"nope\.hdf5' does not exist.*--data\.init"):
            step()
    with pytest.raises(RuntimeError, match="call setup"):
        ObjectDataModule(str(demo_file)).train_dataloader()
