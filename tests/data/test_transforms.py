"""Tests for sir_pyg.data.transforms: observations -> per-view node sets -> scene graphs.

Most tests use small hand-made frames whose answers are computed by hand: an 8 × 10 image
with a 3 × 4 rectangle of id 2 (``cube``, rows 1–3, columns 1–4) and a 2 × 2 square of id 5
(``bowl``, rows 5–6, columns 7–8), seen at a constant depth through a known pinhole camera.
"""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.data import Batch, Data
from torch_geometric.transforms import Compose
from torchvision.ops import roi_align

from sir_pyg.data.observation import CameraFrame, Observation, ObservationError
from sir_pyg.data.scene_graph import validate_scene_graph
from sir_pyg.data.synthetic import synthetic_observation, synthetic_scene
from sir_pyg.data.transforms import (
    AddBoxFeatures,
    AddCropFeatures,
    AddLabelFeatures,
    AddPointFeatures,
    BuildFusionGraph,
    BuildSplitViewGraphs,
    ExtractInstances,
    LabelVocabulary,
    backproject,
    binary_dilation,
    binary_opening,
    box_features,
    edge_feature_dim,
    extract_crops,
    extract_crops_many,
    mask_boxes,
    node_feature_dim,
    scene_graph_transform,
)

H, W = 8, 10
DEPTH = 2.0
ID_TO_NAME = {2: "cube", 3: "plate", 5: "bowl", 7: "crumb"}
COLOURS = {2: (200, 50, 10), 3: (10, 220, 30), 5: (10, 100, 250), 7: (255, 255, 255)}
BACKGROUND = (60, 60, 60)
VOCAB = LabelVocabulary(["table", "cube", "plate", "bowl", "crumb"])  # cube 1, plate 2, bowl 3
K_A = np.array([[20.0, 0.0, 4.5], [0.0, 25.0, 3.5], [0.0, 0.0, 1.0]])
RECT = (slice(1, 4), slice(1, 5))  # id 2: box (x0, y0, x1, y1) = (1, 1, 5, 4)
SQUARE = (slice(5, 7), slice(7, 9))  # id 5: box (7, 5, 9, 7)


