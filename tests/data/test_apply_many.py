"""Encoders batched across frames (`apply_many`) give exactly the per-frame results."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch_geometric.data import Data
from torch_geometric.transforms import Compose

from sir_pyg.data.hdf5 import DemoWriter
from sir_pyg.data.observation import Observation
from sir_pyg.data.scene_graph import fully_connected_edge_index, validate_scene_graph
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms import (
    AddCropFeatures,
    BuildFusionGraph,
    apply_many,
    scene_graph_transform,
)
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


def renumbered(seed: int, size: int, new_id: int) -> Observation:
    """A synthetic frame whose robot (id 2, ~87 pixels per view at 48 px) has id ``new_id``."""
    obs = synthetic_observation(seed=seed, num_objects=3, size=size)
    cameras = {}
    for cam, frame in obs.cameras.items():
        seg = frame.segmentation.astype(np.int64)
        seg[seg == 2] = new_id
        cameras[cam] = dataclasses.replace(frame, segmentation=seg)
    names = dict(obs.id_to_name)
    names[new_id] = names.pop(2)
    return dataclasses.replace(obs, cameras=cameras, id_to_name=names)


def mixed_frames() -> list[Observation]:
    """Frames of three image sizes; per size the ids need a float (id 70,000), uint8 and
    uint16 (id 300) work image, and batching puts uint8 frames in a float batch."""
    frames = [synthetic_observation(seed=s, num_objects=3 + s % 3, size=48) for s in range(5)]
    frames += [synthetic_observation(seed=9, num_objects=4, size=64), renumbered(5, 56, 300)]
    return [*frames[:3], renumbered(11, 48, 70_000), *frames[3:]]


@pytest.mark.parametrize("opening", [0, 3, 4])
def test_extract_instances_many_equals_one_by_one(opening: int) -> None:
    from sir_pyg.data.transforms import ExtractInstances

    frames = mixed_frames()
    extract = ExtractInstances(opening=opening, min_pixels=4)
    batched = extract.forward_many(frames)
    for frame, views in zip(frames, batched):
        alone = extract(frame)
        assert views.keys() == alone.keys()
        for cam, view in views.items():
            assert view.keys() == alone[cam].keys()
            for key, value in view.items():
                if isinstance(value, torch.Tensor):
                    assert value.dtype == alone[cam][key].dtype, key
                    assert torch.equal(value, alone[cam][key]), key
                else:
                    assert value == alone[cam][key], key
    assert 70_000 in batched[3]["left"].instance.tolist()


@pytest.mark.parametrize("views", ["split", "fusion"])
def test_label_box_chain_batched_is_bitwise_per_frame(views: str) -> None:
    frames = mixed_frames()
    vocab = LabelVocabulary(VOCAB.labels, aliases={f"cube_{i}": "cube" for i in range(9)})
    transform = scene_graph_transform(("label", "box"), vocabulary=vocab, views=views)
    batched = apply_many(transform, frames)
    for frame, out in zip(frames, batched):
        alone = transform(frame)
        graphs_a = alone if isinstance(alone, dict) else {"g": alone}
        graphs_b = out if isinstance(out, dict) else {"g": out}
        for key, g in graphs_a.items():
            h = graphs_b[key]
            assert sorted(g.keys()) == sorted(h.keys())
            for field in g.keys():  # noqa: SIM118
                if isinstance(g[field], torch.Tensor):
                    assert g[field].dtype == h[field].dtype, field
                    assert torch.equal(g[field], h[field]), field
                else:
                    assert g[field] == h[field], field


def test_batched_graph_fields_own_their_storage() -> None:
    frames = [synthetic_observation(seed=s, num_objects=4, size=48) for s in range(3)]
    transform = scene_graph_transform(("label", "box"), vocabulary=VOCAB)
    graphs = [g for out in apply_many(transform, frames) for g in out.values()]
    for field in ("x", "edge_attr", "edge_index", "label", "relevant"):
        pointers = {g[field].untyped_storage().data_ptr() for g in graphs}
        assert len(pointers) == len(graphs), field  # no graph shares a buffer with another
    graphs[0].edge_attr.add_(1)  # in-place changes stay in their own graph
    again = [g for out in apply_many(transform, frames) for g in out.values()]
    assert torch.equal(graphs[1].edge_attr, again[1].edge_attr)


def test_batched_label_error_still_names_the_camera() -> None:
    frames = [synthetic_observation(seed=s, num_objects=3, size=48) for s in range(2)]
    small = LabelVocabulary(["table", "robot", "gripper"])  # no cube
    transform = scene_graph_transform(("label", "box"), vocabulary=small, min_pixels=1)
    with pytest.raises(ValueError, match=r"camera 'left'.*cube"):
        apply_many(transform, frames)


# --- Fusion builder: batched over frames vs a frame-by-frame reference --------------------


def reference_fusion(data: dict, modalities: tuple[str, ...]) -> Data:
    """The Fusion Graph of one frame, written frame by frame and view by view (the
    builder's earlier implementation), as the reference for the batched builder."""
    fields = {"label": "x_label", "box": "x_box", "crop": "x_crop", "points": "x_points"}
    cams = list(data)
    ids = torch.unique(torch.cat([data[cam].instance for cam in cams]))
    n, v = int(ids.numel()), len(cams)
    slot = [torch.searchsorted(ids, data[cam].instance) for cam in cams]
    present = torch.zeros(n, v, dtype=torch.bool)
    for j, s in enumerate(slot):
        present[s, j] = True
    names: list = [None] * n
    relevant = torch.zeros(n, dtype=torch.bool)
    label = torch.full((n,), -1, dtype=torch.long)
    for cam, s in zip(cams, slot):
        for i, name in zip(s.tolist(), data[cam].names):
            names[i] = name
        relevant[s] = data[cam].relevant
        if "label" in data[cam]:
            label[s] = data[cam].label
    parts = []
    if "label" in modalities:
        onehot = torch.zeros(n, data[cams[0]].x_label.size(1))
        for cam, s in zip(cams, slot):
            onehot[s] = data[cam].x_label
        parts.append(onehot)
    for j, (cam, s) in enumerate(zip(cams, slot)):
        parts.append(present[:, j : j + 1].float())
        for m in (m for m in modalities if m != "label"):
            feat = data[cam][fields[m]]
            block = torch.zeros(n, feat.size(1))
            block[s] = feat.float()
            parts.append(block)
    edge_index = fully_connected_edge_index(n)
    g = Data(x=torch.cat(parts, dim=1), edge_index=edge_index)

    def dist(p: torch.Tensor) -> torch.Tensor:
        return (p[edge_index[0]] - p[edge_index[1]]).norm(dim=-1, keepdim=True).float()

    if "points" in modalities:
        pos = torch.zeros(n, 3)
        for cam, s in zip(cams, slot):
            pos[s] += data[cam].pos
        g.pos = pos / present.sum(1, keepdim=True).clamp_min(1)
        g.edge_attr = dist(g.pos)
    elif "box" in modalities:
        cols = []
        for j, (cam, s) in enumerate(zip(cams, slot)):
            centre = torch.zeros(n, 2)
            centre[s] = data[cam].box_centre
            both = (present[edge_index[0], j] & present[edge_index[1], j]).float().view(-1, 1)
            cols += [dist(centre) * both, both]
        g.edge_attr = torch.cat(cols, dim=1)
    else:
        g.edge_attr = torch.ones(edge_index.size(1), 1)
    g.label, g.names, g.relevant = label, [str(x) for x in names], relevant
    g.k = relevant.sum().clamp_min(1).view(1).long()
    g.present = present
    return g


FUSION_MODALITIES = [
    ("label", "box"),
    ("label",),
    ("box", "points"),
    ("label", "box", "crop", "points"),
]


@pytest.mark.parametrize("modalities", FUSION_MODALITIES, ids="+".join)
def test_fusion_batched_equals_frame_by_frame_reference(modalities: tuple[str, ...]) -> None:
    torch.manual_seed(0)
    frames = [synthetic_observation(seed=s, num_objects=3 + s % 3, size=64) for s in range(10)]
    transform = scene_graph_transform(
        modalities,
        vocabulary=VOCAB,
        crop_encoder=ResNet8(embedding_dim=8, widths=(8, 8, 8)).eval(),
        point_encoder=PointNetEncoder(embedding_dim=8, hidden=(8, 8)).eval(),
        views="fusion",
        num_points=32,
    )
    builder = transform.transforms[-1]
    assert isinstance(builder, BuildFusionGraph)
    views = apply_many(Compose(transform.transforms[:-1]), frames)
    batched = builder.forward_many(views)
    assert not all(bool(g.present.all()) for g in batched)  # some object is missed by a view
    for sample, got in zip(views, batched):
        want = reference_fusion(sample, builder.modalities)
        assert list(got.keys()) == list(want.keys())
        for field in want.keys():  # noqa: SIM118
            if isinstance(want[field], torch.Tensor):
                assert got[field].dtype == want[field].dtype, field
                assert torch.equal(got[field], want[field]), field
            else:
                assert got[field] == want[field], field
        validate_scene_graph(got, where="fusion graph")


def test_fusion_batched_fields_own_their_storage() -> None:
    frames = [synthetic_observation(seed=s, num_objects=4, size=48) for s in range(3)]
    transform = scene_graph_transform(("label", "box"), vocabulary=VOCAB, views="fusion")
    graphs = apply_many(transform, frames)
    for field in ("x", "edge_attr", "edge_index", "label", "relevant", "k", "present"):
        for g in graphs:  # each field's buffer holds that graph's values only
            assert g[field].untyped_storage().nbytes() == g[field].nbytes, field
    graphs[0].x.add_(1)
    again = apply_many(transform, frames)
    assert torch.equal(graphs[1].x, again[1].x)


def test_fusion_batched_frames_with_other_cameras_and_an_empty_frame() -> None:
    two = synthetic_observation(seed=1, num_objects=3, size=48)
    three = synthetic_observation(seed=2, num_objects=3, size=48, cameras=("left", "right", "top"))
    transform = scene_graph_transform(("label", "box"), vocabulary=VOCAB, views="fusion")
    mixed = apply_many(transform, [two, three, two])
    assert [g.present.size(1) for g in mixed] == [2, 3, 2]
    assert torch.equal(mixed[0].x, transform(two).x) and torch.equal(mixed[2].x, mixed[0].x)
    builder = transform.transforms[-1]
    views = apply_many(Compose(transform.transforms[:-1]), [two, two])
    empty = {cam: view.clone() for cam, view in views[1].items()}
    for view in empty.values():  # the second frame: no camera sees anything
        keep = torch.zeros(view.instance.numel(), dtype=torch.bool)
        for key, value in view.items():
            if isinstance(value, torch.Tensor) and value.size(0) == keep.numel():
                view[key] = value[keep]
        view.names = []
    with pytest.raises(ValueError, match=r"no object is visible in any of the cameras"):
        builder.forward_many([views[0], empty])


def test_fusion_batched_with_a_view_without_labels() -> None:
    frames = [synthetic_observation(seed=s, num_objects=4, size=48) for s in range(3)]
    transform = scene_graph_transform(("label", "box"), vocabulary=VOCAB, views="fusion")
    views = apply_many(Compose(transform.transforms[:-1]), frames)
    views = [{cam: view.clone() for cam, view in sample.items()} for sample in views]
    for sample in views:  # labels on the left view only, and there not in the middle frame
        del sample["right"].label
    del views[1]["left"].label
    builder = transform.transforms[-1]
    for sample, got in zip(views, builder.forward_many(views)):
        want = reference_fusion(sample, builder.modalities)
        assert torch.equal(got.label, want.label) and torch.equal(got.x, want.x)
    assert (builder.forward_many(views)[1].label == -1).all()
    assert (builder.forward_many(views)[0].label >= 0).any()
