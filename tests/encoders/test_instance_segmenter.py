"""Tests for sir_pyg.encoders.instance_segmenter: the network's inputs and outputs, the
instance glue (label masks, components, confidences, boxes) on hand-made label images,
and the checkpoint round trip with its label-set refusal."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from sir_pyg.encoders import ResNet8, save_encoder
from sir_pyg.encoders.checkpoint import read_checkpoint
from sir_pyg.encoders.instance_segmenter import (
    InstanceSegmenter,
    label_masks,
    largest_components,
    load_segmenter,
    mask_boxes,
    save_segmenter,
    select_instances,
)

LABELS = ("robot", "gripper", "table", "red_cube")


# One torch thread for these small networks (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def images(b: int = 2, h: int = 32, w: int = 48) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (b, h, w, 3), dtype=torch.uint8, generator=gen)
    depth = torch.rand(b, h, w, generator=gen) * 2 + 0.3
    return rgb, depth


@pytest.mark.parametrize("arch", ["lraspp_mobilenet_v3_small", "lraspp_mobilenet_v3_large"])
def test_shapes_of_both_backbones(arch):
    net = InstanceSegmenter(LABELS, arch=arch)
    rgb, depth = images()
    x = net.inputs(rgb, depth)
    assert x.shape == (2, 4, 32, 48) and x.dtype == torch.float32
    assert net(x).shape == (2, 5, 32, 48)
    seg = net.segment(rgb, depth)
    assert seg.label.shape == (2, 32, 48) and seg.label.dtype == torch.long
    assert seg.probability.shape == (2, 5, 32, 48)
    torch.testing.assert_close(seg.probability.sum(1), torch.ones(2, 32, 48))
    assert torch.equal(seg.label, seg.probability.argmax(1))


def test_input_scaling_and_invalid_depth():
    net = InstanceSegmenter(LABELS, max_depth=2.0)
    rgb = torch.tensor([[[[0, 255, 51]]]], dtype=torch.uint8).expand(1, 16, 16, 3)
    depth = torch.full((1, 16, 16), 1.0)
    depth[0, 0, 0] = float("nan")
    depth[0, 0, 1] = -1.0
    depth[0, 0, 2] = 5.0  # clipped to max_depth
    x = net.inputs(rgb, depth)
    torch.testing.assert_close(x[0, :3, 5, 5], torch.tensor([-2.0, 2.0, -1.2]))
    assert x[0, 3, 5, 5] == 0.0  # 1 m of 2: (0.5 - 0.5) / 0.25
    assert x[0, 3, 0, 0] == x[0, 3, 0, 1] == -2.0  # invalid depth reads as 0
    assert x[0, 3, 0, 2] == 2.0
    # one image without the batch dimension
    torch.testing.assert_close(net.inputs(rgb[0], depth[0]), x)


def test_rgb_only():
    net = InstanceSegmenter(LABELS, use_depth=False)
    rgb, _ = images()
    assert net.inputs(rgb).shape == (2, 3, 32, 48)
    assert net.segment(rgb).label.shape == (2, 32, 48)


def test_bad_inputs_name_the_input():
    net = InstanceSegmenter(LABELS, image_size=(32, 48))
    rgb, depth = images()
    with pytest.raises(ValueError, match=r"`depth` is missing"):
        net.inputs(rgb)
    with pytest.raises(ValueError, match=r"`depth` must be \[B, H, W\] = \[2, 32, 48\]"):
        net.inputs(rgb, depth[:, :16])
    with pytest.raises(ValueError, match=r"`depth` must be float"):
        net.inputs(rgb, depth.long())
    with pytest.raises(ValueError, match=r"`rgb` must be \[B, H, W, 3\]"):
        net.inputs(rgb[..., :2], depth)
    with pytest.raises(ValueError, match=r"`rgb` must be uint8"):
        net.inputs(rgb.float(), depth)
    with pytest.raises(ValueError, match=r"`rgb` images are 32×32 but .* trained on 32×48"):
        net.inputs(rgb[:, :, :32], depth[:, :, :32])
    with pytest.raises(ValueError, match=r"at least 16×16"):
        InstanceSegmenter(LABELS).inputs(rgb[:, :8, :8], depth[:, :8, :8])
    with pytest.raises(ValueError, match=r"`x` must be \[B, 4, H, W\]"):
        net(torch.zeros(1, 3, 32, 48))


def test_bad_arguments():
    for kwargs, message in (
        ({"labels": []}, "labels"),
        ({"labels": "robot"}, "labels"),
        ({"labels": ["a", "a"]}, "duplicates"),
        ({"labels": ["a", ""]}, "non-empty"),
        ({"labels": LABELS, "arch": "unet"}, "arch"),
        ({"labels": LABELS, "stem_stride": 3}, "stem_stride"),
        ({"labels": LABELS, "max_depth": 0}, "max_depth"),
        ({"labels": LABELS, "use_depth": 1}, "use_depth"),
        ({"labels": LABELS, "image_size": (8, 8)}, "image_size"),
    ):
        with pytest.raises(ValueError, match=message):
            InstanceSegmenter(**kwargs)


def test_label_masks_and_boxes_by_hand():
    label = torch.tensor(
        [
            [0, 2, 2, 0, 0],
            [0, 2, 2, 0, 4],
            [0, 0, 0, 0, 4],
        ]
    )
    ids, masks = label_masks(label, num_classes=5)
    assert ids.tolist() == [2, 4]
    assert masks[0].sum() == 4 and masks[1].sum() == 2
    assert mask_boxes(masks).tolist() == [[1, 0, 3, 2], [4, 1, 5, 3]]
    assert mask_boxes(masks[:0]).shape == (0, 4)
    empty_ids, empty = label_masks(torch.zeros(3, 5, dtype=torch.long), 5)
    assert empty_ids.numel() == 0 and empty.shape == (0, 3, 5)


def two_pieces() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Label 1: a 2×3 piece (6 px) and a 1×2 piece (2 px) far apart; label 2: 1 px."""
    label = torch.zeros(6, 8, dtype=torch.long)
    label[0:2, 0:3] = 1
    label[5, 6:8] = 1
    label[3, 4] = 2
    probability = torch.zeros(3, 6, 8)
    probability[0] = 1.0
    probability[:, label == 1] = torch.tensor([0.1, 0.9, 0.0]).view(3, 1)
    probability[1, 5, 6:8] = 0.55  # the small piece is uncertain
    probability[0, 5, 6:8] = 0.45
    probability[:, label == 2] = torch.tensor([0.4, 0.0, 0.6]).view(3, 1)
    return label, probability, label_masks(label, 3)[0]