def rotation(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * x + (1 - math.cos(angle)) * x @ x


def rigid(axis, angle: float, translation) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation(axis, angle)
    t[:3, 3] = translation
    return t


T_A = rigid((1, 2, 3), 0.7, (0.3, -0.2, 1.5))
T_B = rigid((0, 1, 0), -0.4, (1.0, 0.5, 0.2))


def seg_main() -> np.ndarray:
    seg = np.zeros((H, W), np.int32)
    seg[RECT] = 2
    seg[SQUARE] = 5
    return seg


def frame(seg, depth=DEPTH, k=K_A, t=T_A) -> CameraFrame:
    rgb = np.empty((*seg.shape, 3), np.uint8)
    rgb[:] = BACKGROUND
    for i, colour in COLOURS.items():
        rgb[seg == i] = colour
    if np.isscalar(depth):
        depth = np.full(seg.shape, depth, np.float32)
    return CameraFrame(rgb=rgb, depth=depth, segmentation=seg, intrinsics=k, extrinsics=t)


def observation(frames: dict[str, CameraFrame], relevant=("cube",)) -> Observation:
    return Observation(
        cameras=frames,
        id_to_name=ID_TO_NAME,
        instruction="put the cube in the bowl",
        task="stack",
        relevant=frozenset(relevant),
    )


def main_obs(**kwargs) -> Observation:
    return observation({"a": frame(seg_main())}, **kwargs)


def two_view_obs(relevant=("cube",)) -> Observation:
    """View ``a`` sees cube + bowl; view ``b`` sees plate (id 3) + bowl, not the cube."""
    seg_b = np.zeros((H, W), np.int32)
    seg_b[0:3, 5:9] = 3
    seg_b[4:8, 1:4] = 5
    return observation({"a": frame(seg_main()), "b": frame(seg_b, 3.0, t=T_B)}, relevant)


def extract(obs: Observation, **kwargs):
    kwargs.setdefault("min_pixels", 1)
    kwargs.setdefault("opening", 0)
    return ExtractInstances(**kwargs)(obs)


class Recorder(nn.Module):
    """Wraps an encoder, recording the batches it is called with."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner
        self.calls: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls.append(x.clone())
        return self.inner(x)


def crop_encoder(size: int = 16, dim: int = 7) -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Flatten(), nn.Linear(3 * size * size, dim))


def point_encoder(points: int = 8, dim: int = 4) -> nn.Module:
    torch.manual_seed(1)
    return nn.Sequential(nn.Flatten(), nn.Linear(points * 3, dim))


def world_of(u: float, v: float, depth: float, k=K_A, t=T_A) -> np.ndarray:
    cam = np.array([(u - k[0, 2]) / k[0, 0] * depth, (v - k[1, 2]) / k[1, 1] * depth, depth])
    return t[:3, :3] @ cam + t[:3, 3]


def snapshot(views: dict[str, Data]) -> dict:
    return {
        cam: {
            key: (value.clone() if torch.is_tensor(value) else copy.deepcopy(value))
            for key, value in view.items()
        }
        for cam, view in views.items()
    }


def assert_same(views: dict[str, Data], snap: dict) -> None:
    assert set(views) == set(snap)
    for cam, view in views.items():
        assert set(view.keys()) == set(snap[cam]), cam
        for key, value in view.items():
            if torch.is_tensor(value):
                assert value.dtype == snap[cam][key].dtype
                assert torch.equal(value, snap[cam][key]), (cam, key)
            else:
                assert value == snap[cam][key], (cam, key)


def assert_graphs_equal(a: Data, b: Data) -> None:
    assert set(a.keys()) == set(b.keys())
    for key, value in a.items():
        if torch.is_tensor(value):
            assert torch.equal(value, b[key]), key
        else:
            assert value == b[key], key


# --- ExtractInstances -----------------------------------------------------------------------


def test_extract_instances_nodes_names_boxes_masks():
    obs = main_obs()
    views = extract(obs)
    assert list(views) == ["a"]
    v = views["a"]
    assert v.num_nodes == 2
    assert v.instance.tolist() == [2, 5]
    assert v.names == ["cube", "bowl"]
    assert v.box.tolist() == [[1, 1, 5, 4], [7, 5, 9, 7]]
    assert v.mask.dtype == torch.bool and v.mask.shape == (2, H, W)
    seg = torch.from_numpy(seg_main())
    assert torch.equal(v.mask[0], seg == 2) and torch.equal(v.mask[1], seg == 5)
    assert v.relevant.tolist() == [True, False]
    f = obs.cameras["a"]
    assert torch.equal(v.rgb, torch.from_numpy(f.rgb))
    assert torch.equal(v.depth, torch.from_numpy(f.depth))
    assert torch.equal(v.intrinsics, torch.from_numpy(K_A))
    assert torch.equal(v.extrinsics, torch.from_numpy(T_A))
    assert v.instruction == "put the cube in the bowl" and v.task == "stack"


def test_nodes_are_in_instance_id_order():
    seg = np.zeros((H, W), np.int32)
    seg[0:3, 6:9] = 7  # top right, largest id
    seg[5:8, 0:3] = 3
    seg[0:3, 0:3] = 5
    v = extract(observation({"a": frame(seg)}, relevant=("plate",)))["a"]
    assert v.instance.tolist() == [3, 5, 7]
    assert v.names == ["plate", "bowl", "crumb"]
    assert v.box.tolist() == [[0, 5, 3, 8], [0, 0, 3, 3], [6, 0, 9, 3]]


def speck_obs() -> Observation:
    seg = seg_main()
    seg[4, 2] = 2  # a 1-pixel speck attached below the rectangle
    seg[6, 1] = 7  # a 1-pixel instance on its own
    return observation({"a": frame(seg)})


def test_opening_removes_specks_and_single_pixel_instances():
    obs = speck_obs()
    raw = extract(obs)["a"]  # no opening: the speck and the crumb are there
    assert raw.instance.tolist() == [2, 5, 7]
    assert raw.box[0].tolist() == [1, 1, 5, 5]
    assert int(raw.mask[0].sum()) == 13
    opened = extract(obs, opening=2)["a"]  # a 2 × 2 opening keeps the 2 × 2 square
    assert opened.instance.tolist() == [2, 5]
    assert opened.box.tolist() == [[1, 1, 5, 4], [7, 5, 9, 7]]
    seg = torch.from_numpy(seg_main())
    assert torch.equal(opened.mask[0], seg == 2) and torch.equal(opened.mask[1], seg == 5)
    default = ExtractInstances(min_pixels=1)(obs)["a"]  # 3 × 3: the square goes too
    assert default.instance.tolist() == [2]
    assert torch.equal(default.mask[0], seg == 2)


@pytest.mark.parametrize("size", [2, 3, 4, 5])
def test_opening_matches_binary_opening_and_is_anti_extensive(size):
    rng = np.random.default_rng(0)
    seg = np.zeros((24, 30), np.int32)
    for i in range(1, 9):  # random rectangles, some touching the border, plus noise
        r, q = rng.integers(0, 20), rng.integers(0, 26)
        seg[r : r + rng.integers(1, 13), q : q + rng.integers(1, 13)] = i
    noise = rng.random(seg.shape) < 0.04
    seg[noise] = rng.integers(0, 9, size=int(noise.sum()))
    obs = Observation(
        cameras={"a": frame(seg)},
        id_to_name={i: f"obj{i}" for i in range(1, 9)},
        instruction="x",
        task="x",
        relevant=frozenset({"obj1"}),
    )
    v = ExtractInstances(min_pixels=1, opening=size)(obs)["a"]
    ids = [i for i in range(1, 9) if (seg == i).any()]
    want = binary_opening(torch.from_numpy(np.stack([seg == i for i in ids])), size)
    kept = [j for j in range(len(ids)) if want[j].any()]
    assert 0 < len(kept) < len(ids)  # the opening drops some instances, not all
    assert v.instance.tolist() == [ids[j] for j in kept]
    assert torch.equal(v.mask, want[kept])
    for j, i in enumerate(v.instance.tolist()):
        assert not bool((v.mask[j] & ~torch.from_numpy(seg == i)).any())  # a subset
    assert torch.equal(v.box, mask_boxes(v.mask))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int64, np.uint64])
def test_any_integer_segmentation_dtype(dtype):
    obs = observation({"a": frame(seg_main().astype(dtype))})
    v = extract(obs)["a"]
    assert v.instance.dtype == torch.long and v.instance.tolist() == [2, 5]
    assert v.box.tolist() == [[1, 1, 5, 4], [7, 5, 9, 7]]


@pytest.mark.parametrize("offset", [300, 70_000, 2**25])  # uint16, float32, float64 work
def test_large_instance_ids_give_the_same_nodes(offset):
    """Ids past uint8 take the wider work buffers; masks and boxes match the small ids'."""
    seg = seg_main()
    big = np.where(seg > 0, seg + offset, 0)
    frames = {"a": frame(seg), "b": frame(seg_main()[::-1].copy())}
    want = ExtractInstances().forward_many([observation(frames)])[0]
    obs = Observation(
        cameras={
            "a": replace(frames["a"], segmentation=big),
            "b": replace(
                frames["b"],
                segmentation=np.where(
                    frames["b"].segmentation > 0, frames["b"].segmentation + offset, 0
                ),
            ),
        },
        id_to_name={i + offset: name for i, name in ID_TO_NAME.items()},
        instruction="put the cube in the bowl",
        task="stack",
        relevant=frozenset({"cube"}),
    )
    got = ExtractInstances().forward_many([obs])[0]
    for cam in ("a", "b"):
        assert got[cam].instance.tolist() == [i + offset for i in want[cam].instance.tolist()]
        assert torch.equal(got[cam].mask, want[cam].mask)
        assert torch.equal(got[cam].box, want[cam].box)
        assert got[cam].names == want[cam].names


def test_min_pixels_drops_small_masks():
    obs = main_obs()
    assert extract(obs, min_pixels=4)["a"].names == ["cube", "bowl"]  # bowl has 4 pixels
    assert extract(obs, min_pixels=5)["a"].names == ["cube"]
    assert extract(obs, min_pixels=12)["a"].names == ["cube"]  # cube has 12
    with pytest.raises(ObservationError, match=r"no instance is visible.*under 13 pixels"):
        extract(obs, min_pixels=13)


def test_extract_instances_camera_selection_and_order():
    obs = two_view_obs()
    assert list(ExtractInstances(["b", "a"])(obs)) == ["b", "a"]
    assert list(ExtractInstances(["b"])(obs)) == ["b"]
    assert list(ExtractInstances()(obs)) == ["a", "b"]


def test_extract_instances_validates_the_observation():
    f = frame(seg_main())
    depth = f.depth.copy()
    depth[0, 0] = np.nan
    obs = observation({"a": replace(f, depth=depth)})
    extract(obs)  # allowed by default: the point transform skips it
    with pytest.raises(ObservationError, match="camera 'a': `depth` has 1 invalid"):
        ExtractInstances(allow_invalid_depth=False)(obs)
    bad = observation({"a": replace(f, rgb=f.rgb.astype(np.float32))})
    with pytest.raises(ObservationError, match="step 4 camera 'a': `rgb`"):
        ExtractInstances().forward(bad, where="step 4")


def test_extract_instances_bad_arguments():
    with pytest.raises(ValueError, match="min_pixels"):
        ExtractInstances(min_pixels=0)
    with pytest.raises(ValueError, match="opening"):
        ExtractInstances(opening=-1)


def test_binary_dilation():
    m = torch.zeros(1, 7, 7, dtype=torch.bool)
    m[0, 3, 3] = True
    grown = binary_dilation(m, 2)
    want = torch.zeros(7, 7, dtype=torch.bool)
    want[1:6, 1:6] = True
    assert torch.equal(grown[0], want)
    assert binary_dilation(m, 0) is m


@pytest.mark.parametrize("pixels", [1, 2, 3])
def test_binary_dilation_equals_max_pool(pixels: int) -> None:
    # Reference: a (2p+1) max pool of each mask on its own. Masks touch every border and
    # each other, so growing across the image edge or into the next mask would show.
    rng = torch.Generator().manual_seed(pixels)
    masks = torch.rand(6, 23, 17, generator=rng) > 0.93
    masks[0, 0, 0] = masks[1, -1, -1] = masks[2, :, 0] = True
    want = F.max_pool2d(masks.unsqueeze(1).float(), 2 * pixels + 1, 1, pixels).squeeze(1) > 0.5
    got = binary_dilation(masks, pixels)
    assert got.dtype == torch.bool and torch.equal(got, want)
    assert not masks.equal(got)  # the input is not changed in place


# --- box and label features -----------------------------------------------------------------


BOX_CUBE = [0.1, 0.125, 0.5, 0.125, 0.1, 0.5, 0.5, 0.5, 0.3, 0.3125]
BOX_BOWL = [0.7, 0.625, 0.9, 0.625, 0.7, 0.875, 0.9, 0.875, 0.8, 0.75]
CENTRE_DISTANCE = math.sqrt(0.5**2 + 0.4375**2)  # (0.3, 0.3125) - (0.8, 0.75)
# centroid pixels (2.5, 2) and (7.5, 5.5) at depth 2: distance 2 · |(5 / 20, 3.5 / 25)|
POINT_DISTANCE = DEPTH * math.sqrt((5 / 20) ** 2 + (3.5 / 25) ** 2)


def test_box_features_exact():
    v = AddBoxFeatures()(extract(main_obs()))["a"]
    assert v.x_box.dtype == torch.float32 and v.x_box.shape == (2, 10)
    torch.testing.assert_close(v.x_box, torch.tensor([BOX_CUBE, BOX_BOWL]), rtol=0, atol=1e-7)
    torch.testing.assert_close(v.box_centre, torch.tensor([[0.3, 0.3125], [0.8, 0.75]]))
    assert v.box.tolist() == [[1, 1, 5, 4], [7, 5, 9, 7]]


def test_box_features_from_masks_when_no_box_field():
    views = extract(main_obs())
    bare = {"a": Data(mask=views["a"].mask)}
    out = AddBoxFeatures()(bare)["a"]
    assert out.box.tolist() == [[1, 1, 5, 4], [7, 5, 9, 7]]
    assert torch.equal(out.x_box, box_features(out.box, H, W))


def test_label_features_are_vocabulary_one_hots():
    v = AddLabelFeatures(VOCAB)(extract(main_obs()))["a"]
    assert v.label.dtype == torch.long and v.label.tolist() == VOCAB.indices(v.names) == [1, 3]
    assert v.x_label.dtype == torch.float32 and v.x_label.shape == (2, len(VOCAB))
    assert torch.equal(v.x_label, torch.eye(len(VOCAB))[[1, 3]])


def test_label_features_unknown_name_and_catch_all():
    views = extract(main_obs())
    with pytest.raises(ValueError, match="camera 'a': instance 'bowl' has no label"):
        AddLabelFeatures(LabelVocabulary(["cube"]))(views)
    v = AddLabelFeatures(LabelVocabulary(["cube", "misc"], other="misc"))(views)["a"]
    assert v.label.tolist() == [0, 1]


# --- Split-View graphs ----------------------------------------------------------------------


def features(obs, crop=False, points=False, num_points=8):
    chain = [ExtractInstances(min_pixels=1, opening=0), AddLabelFeatures(VOCAB), AddBoxFeatures()]
    if crop:
        chain.append(AddCropFeatures(crop_encoder(), crop_size=16))
    if points:
        chain.append(AddPointFeatures(point_encoder(num_points), num_points=num_points))
    return Compose(chain)(obs)


def test_split_view_label_box_known_answer():
    g = BuildSplitViewGraphs(["box", "label"], validate=True)(features(main_obs()))["a"]
    onehot = torch.eye(len(VOCAB))[[1, 3]]
    torch.testing.assert_close(g.x, torch.cat([onehot, torch.tensor([BOX_CUBE, BOX_BOWL])], 1))
    assert g.x.shape[1] == node_feature_dim(["label", "box"], num_labels=len(VOCAB))
    assert g.edge_index.tolist() == [[0, 1], [1, 0]]
    torch.testing.assert_close(g.edge_attr, torch.full((2, 1), CENTRE_DISTANCE))
    assert g.edge_attr.shape[1] == edge_feature_dim(["label", "box"])
    assert g.label.tolist() == [1, 3]
    assert g.names == ["cube", "bowl"]
    assert g.relevant.tolist() == [True, False]
    assert g.k.tolist() == [1]
    assert "pos" not in g and "mask" not in g and "rgb" not in g


def test_split_view_edges_fully_connected_without_self_loops():
    seg = seg_main()
    seg[0, 7:10] = 3
    seg[6:8, 0:2] = 7
    g = BuildSplitViewGraphs(["label"], validate=True)(features(observation({"a": frame(seg)})))
    ei = g["a"].edge_index
    assert ei.shape == (2, 12)
    assert {tuple(e) for e in ei.t().tolist()} == {(i, j) for i in range(4) for j in range(4)} - {
        (i, i) for i in range(4)
    }
    assert torch.equal(g["a"].edge_attr, torch.ones(12, 1))  # label only: ones


def test_split_view_points_edge_distance_and_pos():
    views = features(main_obs(), points=True)
    g = BuildSplitViewGraphs(["label", "box", "points"], validate=True)(views)["a"]
    want_pos = torch.tensor(np.stack([world_of(2.5, 2.0, DEPTH), world_of(7.5, 5.5, DEPTH)]))
    torch.testing.assert_close(g.pos, want_pos.float(), rtol=0, atol=1e-5)
    torch.testing.assert_close(g.edge_attr, torch.full((2, 1), POINT_DISTANCE), atol=1e-5, rtol=0)
    assert g.x.shape[1] == node_feature_dim(["label", "box", "points"], 5, point_dim=4)


def test_split_view_crop_only_edges_are_ones():
    g = BuildSplitViewGraphs(["crop"], validate=True)(features(main_obs(), crop=True))["a"]
    assert g.x.shape == (2, 7) and torch.equal(g.edge_attr, torch.ones(2, 1))
    assert g.label.tolist() == [1, 3]  # kept from the label transform though not a feature


def test_split_view_without_label_transform_has_label_minus_one():
    views = Compose([ExtractInstances(min_pixels=1, opening=0), AddBoxFeatures()])(main_obs())
    g = BuildSplitViewGraphs(["box"], validate=True)(views)["a"]
    assert g.label.tolist() == [-1, -1]


def test_relevant_and_k():
    views = features(two_view_obs(relevant=("cube", "bowl")))
    g = BuildSplitViewGraphs(["label", "box"], validate=True)(views)
    assert g["a"].relevant.tolist() == [True, True] and g["a"].k.tolist() == [2]
    assert g["b"].names == ["plate", "bowl"]
    assert g["b"].relevant.tolist() == [False, True] and g["b"].k.tolist() == [1]


def test_k_is_one_when_no_relevant_object_is_visible():
    # documented: k = visible relevant nodes, at least 1 (top-k needs k >= 1)
    views = features(two_view_obs(relevant=("cube",)))
    g = BuildSplitViewGraphs(["label"], validate=True)(views)["b"]
    assert g.relevant.tolist() == [False, False]
    assert g.k.dtype == torch.long and g.k.tolist() == [1]


def test_split_view_camera_with_no_object_raises_naming_it():
    obs = observation({"a": frame(seg_main()), "c": frame(np.zeros((H, W), np.int32))})
    views = features(obs)
    assert views["c"].num_nodes == 0
    with pytest.raises(ValueError, match="camera 'c' sees no object"):
        BuildSplitViewGraphs(["label", "box"])(views)


# --- back-projection and point features -----------------------------------------------------


def test_backproject_constant_depth_plane_exact():
    d = 1.7
    depth = torch.full((H, W), d)
    got = backproject(depth, torch.from_numpy(K_A), torch.from_numpy(T_A))
    assert got.shape == (H, W, 3) and got.dtype == torch.float32
    want = np.stack([[world_of(u, v, d) for u in range(W)] for v in range(H)])
    np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=1e-5)
    # the points lie on the plane z_cam = d: transform back into the camera frame
    cam = (got.double().numpy() - T_A[:3, 3]) @ T_A[:3, :3]
    np.testing.assert_allclose(cam[..., 2], d, atol=1e-5)
    # and project onto their own pixels
    uv = cam @ K_A.T
    v, u = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(uv[..., 0] / uv[..., 2], u, atol=1e-5)
    np.testing.assert_allclose(uv[..., 1] / uv[..., 2], v, atol=1e-5)


