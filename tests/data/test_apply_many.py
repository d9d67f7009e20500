"""Encoders batched across frames (`apply_many`) give exactly the per-frame results."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from sir_pyg.data.hdf5 import DemoWriter
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms import AddCropFeatures, apply_many, scene_graph_transform
from sir_pyg.data.vocabulary import LabelVocabulary
from sir_pyg.data.window_dataset import DemoWindowDataset
from sir_pyg.encoders import PointNetEncoder, ResNet8, save_encoder
from sir_pyg.text import HashingTextEncoder

VOCAB = LabelVocabulary(
    ["table", "robot", "gripper", "cube"], aliases={f"cube_{i}": "cube" for i in range(9)}
)


class CountingEncoder(nn.Module):
    """Flatten + Linear over ``size × size`` crops that counts its calls."""

    def __init__(self, width: int, size: int = 16) -> None:
        super().__init__()
        self.lin = nn.Linear(3 * size * size, width)
        self.calls = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.lin(x.flatten(1))


@pytest.mark.parametrize("views", ["split", "fusion"])
def test_apply_many_equals_per_frame(views: str) -> None:
    torch.manual_seed(0)
    frames = [synthetic_observation(seed=s, num_objects=3, size=48) for s in range(4)]
    transform = scene_graph_transform(
        ("label", "box", "crop", "points"),
        vocabulary=VOCAB,
        crop_encoder=ResNet8(embedding_dim=8, widths=(8, 8, 8)).eval(),
        point_encoder=PointNetEncoder(embedding_dim=8, hidden=(8, 8)).eval(),
        views=views,
        num_points=32,
    )
    single = [transform(f) for f in frames]
    batched = apply_many(transform, frames)
    assert len(batched) == len(single)
    for a, b in zip(single, batched):
        graphs_a = a if isinstance(a, dict) else {"g": a}
        graphs_b = b if isinstance(b, dict) else {"g": b}
        assert graphs_a.keys() == graphs_b.keys()
        for key in graphs_a:
            for field in ("x", "edge_attr", "pos", "edge_index", "k"):
                torch.testing.assert_close(graphs_a[key][field], graphs_b[key][field])


def test_one_encoder_call_for_many_frames() -> None:
    frames = [synthetic_observation(seed=s, num_objects=3, size=48) for s in range(5)]
    encoder = CountingEncoder(4, size=16)
    crop = AddCropFeatures(encoder, crop_size=16)
    from sir_pyg.data.transforms import ExtractInstances

    views = [ExtractInstances()(f) for f in frames]
    out = crop.forward_many(views)
    assert encoder.calls == 1
    for sample, original in zip(out, views):
        for cam in sample:
            assert sample[cam].x_crop.shape == (original[cam].mask.size(0), 4)
            assert "x_crop" not in original[cam]  # inputs untouched


def test_one_frame_encodes_all_views_in_one_call() -> None:
    from sir_pyg.data.transforms import ExtractInstances

    frame = ExtractInstances()(synthetic_observation(seed=1, num_objects=3, size=48))
    assert len(frame) == 2
    encoder = CountingEncoder(4, size=16)
    crop = AddCropFeatures(encoder, crop_size=16)
    out = crop(frame)
    assert encoder.calls == 1
    for cam, view in frame.items():  # each view's rows are its own nodes' embeddings
        alone = crop.transform_view(view.clone(), cam).x_crop
        torch.testing.assert_close(out[cam].x_crop, alone)
        assert "x_crop" not in view


def test_dataset_batched_build_equals_frame_by_frame(tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    with DemoWriter(path) as writer:
        for demo in range(2):
            steps = [synthetic_observation(seed=demo, num_objects=3, size=48) for _ in range(5)]
            writer.append_demo(steps, np.zeros((5, 3), np.float32))
    crop_path = save_encoder(ResNet8(embedding_dim=6, widths=(8, 8, 8)), tmp_path / "crop.pt")
    config = SceneGraphConfig(
        modalities=("box", "crop"),
        cameras=("left", "right"),
        crop_encoder=str(crop_path),
        crop_dim=6,
    )
    kwargs = dict(text_encoder=HashingTextEncoder(8), progress=False)
    one = DemoWindowDataset(path, config, cache_dir=tmp_path / "a", frames_per_batch=1, **kwargs)
    many = DemoWindowDataset(path, config, cache_dir=tmp_path / "b", frames_per_batch=4, **kwargs)
    assert len(one) == len(many) == 10
    for i in range(len(one)):
        for cam in ("left", "right"):
            torch.testing.assert_close(one[i][cam].x, many[i][cam].x)