def test_select_instances_rule_by_hand():
    label, probability, _ = two_pieces()
    ids, masks = label_masks(label, 3)
    # "all": label 1 is both pieces, confidence (6·0.9 + 2·0.55) / 8 = 0.8125
    i, m, conf = select_instances(ids, masks, probability)
    assert i.tolist() == [1, 2] and m[0].sum() == 8
    torch.testing.assert_close(conf, torch.tensor([0.8125, 0.6]))
    # "largest": the 6-pixel piece only, confidence 0.9
    i, m, conf = select_instances(ids, masks, probability, components="largest")
    assert m[0].sum() == 6 and not m[0, 5].any()
    torch.testing.assert_close(conf, torch.tensor([0.9, 0.6]))
    # min_pixels drops label 2 (1 px); min_confidence 0.85 drops label 1 under "all" only
    assert select_instances(ids, masks, probability, min_pixels=2)[0].tolist() == [1]
    assert select_instances(ids, masks, probability, min_confidence=0.7)[0].tolist() == [1]
    assert select_instances(ids, masks, probability, min_confidence=0.85)[0].tolist() == []
    largest = select_instances(ids, masks, probability, 1, "largest", 0.85)
    assert largest[0].tolist() == [1]
    with pytest.raises(ValueError, match="components"):
        select_instances(ids, masks, probability, components="some")


