"""Tests for sir_pyg.data.transforms.predicted_instances: nodes from a segmenter's masks.

The glue is checked exactly with a stub segmenter that "predicts" the ground truth (the
observation's own segmentation, looked up by the RGB image): the nodes must then equal
:class:`ExtractInstances`' field by field, and so must the graphs of the whole chain.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch
from torch import Tensor
from torch_geometric.transforms import Compose

from sir_pyg import constants as c
from sir_pyg.data.observation import Observation, ObservationError
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms import (
    AddBoxFeatures,
    AddCropFeatures,
    AddLabelFeatures,
    AddPointFeatures,
    BuildFusionGraph,
    BuildSplitViewGraphs,
    ExtractInstances,
    LabelVocabulary,
    apply_many,
    scene_graph_transform,
)
from sir_pyg.data.transforms.predicted_instances import (
    CONFIDENCE,
    MATCHED_INSTANCE,
    MATCHED_RELEVANT,
    PredictedInstances,
    match_instances,
)
from sir_pyg.encoders import PointNetEncoder, ResNet8
from sir_pyg.encoders.instance_segmenter import InstanceSegmenter, Segmentation

#: The names of synthetic_observation(num_objects=4), in instance-id order.
NAMES = ("table", "robot", "gripper", "cube_0", "cube_1", "cube_2", "cube_3")


# One torch thread for these small networks (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


class TruthStub:
    """A segmenter whose prediction is the ground truth: the label image of each RGB image
    (looked up by its bytes) with probability ``confidence`` on the label."""

    def __init__(
        self,
        observations: list[Observation],
        labels: tuple[str, ...] = NAMES,
        confidence: dict[str, float] | None = None,
    ) -> None:
        self.labels = labels
        self.confidence = confidence or {}
        self.calls = 0
        self.truth: dict[bytes, np.ndarray] = {}
        index = {n: i + 1 for i, n in enumerate(labels)}
        for obs in observations:
            lut = np.zeros(max(obs.id_to_name) + 1, dtype=np.int64)
            for key, name in obs.id_to_name.items():
                lut[key] = index[name]
            for frame in obs.cameras.values():
                assert frame.segmentation is not None
                self.truth[frame.rgb.tobytes()] = lut[frame.segmentation]

    def segment(self, rgb: Tensor, depth: Tensor | None = None) -> Segmentation:
        self.calls += 1
        assert rgb.dtype == torch.uint8 and rgb.dim() == 4
        assert depth is not None and depth.shape == rgb.shape[:3]
        label = torch.stack(
            [torch.from_numpy(self.truth[im.numpy().tobytes()]) for im in rgb]
        ).long()
        k = len(self.labels) + 1
        probability = torch.nn.functional.one_hot(label, k).permute(0, 3, 1, 2).float()
        for name, p in self.confidence.items():
            cls = self.labels.index(name) + 1
            where = label == cls
            probability[:, cls][where] = p
            probability[:, 0][where] = 1 - p
        return Segmentation(label=label, probability=probability)


def without_segmentation(obs: Observation) -> Observation:
    frames = {cam: dataclasses.replace(f, segmentation=None) for cam, f in obs.cameras.items()}
    return dataclasses.replace(obs, cameras=frames)


def assert_views_equal(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for cam in a:
        va, vb = a[cam], b[cam]
        shared = set(vb)  # ExtractInstances' fields
        assert shared <= set(va), cam
        for key in shared:
            x, y = va[key], vb[key]
            if isinstance(y, Tensor):
                assert x.dtype == y.dtype and x.shape == y.shape, (cam, key)
                assert torch.equal(x, y), (cam, key)
            else:
                assert x == y, (cam, key)


@pytest.mark.parametrize(("seed", "opening", "min_pixels"), [(0, 3, 10), (1, 0, 1), (2, 5, 30)])
def test_equals_extract_instances_with_a_ground_truth_stub(seed, opening, min_pixels):
    obs = synthetic_observation(seed=seed, num_objects=4, size=64)
    truth = ExtractInstances(min_pixels=min_pixels, opening=opening)(obs)
    pred = PredictedInstances(TruthStub([obs]), min_pixels=min_pixels, opening=opening)(obs)
    assert_views_equal(pred, truth)
    for cam, view in pred.items():
        assert torch.equal(view[CONFIDENCE], torch.ones(view.num_nodes))
        # the ground truth is there: each node matches its own instance
        assert torch.equal(view[MATCHED_INSTANCE], truth[cam].instance)
        assert torch.equal(view[MATCHED_RELEVANT], truth[cam].relevant)


def test_largest_component_rule_equals_ground_truth_for_connected_masks():
    obs = synthetic_observation(seed=3, num_objects=3, size=64)
    truth = ExtractInstances()(obs)
    pred = PredictedInstances(TruthStub([obs]), components="largest")(obs)
    import cv2

    for cam, view in truth.items():
        connected = [cv2.connectedComponents(m.numpy().astype(np.uint8))[0] == 2 for m in view.mask]
        keep = torch.tensor(connected)
        assert torch.equal(pred[cam].mask[keep], view.mask[keep])
        assert torch.equal(pred[cam].box[keep], view.box[keep])


def test_labels_in_another_order_give_label_ids_and_the_same_nodes():
    obs = synthetic_observation(seed=0, num_objects=4, size=64)
    labels = tuple(reversed(NAMES))
    truth = ExtractInstances()(obs)
    pred = PredictedInstances(TruthStub([obs], labels))(obs)
    for cam in truth:
        names = truth[cam][c.NAMES]
        # nodes in label order: reversed instance order here
        assert pred[cam][c.NAMES] == sorted(names, key=labels.index)
        assert pred[cam].instance.tolist() == sorted(labels.index(n) + 1 for n in names)
        order = [names.index(n) for n in pred[cam][c.NAMES]]
        assert torch.equal(pred[cam].mask, truth[cam].mask[order])
        assert torch.equal(pred[cam][MATCHED_INSTANCE], truth[cam].instance[order])


def test_the_whole_chain_gives_the_ground_truth_graphs_in_both_layouts():
    samples = [synthetic_observation(seed=s, num_objects=3, size=48) for s in range(3)]
    stub = TruthStub(samples, labels=NAMES[:6])
    vocab = LabelVocabulary(NAMES)
    for views, builder in (("split", BuildSplitViewGraphs), ("fusion", BuildFusionGraph)):
        reference = scene_graph_transform(["label", "box"], vocabulary=vocab, views=views)
        chain = Compose(
            [
                PredictedInstances(stub),
                AddLabelFeatures(vocab),
                AddBoxFeatures(),
                builder(["label", "box"], validate=True),
            ]
        )
        for got, want in zip(apply_many(chain, samples), [reference(s) for s in samples]):
            pairs = zip(got.values(), want.values()) if views == "split" else [(got, want)]
            for g, w in pairs:
                assert set(g.keys()) == set(w.keys())
                for key in w.keys():  # noqa: SIM118 (Data iterates over pairs)
                    if isinstance(w[key], Tensor):
                        assert torch.equal(g[key], w[key]), (views, key)
                    else:
                        assert g[key] == w[key], (views, key)


def test_forward_many_equals_forward_and_batches_the_network():
    samples = [synthetic_observation(seed=s, num_objects=3, size=48) for s in range(5)]
    stub = TruthStub(samples, labels=NAMES[:6])
    transform = PredictedInstances(stub, batch_size=4)
    many = transform.forward_many(samples)
    assert stub.calls == 3  # 10 views in batches of 4
    for got, obs in zip(many, samples):
        assert_views_equal(got, transform(obs))


def test_an_observation_without_segmentation_is_valid_input():
    obs = synthetic_observation(seed=0, num_objects=4, size=64)
    bare = without_segmentation(obs)
    with pytest.raises(ObservationError, match=r"segmentation.*missing"):
        ExtractInstances()(bare)
    pred = PredictedInstances(TruthStub([obs]))(bare)
    truth = ExtractInstances()(obs)
    assert_views_equal(pred, truth)
    for view in pred.values():
        # no ground truth to match: the metric fields are absent
        assert MATCHED_INSTANCE not in view and MATCHED_RELEVANT not in view


def test_the_input_is_not_mutated():
    obs = synthetic_observation(seed=0, num_objects=4, size=48)
    before = copy.deepcopy(obs)
    PredictedInstances(TruthStub([obs], NAMES)).forward_many([obs, obs])
    for cam, frame in obs.cameras.items():
        for field in ("rgb", "depth", "segmentation", "intrinsics", "extrinsics"):
            np.testing.assert_array_equal(
                getattr(frame, field), getattr(before.cameras[cam], field)
            )
    assert obs.id_to_name == before.id_to_name and obs.relevant == before.relevant


def test_low_confidence_nodes_are_dropped():
    obs = synthetic_observation(seed=0, num_objects=4, size=64)
    stub = TruthStub([obs], confidence={"cube_1": 0.4, "robot": 0.6})
    kept = PredictedInstances(stub, min_confidence=0.3)(obs)
    cut = PredictedInstances(stub, min_confidence=0.5)(obs)
    for cam in kept:
        names = kept[cam][c.NAMES]
        conf = dict(zip(names, kept[cam][CONFIDENCE].tolist()))
        assert conf.get("cube_1", 0.4) == pytest.approx(0.4)
        assert conf.get("robot", 0.6) == pytest.approx(0.6)
        assert cut[cam][c.NAMES] == [n for n in names if n != "cube_1"]


def test_small_masks_are_dropped():
    obs = synthetic_observation(seed=0, num_objects=4, size=64)
    truth = ExtractInstances(min_pixels=1, opening=0)(obs)
    sizes = {n: int(m.sum()) for n, m in zip(truth["left"][c.NAMES], truth["left"].mask)}
    cut = sorted(sizes.values())[2]
    view = PredictedInstances(TruthStub([obs]), min_pixels=cut, opening=0)(obs)["left"]
    assert view[c.NAMES] == [n for n in truth["left"][c.NAMES] if sizes[n] >= cut]


class NothingStub:
    labels = NAMES

    def segment(self, rgb: Tensor, depth: Tensor | None = None) -> Segmentation:
        b, h, w, _ = rgb.shape
        probability = torch.zeros(b, len(NAMES) + 1, h, w)
        probability[:, 0] = 1
        return Segmentation(label=torch.zeros(b, h, w, dtype=torch.long), probability=probability)


def test_a_frame_with_nothing_detected_gives_empty_views_and_clear_builder_errors():
    obs = synthetic_observation(seed=0, num_objects=2, size=48)
    views = PredictedInstances(NothingStub())(obs)
    assert list(views) == ["left", "right"]
    for view in views.values():
        assert view.num_nodes == 0 and view.mask.shape == (0, 48, 48)
        assert view.box.shape == (0, 4) and view[CONFIDENCE].shape == (0,)
        assert view[MATCHED_INSTANCE].shape == (0,)
    featured = AddBoxFeatures()(AddLabelFeatures(LabelVocabulary(NAMES))(views))
    featured = AddCropFeatures(ResNet8(embedding_dim=8).eval())(featured)
    featured = AddPointFeatures(PointNetEncoder(embedding_dim=4).eval(), 16)(featured)
    for view in featured.values():  # every modality passes an empty view through
        assert view.x_label.shape == (0, len(NAMES)) and view.x_box.shape[0] == 0
        assert view.x_crop.shape == (0, 8) and view.x_points.shape == (0, 4)
    with pytest.raises(ValueError, match="camera 'left' sees no object"):
        BuildSplitViewGraphs(["label", "box"])(featured)
    with pytest.raises(ValueError, match="no object is visible in any of the cameras"):
        BuildFusionGraph(["label", "box"])(featured)


def test_one_empty_view_still_builds_a_fusion_graph():
    obs = synthetic_observation(seed=0, num_objects=2, size=48)
    stub = TruthStub([obs], NAMES[:5])
    blank = NothingStub()

    class LeftOnly:
        labels = NAMES[:5]

        def segment(self, rgb: Tensor, depth: Tensor | None = None) -> Segmentation:
            seg = stub.segment(rgb, depth)
            right = obs.cameras["right"].rgb.tobytes()
            is_right = torch.tensor([im.numpy().tobytes() == right for im in rgb])
            label = torch.where(is_right.view(-1, 1, 1), 0, seg.label)
            probability = seg.probability.clone()
            probability[is_right] = blank.segment(rgb[is_right]).probability[:, :6]
            return Segmentation(label=label, probability=probability)

    views = PredictedInstances(LeftOnly())(obs)
    assert views["right"].num_nodes == 0 and views["left"].num_nodes > 0
    graph = BuildFusionGraph(["box"], validate=True)(AddBoxFeatures()(views))
    assert graph.num_nodes == views["left"].num_nodes


def test_the_expected_label_set_is_enforced():
    stub = TruthStub([], labels=("a", "b"))
    PredictedInstances(stub, labels=["b", "a"])  # order free
    with pytest.raises(ValueError, match=r"\['a', 'b'\].*expected vocabulary is \['a', 'c'\]"):
        PredictedInstances(stub, labels=["a", "c"])


def test_a_real_segmenter_runs_end_to_end():
    torch.manual_seed(0)
    segmenter = InstanceSegmenter(NAMES, image_size=(48, 48)).eval()
    obs = without_segmentation(synthetic_observation(seed=0, num_objects=4, size=48))
    views = PredictedInstances(segmenter, min_confidence=0.0, min_pixels=1, opening=0)(obs)
    total = sum(v.num_nodes for v in views.values())
    assert total >= 1  # an untrained network still labels every pixel with something
    for view in views.values():
        assert set(view[c.NAMES]) <= set(NAMES)
        assert ((view[CONFIDENCE] > 0) & (view[CONFIDENCE] <= 1)).all()
    with pytest.raises(ValueError, match="trained on 48×48"):
        PredictedInstances(segmenter)(synthetic_observation(seed=0, size=64))


def test_validation_and_bad_arguments():
    obs = synthetic_observation(seed=0, num_objects=2, size=48)
    stub = TruthStub([obs], NAMES[:5])
    with pytest.raises(ObservationError, match=r"cameras \['front'\] are not in"):
        PredictedInstances(stub, cameras=["front"])(obs)
    bad = dataclasses.replace(
        obs,
        cameras={
            "left": dataclasses.replace(obs.cameras["left"], depth=None),  # type: ignore[arg-type]
        },
    )
    with pytest.raises(ObservationError, match=r"camera 'left'.*`depth`"):
        PredictedInstances(stub)(bad)
    for kwargs, message in (
        ({"min_pixels": 0}, "min_pixels"),
        ({"opening": -1}, "opening"),
        ({"min_confidence": 1.5}, "min_confidence"),
        ({"components": "biggest"}, "components"),
        ({"match_iou": 0.0}, "match_iou"),
        ({"batch_size": 0}, "batch_size"),
    ):
        with pytest.raises(ValueError, match=message):
            PredictedInstances(stub, **kwargs)
    assert "PredictedInstances(segmenter='TruthStub'" in repr(PredictedInstances(stub))


def test_match_instances_by_iou_one_to_one():
    truth = torch.zeros(3, 4, 4, dtype=torch.bool)
    truth[0, :2, :2] = True  # 4 px
    truth[1, 2:, 2:] = True  # 4 px
    truth[2, 0, 3] = True  # 1 px
    pred = torch.zeros(4, 4, 4, dtype=torch.bool)
    pred[0, :2, :3] = True  # IoU 4/6 with truth 0
    pred[1, :2, :2] = True  # IoU 1 with truth 0: takes it first
    pred[2, 2:, 2:] = True
    pred[2, 2, 1] = True  # IoU 4/5 with truth 1
    pred[3, 3, 0] = True  # nothing
    assert match_instances(pred, truth).tolist() == [-1, 0, 1, -1]
    assert match_instances(pred, truth, min_iou=0.9).tolist() == [-1, 0, -1, -1]
    assert match_instances(pred[:0], truth).tolist() == []
    assert match_instances(pred, truth[:0]).tolist() == [-1] * 4