def test_backproject_identity_camera():
    depth = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    k = torch.tensor([[2.0, 0, 0.5], [0, 4.0, 0.5], [0, 0, 1]])
    got = backproject(depth, k, torch.eye(4))
    want = torch.tensor(
        [
            [[-0.25, -0.125, 1.0], [0.5, -0.25, 2.0]],
            [[-0.75, 0.375, 3.0], [1.0, 0.5, 4.0]],
        ]
    )
    torch.testing.assert_close(got, want)


@pytest.fixture(scope="module")
def synthetic():
    obs = synthetic_observation(seed=0, size=96)
    views = AddPointFeatures()(ExtractInstances()(obs))
    return obs, views


def test_synthetic_point_positions_inside_each_cube(synthetic):
    _, views = synthetic
    boxes = {b.name: b for b in synthetic_scene(0)}
    cubes = [n for n in boxes if n.startswith("cube_")]
    pos = {}
    for cam, v in views.items():
        assert v.pos.dtype == torch.float32
        for name, p in zip(v.names, v.pos.double().numpy()):
            b = boxes[name]
            assert (p >= np.asarray(b.low) - 1e-4).all() and (p <= np.asarray(b.high) + 1e-4).all()
            pos[cam, name] = p
    for name in cubes:
        assert ("left", name) in pos and ("right", name) in pos
        # visible faces differ between views: centroids agree within a few cm
        assert np.linalg.norm(pos["left", name] - pos["right", name]) < 0.05