def test_largest_components_keeps_single_components_and_empties():
    masks = torch.zeros(3, 5, 5, dtype=torch.bool)
    masks[0, 1:3, 1:3] = True
    masks[1, 0, 0] = masks[1, 4, 4] = masks[1, 4, 3] = True
    out = largest_components(masks)
    assert torch.equal(out[0], masks[0]) and not out[2].any()
    assert out[1].sum() == 2 and out[1, 4, 4] and out[1, 4, 3]
    # 8-connected: a diagonal pair is one component
    diag = torch.zeros(1, 3, 3, dtype=torch.bool)
    diag[0, 0, 0] = diag[0, 1, 1] = True
    assert torch.equal(largest_components(diag), diag)


def test_predict_with_fixed_logits(monkeypatch: pytest.MonkeyPatch):
    net = InstanceSegmenter(("robot", "cube"))
    label, probability, _ = two_pieces()
    label = torch.nn.functional.pad(label, (0, 8, 0, 10))  # 16×16
    probability = torch.nn.functional.pad(probability, (0, 8, 0, 10))
    probability[0, 6:, :] = 1.0
    probability[0, :, 8:] = 1.0
    logits = probability.clamp_min(1e-6).log().unsqueeze(0)
    monkeypatch.setattr(net, "forward", lambda x: logits.expand(x.size(0), -1, -1, -1))
    rgb, depth = images(1, 16, 16)
    (found,) = net.predict(rgb, depth, min_pixels=1)
    assert found.names == ("robot", "cube")
    assert found.labels.tolist() == [1, 2]
    torch.testing.assert_close(found.confidence, torch.tensor([0.8125, 0.6]))
    assert found.boxes.tolist() == [[0, 0, 8, 6], [4, 3, 5, 4]]


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    net = InstanceSegmenter(LABELS, image_size=(32, 48)).eval()
    path = save_segmenter(net, tmp_path / "seg.pt", meta={"val_miou": 0.5})
    meta = read_checkpoint(path)["meta"]  # weights_only=True inside
    assert meta["config"]["labels"] == list(LABELS) and meta["val_miou"] == 0.5
    back = load_segmenter(path, labels=list(reversed(LABELS)))  # order free
    assert back.labels == LABELS and back.image_size == (32, 48) and not back.training
    assert not any(p.requires_grad for p in back.parameters())
    rgb, depth = images()
    torch.testing.assert_close(
        back.segment(rgb, depth).probability, net.segment(rgb, depth).probability
    )
    assert "InstanceSegmenter(arch='lraspp_mobilenet_v3_small', labels=4 + background" in repr(back)


def test_load_encoder_knows_the_segmenter_without_importing_its_module(tmp_path):
    path = save_segmenter(InstanceSegmenter(LABELS, image_size=(32, 48)), tmp_path / "seg.pt")
    # a fresh interpreter: only sir_pyg.encoders is imported, as a user of load_encoder would
    code = (
        "import sys; from sir_pyg.encoders import load_encoder\n"
        "assert 'sir_pyg.encoders.instance_segmenter' not in sys.modules\n"
        f"net = load_encoder({str(path)!r}, 'InstanceSegmenter')\n"
        "print(type(net).__name__, list(net.labels))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == f"InstanceSegmenter {list(LABELS)}"


def test_a_checkpoint_with_another_label_set_is_refused(tmp_path):
    path = save_segmenter(InstanceSegmenter(LABELS), tmp_path / "seg.pt")
    expected = ["robot", "gripper", "table", "blue_cube"]
    with pytest.raises(ValueError) as err:
        load_segmenter(path, labels=expected)
    text = str(err.value)
    assert str(sorted(LABELS)) in text and str(sorted(expected)) in text
    assert "not in the checkpoint: ['blue_cube']" in text and "not expected: ['red_cube']" in text


def test_other_checkpoints_are_refused(tmp_path):
    other = save_encoder(ResNet8(embedding_dim=8), tmp_path / "resnet.pt")
    with pytest.raises(ValueError, match="holds a ResNet8, expected InstanceSegmenter"):
        load_segmenter(other)
    with pytest.raises(FileNotFoundError):
        load_segmenter(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="must be an InstanceSegmenter"):
        save_segmenter(ResNet8(embedding_dim=8), tmp_path / "x.pt")  # type: ignore[arg-type]
