"""The object datasets of encoder pre-training: crops and point sets from every 10th step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from sir_pyg import constants as c
from sir_pyg.data.hdf5 import DemoReader, DemoWriter
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms import ExtractInstances, extract_crops
from sir_pyg.pretrain import ObjectCropDataset, ObjectPointDataset

STEPS = 21  # steps 0, 10 and 20 are read with every=10
DEMOS = 2


def write_demos(path: Path, num_demos: int = DEMOS, steps: int = STEPS) -> Path:
    """Demos whose every step is a different synthetic scene (so steps can be told apart)."""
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
    return write_demos(tmp_path_factory.mktemp("demos") / "demos.hdf5")


def objects_per_frame(path: Path, every: int) -> dict[tuple[str, int], list[tuple[str, str]]]:
    """(demo, step) -> [(camera, name), ...] of every object ExtractInstances finds."""
    extract = ExtractInstances()
    out = {}
    with DemoReader(path) as reader:
        for demo in reader.demo_keys:
            for t in range(0, reader.num_steps(demo), every):
                views = extract(reader.observation(demo, t))
                out[demo, t] = [(cam, n) for cam, v in views.items() for n in v[c.NAMES]]
    return out


def test_crops_have_the_documented_shapes_and_range(demo_file: Path) -> None:
    ds = ObjectCropDataset(demo_file, progress=False)
    assert ds.crops.dtype == torch.uint8 and ds.masks.dtype == torch.uint8
    assert ds.crops.shape[1:] == (3, 64, 64) and ds.masks.shape[1:] == (1, 64, 64)
    crop, mask = ds[0]
    assert crop.shape == (3, 64, 64) and mask.shape == (1, 64, 64)
    assert crop.dtype == torch.float32 and mask.dtype == torch.float32
    for x in (crop, mask):
        assert float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    assert float(mask.max()) == 1.0 and float(crop.max()) > 0.0
    assert ds[-1][0].shape == (3, 64, 64)
    with pytest.raises(IndexError, match="out of range"):
        ds[len(ds)]
    small = ObjectCropDataset(demo_file, crop_size=32, progress=False)
    assert small[0][0].shape == (3, 32, 32) and len(small) == len(ds)


def test_crops_come_from_every_10th_step_only(demo_file: Path) -> None:
    ds = ObjectCropDataset(demo_file, progress=False)
    assert ds.num_frames == DEMOS * 3
    assert sorted(set(ds.steps.tolist())) == [0, 10, 20]
    expected = objects_per_frame(demo_file, 10)
    assert len(ds) == sum(len(v) for v in expected.values())
    got: dict[tuple[str, int], list[tuple[str, str]]] = {}
    for i in range(len(ds)):
        src = ds.source(i)
        got.setdefault((src["demo"], src["step"]), []).append((src["camera"], src["name"]))
    assert got == {k: v for k, v in expected.items() if v}
    assert sorted(set(ObjectCropDataset(demo_file, every=7, progress=False).steps.tolist())) == [
        0,
        7,
        14,
    ]


def test_a_crop_is_extract_crops_of_its_frame(demo_file: Path) -> None:
    ds = ObjectCropDataset(demo_file, progress=False)
    i = len(ds) - 1
    src = ds.source(i)
    with DemoReader(demo_file) as reader:
        view = ExtractInstances()(reader.observation(src["demo"], src["step"]))[src["camera"]]
    n = view[c.NAMES].index(src["name"])
    want = extract_crops(view.rgb, view.mask[n : n + 1])[0]
    torch.testing.assert_close(ds[i][0], want, atol=0.5 / 255 + 1e-6, rtol=0)


def test_crops_are_black_outside_their_mask(demo_file: Path) -> None:
    ds = ObjectCropDataset(demo_file, progress=False)
    outside = ds.masks.expand_as(ds.crops) == 0
    assert bool(outside.any()) and int(ds.crops[outside].max()) == 0
    # The mask covers the object: most of its pixels are coloured.
    inside = ds.masks.expand_as(ds.crops) == 255
    assert float((ds.crops[inside] > 0).float().mean()) > 0.5


def test_exclude_names_and_patterns(demo_file: Path) -> None:
    full = ObjectCropDataset(demo_file, progress=False)
    ds = ObjectCropDataset(demo_file, exclude=("table", "cube_*"), progress=False)
    assert set(ds.names) == set(full.names) - {n for n in full.names if n.startswith("cube_")} - {
        "table"
    }
    assert len(ds) == sum(not (n == "table" or n.startswith("cube_")) for n in full.names)


def test_no_crop_and_missing_file_raise_clearly(demo_file: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="yields no object crop"):
        ObjectCropDataset(demo_file, exclude=("*",), progress=False)
    with DemoWriter(tmp_path / "empty.hdf5"):
        pass
    with pytest.raises(ValueError, match=r"yields no object crop .*0 frames read from 0 demos"):
        ObjectCropDataset(tmp_path / "empty.hdf5", progress=False)
    with pytest.raises(FileNotFoundError, match=r"missing\.hdf5' does not exist"):
        ObjectCropDataset(tmp_path / "missing.hdf5")
    with pytest.raises(ValueError, match="`every` must be a positive int"):
        ObjectCropDataset(demo_file, every=0)


def test_points_are_centred_world_point_sets(demo_file: Path) -> None:
    ds = ObjectPointDataset(demo_file, progress=False)
    assert ds.points.shape[1:] == (256, 3) and ds.points.dtype == torch.float32
    sample = ds[0]
    assert sample.shape == (256, 3) and sample.dtype == torch.float32
    torch.testing.assert_close(ds.points.mean(1), torch.zeros(len(ds), 3), atol=1e-5, rtol=0)
    # One set per object and view, from the same steps as the crops.
    assert len(ds) == sum(len(v) for v in objects_per_frame(demo_file, 10).values())
    assert sorted(set(ds.steps.tolist())) == [0, 10, 20]
    # World units (metres): a synthetic cube is at most 9 cm wide along each axis.
    cubes = [i for i, n in enumerate(ds.names) if n.startswith("cube_")]
    assert cubes
    extent = ds.points[cubes].amax(1) - ds.points[cubes].amin(1)
    assert float(extent.max()) <= 0.09 + 1e-4 and float(extent.min()) > 0.0
    assert ObjectPointDataset(demo_file, num_points=32, progress=False)[0].shape == (32, 3)


def test_point_sampling_is_seeded(demo_file: Path) -> None:
    a = ObjectPointDataset(demo_file, progress=False)
    b = ObjectPointDataset(demo_file, progress=False)
    other = ObjectPointDataset(demo_file, seed=1, progress=False)
    assert torch.equal(a.points, b.points)
    assert not torch.equal(a.points, other.points)


def test_merged_views_pool_the_instance(demo_file: Path) -> None:
    per_view = ObjectPointDataset(demo_file, progress=False)
    merged = ObjectPointDataset(demo_file, merge_views=True, progress=False)
    assert len(merged) < len(per_view)
    frames = {(int(d), int(t)) for d, t in zip(per_view.demo_index, per_view.steps)}
    want = sum(
        len(
            {
                per_view.names[i]
                for i in range(len(per_view))
                if (int(per_view.demo_index[i]), int(per_view.steps[i])) == f
            }
        )
        for f in frames
    )
    assert len(merged) == want
    assert "left+right" in merged.camera_names
    torch.testing.assert_close(
        merged.points.mean(1), torch.zeros(len(merged), 3), atol=1e-5, rtol=0
    )


def test_no_point_set_raises(demo_file: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="yields no object point set"):
        ObjectPointDataset(demo_file, exclude=("*",), progress=False)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ObjectPointDataset(tmp_path / "missing.hdf5")


def test_cameras_restrict_the_views(demo_file: Path) -> None:
    both = ObjectCropDataset(demo_file, progress=False)
    left = ObjectCropDataset(demo_file, cameras=["left"], progress=False)
    assert left.camera_names == ["left"]
    assert len(left) == int((both.camera_index == both.camera_names.index("left")).sum())
    points = ObjectPointDataset(demo_file, cameras=["right"], progress=False)
    assert points.camera_names == ["right"]