def test_invalid_depth_pixels_are_skipped():
    f = frame(seg_main())
    depth = f.depth.copy()
    depth[1, 1:5] = [np.nan, 0.0, -1.0, np.inf]  # first rectangle row: all invalid
    depth[0, 0] = np.nan  # background: must not poison anyone's centroid
    obs = observation({"a": replace(f, depth=depth)})
    enc = Recorder(point_encoder(16))
    v = AddPointFeatures(enc, num_points=16)(extract(obs))["a"]
    # cube: the two valid rows 2–3, columns 1–4 -> centroid pixel (2.5, 2.5)
    want = np.stack([world_of(2.5, 2.5, DEPTH), world_of(7.5, 5.5, DEPTH)])
    np.testing.assert_allclose(v.pos.numpy(), want, atol=1e-5)
    # every sampled point is a valid pixel of its object
    (points,) = enc.calls
    assert points.shape == (2, 16, 3)
    valid = [
        np.stack([world_of(u, r, DEPTH) for r in (2, 3) for u in range(1, 5)]),
        np.stack([world_of(u, r, DEPTH) for r in (5, 6) for u in (7, 8)]),
    ]
    for j in range(2):
        sampled = points[j].double().numpy() + v.pos[j].double().numpy()
        dist = np.linalg.norm(sampled[:, None] - valid[j][None], axis=-1).min(axis=1)
        assert dist.max() < 1e-5
    assert v.x_points.shape == (2, 4) and torch.isfinite(v.x_points).all()


def test_object_without_valid_depth_raises_naming_it():
    f = frame(seg_main())
    depth = f.depth.copy()
    depth[SQUARE] = 0.0
    obs = observation({"a": replace(f, depth=depth)})
    with pytest.raises(ValueError, match=r"camera 'a': objects \['bowl'\] have no valid depth"):
        AddPointFeatures()(extract(obs))


def test_point_features_bad_num_points():
    with pytest.raises(ValueError, match="num_points"):
        AddPointFeatures(num_points=0)


# --- crops ----------------------------------------------------------------------------------


def test_extract_crops_wide_object_keeps_aspect():
    rgb = torch.zeros(20, 30, 3, dtype=torch.uint8)
    rgb[:] = 90  # non-black background
    rgb[9:11, 5:25] = torch.tensor([200, 100, 50], dtype=torch.uint8)
    mask = torch.zeros(1, 20, 30, dtype=torch.bool)
    mask[0, 9:11, 5:25] = True
    crops = extract_crops(rgb, mask, size=64, dilation=0)
    assert crops.shape == (1, 3, 64, 64) and crops.dtype == torch.float32
    assert crops.min() >= 0 and crops.max() <= 1
    # a 20 × 2 object in a 20 × 20 square: rows ≈ 28.8–35.2 of 64, black above and below
    assert crops[0, :, :27].max() == 0 and crops[0, :, 38:].max() == 0
    colour = torch.tensor([200, 100, 50]) / 255
    torch.testing.assert_close(crops[0, :, 31:33, 2:62], colour.view(3, 1, 1).expand(3, 2, 60))
    # the same object transposed (tall) is padded left/right instead
    tall = extract_crops(rgb.transpose(0, 1).contiguous(), mask.transpose(1, 2), 64, 0)
    torch.testing.assert_close(tall, crops.transpose(2, 3))


def test_extract_crops_black_outside_the_dilated_mask():
    rng = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (16, 16, 3), dtype=torch.uint8, generator=rng)
    masks = torch.zeros(2, 16, 16, dtype=torch.bool)
    masks[0, 5:9, 4:10] = True
    masks[1, 12:14, 12:16] = True  # touches the right border
    crops = extract_crops(rgb, masks, size=32, dilation=2)
    assert crops.shape == (2, 3, 32, 32) and crops.min() >= 0 and crops.max() <= 1
    grown = binary_dilation(masks, 2)
    for j in range(2):
        # pixels outside the dilated mask do not matter at all ...
        scrambled = torch.randint(0, 256, (16, 16, 3), dtype=torch.uint8, generator=rng)
        mixed = torch.where(grown[j].unsqueeze(-1), rgb, scrambled)
        got = extract_crops(mixed, masks[j : j + 1], size=32, dilation=2)
        torch.testing.assert_close(got[0], crops[j], rtol=0, atol=1e-6)
        # ... they are black: the same as cropping a blacked-out image
        black = torch.where(grown[j].unsqueeze(-1), rgb, torch.zeros_like(rgb))
        torch.testing.assert_close(extract_crops(black, masks[j : j + 1], 32, 2)[0], crops[j])
    # pixels inside the dilation ring do matter
    no_ring = extract_crops(rgb, masks, size=32, dilation=0)
    assert not torch.allclose(no_ring, crops)


def test_extract_crops_border_padding_is_black():
    # an object at the image corner gives the same crop as the same object in the middle
    rgb = torch.zeros(20, 30, 3, dtype=torch.uint8)
    mask = torch.zeros(2, 20, 30, dtype=torch.bool)
    rgb[0:2, 0:20] = 200
    mask[0, 0:2, 0:20] = True
    rgb[9:11, 6:26] = 200
    mask[1, 9:11, 6:26] = True
    crops = extract_crops(rgb, mask, size=64, dilation=0)
    torch.testing.assert_close(crops[0], crops[1], rtol=0, atol=1e-6)


def _roi_align_crops(rgb: torch.Tensor, masks: torch.Tensor, size: int, dilation: int):
    """Reference crops: torchvision's RoIAlign (aligned, 2 × 2 samples per bin) on the
    masked image with a 1-pixel black frame (RoIAlign clamps samples within a pixel of the
    border to the edge, so the frame makes the outside black)."""
    grown = binary_dilation(masks, dilation)
    image = rgb.permute(2, 0, 1).float() / 255.0
    masked = F.pad(image.unsqueeze(0) * grown.unsqueeze(1), (1, 1, 1, 1))
    box = mask_boxes(grown).float() + 1.0
    centre = (box[:, :2] + box[:, 2:]) / 2
    half = (box[:, 2:] - box[:, :2]).amax(dim=1, keepdim=True) / 2
    index = torch.arange(len(masks), dtype=torch.float32).view(-1, 1)
    rois = torch.cat([index, centre - half, centre + half], 1)
    return roi_align(masked, rois, output_size=size, sampling_ratio=2, aligned=True)


@pytest.mark.parametrize(("size", "dilation"), [(64, 2), (64, 0), (32, 3), (48, 1)])
def test_extract_crops_equal_roi_align(size: int, dilation: int) -> None:
    obs = synthetic_observation(seed=3, num_objects=5, size=64)
    views = ExtractInstances(min_pixels=4)(obs)
    for view in views.values():
        want = _roi_align_crops(view.rgb, view.mask, size, dilation)
        torch.testing.assert_close(
            extract_crops(view.rgb, view.mask, size, dilation), want, rtol=0, atol=2e-5
        )
        # the boxes ExtractInstances stored give the same crops
        torch.testing.assert_close(
            extract_crops(view.rgb, view.mask, size, dilation, view.box), want, rtol=0, atol=2e-5
        )
    with pytest.raises(ValueError, match="boxes"):
        extract_crops(view.rgb, view.mask, size, dilation, view.box[:1])


def test_extract_crops_no_mask():
    crops = extract_crops(torch.zeros(4, 4, 3, dtype=torch.uint8), torch.zeros(0, 4, 4).bool())
    assert crops.shape == (0, 3, 64, 64)


def test_crop_features_one_batched_encoder_call():
    enc = Recorder(crop_encoder(64, dim=5))
    transform = AddCropFeatures(enc)  # default crop size 64
    assert not enc.training and not any(p.requires_grad for p in enc.parameters())
    views = extract(main_obs())
    v = transform(views)["a"]
    assert len(enc.calls) == 1 and enc.calls[0].shape == (2, 3, 64, 64)
    assert v.x_crop.shape == (2, 5) and v.x_crop.dtype == torch.float32
    with torch.no_grad():
        want = enc.inner(extract_crops(views["a"].rgb, views["a"].mask, 64, 2))
    torch.testing.assert_close(v.x_crop, want)


def test_crop_features_empty_view():
    obs = observation({"a": frame(seg_main()), "c": frame(np.zeros((H, W), np.int32))})
    v = AddCropFeatures(crop_encoder(16, 7), crop_size=16)(extract(obs))
    assert v["c"].x_crop.shape == (0, 7) and v["a"].x_crop.shape == (2, 7)


# --- Fusion graphs --------------------------------------------------------------------------


def test_fusion_missing_object_keeps_node_with_zero_block():
    obs = two_view_obs(relevant=("cube", "plate"))
    views = features(obs, crop=True, points=True)
    mods = ["label", "box", "crop", "points"]
    g = BuildFusionGraph(mods, validate=True)(views)
    # union ordered by instance id: cube (2), plate (3), bowl (5)
    assert g.names == ["cube", "plate", "bowl"]
    assert g.present.tolist() == [[True, False], [False, True], [True, True]]
    assert g.label.tolist() == [1, 2, 3]  # plate's label comes from view b
    v = len(VOCAB)
    block = 1 + 10 + 7 + 4
    assert g.x.shape == (3, v + 2 * block)
    assert g.x.shape[1] == node_feature_dim(
        mods, num_labels=v, crop_dim=7, point_dim=4, num_views=2, fusion=True
    )
    assert torch.equal(g.x[:, :v], torch.eye(v)[[1, 2, 3]])  # not zeroed for a missing view
    for j, cam in enumerate(["a", "b"]):
        part = g.x[:, v + j * block : v + (j + 1) * block]
        view = views[cam]
        rows = {"a": [0, 2], "b": [1, 2]}[cam]
        missing = {"a": 1, "b": 0}[cam]
        assert torch.equal(part[missing], torch.zeros(block))
        want = torch.cat([torch.ones(2, 1), view.x_box, view.x_crop, view.x_points], 1)
        assert torch.equal(part[rows], want)
    # pos: mean of the views' centroids where both see the object
    pa, pb = views["a"].pos, views["b"].pos
    torch.testing.assert_close(g.pos, torch.stack([pa[0], pb[0], (pa[1] + pb[1]) / 2]))
    assert g.edge_attr.shape == (6, edge_feature_dim(mods, num_views=2, fusion=True)) == (6, 1)
    torch.testing.assert_close(
        g.edge_attr[:, 0], (g.pos[g.edge_index[0]] - g.pos[g.edge_index[1]]).norm(dim=1)
    )
    assert g.relevant.tolist() == [True, True, False] and g.k.tolist() == [2]


def test_fusion_box_edges_per_view():
    g = BuildFusionGraph(["label", "box"], validate=True)(features(two_view_obs()))
    assert g.edge_attr.shape == (6, edge_feature_dim(["label", "box"], 2, fusion=True)) == (6, 4)
    assert g.x.shape[1] == node_feature_dim(["label", "box"], 5, num_views=2, fusion=True) == 27
    edges = g.edge_index.t().tolist()
    cube_bowl = g.edge_attr[edges.index([0, 2])]
    # view a sees both (hand-computed centre distance); view b misses the cube: 0, flag 0
    torch.testing.assert_close(cube_bowl, torch.tensor([CENTRE_DISTANCE, 1.0, 0.0, 0.0]))
    plate_bowl = g.edge_attr[edges.index([1, 2])]
    assert plate_bowl[:2].tolist() == [0.0, 0.0] and plate_bowl[3] == 1.0
    assert g.edge_attr[edges.index([0, 1])].tolist() == [0.0, 0.0, 0.0, 0.0]


def test_fusion_label_only_layout():
    g = BuildFusionGraph(["label"], validate=True)(features(two_view_obs()))
    assert g.x.shape == (3, node_feature_dim(["label"], 5, num_views=2, fusion=True)) == (3, 7)
    assert g.x[:, 5:].tolist() == [[1, 0], [0, 1], [1, 1]]  # presence flags per view
    assert torch.equal(g.edge_attr, torch.ones(6, 1))


def test_fusion_synthetic_object_missing_from_one_view():
    vocab = LabelVocabulary(
        ["table", "robot", "gripper", "cube"], aliases={f"cube_{j}": "cube" for j in range(4)}
    )
    transform = Compose(
        [
            ExtractInstances(),
            AddLabelFeatures(vocab),
            AddBoxFeatures(),
            BuildFusionGraph(["label", "box"], validate=True),
        ]
    )
    for seed in range(10):
        g = transform(synthetic_observation(seed, size=64))
        if not bool(g.present.all()):
            break
    else:
        pytest.fail("no synthetic seed with an object missing from one view")
    node, view = (~g.present).nonzero()[0].tolist()
    assert g.label[node] == 3 and g.x[node, 3] == 1.0  # the cube one-hot survives
    start = 4 + view * 11
    assert torch.equal(g.x[node, start : start + 11], torch.zeros(11))
    assert g.x[node, 4 + (1 - view) * 11] == 1.0  # seen by the other view
    assert g.names == sorted(g.names, key=lambda n: synthetic_names().index(n))


def synthetic_names() -> list[str]:
    return [b.name for b in synthetic_scene(0)]


def test_fusion_keeps_nodes_when_a_view_sees_nothing():
    obs = observation(
        {"a": frame(seg_main()), "c": frame(np.zeros((H, W), np.int32))}, relevant=("bowl",)
    )
    g = BuildFusionGraph(["label", "box", "crop"], validate=True)(features(obs, crop=True))
    assert g.names == ["cube", "bowl"]
    assert g.present.tolist() == [[True, False], [True, False]]
    block = 1 + 10 + 7
    assert torch.equal(g.x[:, 5 + block :], torch.zeros(2, block))
    assert g.k.tolist() == [1] and g.relevant.tolist() == [False, True]


def test_no_node_at_all_raises():
    empty = observation({"a": frame(np.zeros((H, W), np.int32))})
    with pytest.raises(ObservationError, match="no instance is visible in any of the cameras"):
        ExtractInstances()(empty)
    views = {
        "a": Data(
            mask=torch.zeros(0, H, W, dtype=torch.bool),
            instance=torch.zeros(0, dtype=torch.long),
            names=[],
            relevant=torch.zeros(0, dtype=torch.bool),
            x_box=torch.zeros(0, 10),
            box_centre=torch.zeros(0, 2),
        )
    }
    with pytest.raises(ValueError, match=r"no object is visible in any of the cameras \['a'\]"):
        BuildFusionGraph(["box"])(views)


# --- non-mutation ---------------------------------------------------------------------------


def obs_snapshot(obs: Observation) -> dict:
    return {
        cam: {k: np.array(getattr(f, k), copy=True) for k in vars(f)}
        for cam, f in obs.cameras.items()
    }


def test_transforms_do_not_mutate_their_input():
    obs = two_view_obs()
    before_obs = obs_snapshot(obs)
    views = extract(obs)
    steps = [
        AddLabelFeatures(VOCAB),
        AddBoxFeatures(),
        AddCropFeatures(crop_encoder(), crop_size=16),
        AddPointFeatures(point_encoder(), num_points=8),
    ]
    for step in steps:
        snap = snapshot(views)
        out = step(views)
        assert_same(views, snap)
        assert out is not views
        for cam in views:
            assert out[cam] is not views[cam]
            assert set(views[cam].keys()) < set(out[cam].keys())
        views = out
    snap = snapshot(views)
    split = BuildSplitViewGraphs(["label", "box", "crop", "points"])(views)
    fused = BuildFusionGraph(["label", "box", "crop", "points"])(views)
    assert_same(views, snap)
    assert all(split[cam] is not views[cam] for cam in views) and fused is not views
    for cam, obs_frame in before_obs.items():
        for key, value in obs_frame.items():
            np.testing.assert_array_equal(getattr(obs.cameras[cam], key), value)


def test_compose_does_not_mutate_its_input():
    obs = two_view_obs()
    before_obs = obs_snapshot(obs)
    views = extract(obs)
    snap = snapshot(views)
    chain = Compose(
        [
            AddLabelFeatures(VOCAB),
            AddBoxFeatures(),
            AddCropFeatures(crop_encoder(), crop_size=16),
            AddPointFeatures(point_encoder(), num_points=8),
            BuildSplitViewGraphs(["label", "box", "crop", "points"], validate=True),
        ]
    )
    graphs = chain(views)
    assert_same(views, snap)
    assert all(graphs[cam] is not views[cam] for cam in views)
    full = scene_graph_transform(["label", "box"], VOCAB, views="fusion", min_pixels=1, opening=0)
    full(obs)
    for cam, obs_frame in before_obs.items():
        for key, value in obs_frame.items():
            np.testing.assert_array_equal(getattr(obs.cameras[cam], key), value)


def test_graphs_are_independent_of_the_views():
    views = features(main_obs())
    g = BuildSplitViewGraphs(["label", "box"])(views)["a"]
    g.names.append("extra")
    g.x.add_(1.0)
    assert views["a"].names == ["cube", "bowl"]
    torch.testing.assert_close(views["a"].x_box, torch.tensor([BOX_CUBE, BOX_BOWL]))


# --- determinism ----------------------------------------------------------------------------


@pytest.mark.parametrize("views", ["split", "fusion"])
def test_same_observation_same_graphs(views):
    obs = synthetic_observation(seed=4, size=64)
    vocab = LabelVocabulary(
        ["table", "robot", "gripper", "cube"], aliases={f"cube_{j}": "cube" for j in range(4)}
    )
    mods = ["label", "box", "crop", "points"]
    make = lambda: scene_graph_transform(  # noqa: E731
        mods, vocab, crop_encoder(64, 6), point_encoder(32, 5), views=views, num_points=32
    )
    a, b = make()(obs), make()(obs)
    graphs_a = a if views == "split" else {"fused": a}
    graphs_b = b if views == "split" else {"fused": b}
    assert graphs_a.keys() == graphs_b.keys()
    for key, ga in graphs_a.items():
        validate_scene_graph(ga)
        assert_graphs_equal(ga, graphs_b[key])
        want = node_feature_dim(mods, 4, 6, 5, num_views=2, fusion=views == "fusion")
        assert ga.x.shape[1] == want
        assert ga.edge_attr.shape[1] == edge_feature_dim(mods, 2, fusion=views == "fusion")
    if views == "fusion":
        batch = Batch.from_data_list([a, b])
        assert batch.num_graphs == 2 and batch.k.shape == (2,)


def test_point_sampling_is_seeded():
    views = extract(main_obs())
    enc = point_encoder(8)
    x0 = AddPointFeatures(enc, num_points=8, seed=0)(views)["a"].x_points
    x0_again = AddPointFeatures(enc, num_points=8, seed=0)(views)["a"].x_points
    x1 = AddPointFeatures(enc, num_points=8, seed=1)(views)["a"].x_points
    assert torch.equal(x0, x0_again)
    assert not torch.equal(x0, x1)


# --- errors ---------------------------------------------------------------------------------


def test_unknown_camera():
    with pytest.raises(ObservationError, match=r"cameras \['nope'\] are not in the observation"):
        ExtractInstances(["a", "nope"])(main_obs())


def test_label_modality_needs_vocabulary():
    with pytest.raises(ValueError, match="'label' modality needs a `vocabulary`"):
        scene_graph_transform(["label", "box"])


def test_crop_modality_needs_encoder():
    with pytest.raises(ValueError, match="'crop' modality needs a `crop_encoder`"):
        scene_graph_transform(["box", "crop"])


def test_points_modality_needs_encoder():
    with pytest.raises(ValueError, match="'points' modality needs a `point_encoder`"):
        scene_graph_transform(["points"])


@pytest.mark.parametrize("mods", [["colour"], ["box", "depth"], []])
def test_unknown_modality(mods):
    with pytest.raises(ValueError, match="`modalities` must be a non-empty subset"):
        scene_graph_transform(mods)
    for builder in (BuildSplitViewGraphs, BuildFusionGraph):
        with pytest.raises(ValueError, match="`modalities` must be a non-empty subset"):
            builder(mods)
    with pytest.raises(ValueError, match="`modalities`"):
        node_feature_dim(mods)


def test_unknown_views_layout():
    with pytest.raises(ValueError, match="`views` must be 'split' or 'fusion', got 'both'"):
        scene_graph_transform(["box"], views="both")


@pytest.mark.parametrize(
    "transform",
    [AddLabelFeatures(VOCAB), AddBoxFeatures(), AddPointFeatures()],
    ids=["label", "box", "points"],
)
def test_feature_transform_needs_the_per_view_dict(transform):
    name = type(transform).__name__
    with pytest.raises(TypeError, match=f"{name} expects the per-view dict"):
        transform(main_obs())
    with pytest.raises(TypeError, match=f"{name} expects the per-view dict"):
        transform(extract(main_obs())["a"])
    with pytest.raises(TypeError, match=f"{name} expects the per-view dict"):
        transform({"a": {"mask": torch.zeros(1, 2, 2)}})


def test_feature_transform_missing_fields():
    with pytest.raises(ValueError, match=r"AddCropFeatures: view 'a' lacks \['rgb'\]"):
        AddCropFeatures(crop_encoder())({"a": Data(mask=torch.zeros(1, 2, 2, dtype=torch.bool))})


@pytest.mark.parametrize("builder", [BuildSplitViewGraphs, BuildFusionGraph])
def test_builder_missing_a_modality_transform(builder):
    views = Compose([ExtractInstances(min_pixels=1, opening=0), AddBoxFeatures()])(main_obs())
    with pytest.raises(ValueError, match=r"view 'a' has no `x_label`: add the 'label' feature"):
        builder(["label", "box"])(views)
    with pytest.raises(ValueError, match="no `x_crop`"):
        builder(["box", "crop"])(views)


def test_extract_crops_many_equals_one_image_at_a_time() -> None:
    obs = synthetic_observation(seed=4, num_objects=5, size=64)
    views = list(ExtractInstances(min_pixels=4)(obs).values())
    rgbs, masks = [v.rgb for v in views], [v.mask for v in views]
    many = extract_crops_many(rgbs, masks, 32, 2, [v.box for v in views])
    assert [len(m) for m in many] == [len(m) for m in masks]
    for got, v in zip(many, views):
        torch.testing.assert_close(got, extract_crops(v.rgb, v.mask, 32, 2), rtol=0, atol=1e-6)
    # an image with no mask in the middle keeps its place
    empty = torch.zeros(0, 64, 64, dtype=torch.bool)
    out = extract_crops_many([rgbs[0], rgbs[1], rgbs[0]], [masks[0], empty, masks[0]], 32, 2)
    assert out[1].shape == (0, 3, 32, 32)
    torch.testing.assert_close(out[2], out[0])
    assert extract_crops_many([], []) == []
    with pytest.raises(ValueError, match="one mask stack"):
        extract_crops_many(rgbs, masks[:1])
    with pytest.raises(ValueError, match="image 1"):
        extract_crops_many([rgbs[0], rgbs[1][:32]], masks)
    with pytest.raises(ValueError, match="masks 0"):
        extract_crops_many(rgbs[:1], [masks[0][:, :32]])
