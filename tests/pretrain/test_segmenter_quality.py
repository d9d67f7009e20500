"""Tests for sir_pyg.pretrain.segmenter_quality against values computed by hand."""

from __future__ import annotations

import math

import pytest
import torch

from sir_pyg.pretrain.segmenter_quality import SegmentationQuality, average_precision


def view(names, pixels, boxes, confidence=None, size=(4, 4)):
    masks = torch.zeros(len(names), *size, dtype=torch.bool)
    for i, cells in enumerate(pixels):
        for r, c in cells:
            masks[i, r, c] = True
    out = {"names": list(names), "mask": masks, "box": torch.tensor(boxes).reshape(-1, 4)}
    if confidence is not None:
        out["confidence"] = torch.tensor(confidence)
    return out


def test_average_precision_by_hand():
    # ranks TP, FP, TP, FP of 3 objects: precision 1, 1/2, 2/3, 1/2 at recall 1/3, 1/3,
    # 2/3, 2/3 -> envelope 1 up to 1/3, 2/3 up to 2/3: AP = 1/3 + 1/3 · 2/3 = 5/9
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6])
    hits = torch.tensor([True, False, True, False])
    assert average_precision(scores, hits, 3) == pytest.approx(5 / 9)
    # the order comes from the scores, not the input order
    perm = torch.tensor([3, 1, 0, 2])
    assert average_precision(scores[perm], hits[perm], 3) == pytest.approx(5 / 9)
    assert average_precision(torch.tensor([0.5]), torch.tensor([True]), 1) == 1.0
    assert average_precision(torch.zeros(0), torch.zeros(0, dtype=torch.bool), 2) == 0.0
    assert math.isnan(average_precision(torch.tensor([0.5]), torch.tensor([False]), 0))


def test_quality_by_hand():
    q = SegmentationQuality()
    # frame 1, camera a: cube 4 px (box IoU 4/6 with a 6 px prediction: a hit), ball missed,
    # a false robot
    q.update(
        {
            "a": view(
                ["cube", "robot"],
                [[(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)], [(3, 0)]],
                [[0, 0, 3, 2], [0, 3, 1, 4]],
                [0.9, 0.8],
            ),
            "b": view(["cube"], [[(0, 0), (0, 1)]], [[0, 0, 2, 1]], [0.5]),
        },
        {
            "a": view(
                ["cube", "ball"],
                [[(0, 0), (0, 1), (1, 0), (1, 1)], [(3, 2), (3, 3)]],
                [[0, 0, 2, 2], [2, 3, 4, 4]],
            ),
            # box IoU exactly 0.5: a hit
            "b": view(["cube"], [[(0, 0)]], [[0, 0, 1, 1]]),
        },
    )
    # frame 2: camera a predicts the cube in the wrong place (box IoU 0), camera b is empty
    q.update(
        {
            "a": view(["cube"], [[(2, 2), (2, 3), (3, 2), (3, 3)]], [[2, 2, 4, 4]], [0.95]),
            "b": view([], [], []),
        },
        {
            "a": view(["cube"], [[(0, 0), (0, 1), (1, 0), (1, 1)]], [[0, 0, 2, 2]]),
            "b": view([], [], []),
        },
    )
    got = q.compute()
    # cube: intersections 4 + 1 + 0 over unions 6 + 2 + 8
    assert got["mask_iou"] == pytest.approx({"ball": 0.0, "cube": 5 / 16, "robot": 0.0})
    assert got["mean_mask_iou"] == pytest.approx(5 / 48)
    # cube ranked FP (0.95), TP (0.9), TP (0.5) of 3: AP = 1/3 · 2/3 + 1/3 · 2/3 = 4/9;
    # ball never predicted: 0; robot has no ground truth: no AP
    assert got["box_ap"] == pytest.approx({"ball": 0.0, "cube": 4 / 9})
    assert got["mean_box_ap"] == pytest.approx(2 / 9)
    assert got["node_set_accuracy"] == 3 / 4 and got["frame_node_set_accuracy"] == 1 / 2
    assert got["views"] == 4 and got["frames"] == 2
    assert "2 frames" in repr(q)
    q.reset()
    assert q.compute()["frames"] == 0


def test_a_stricter_threshold_and_missing_confidences():
    q = SegmentationQuality(iou_threshold=0.75)
    truth = {"a": view(["cube"], [[(0, 0), (0, 1), (1, 0), (1, 1)]], [[0, 0, 2, 2]])}
    pred = {"a": view(["cube"], [[(0, 0), (0, 1), (1, 0)]], [[0, 0, 2, 2]])}  # box IoU 1
    pred_off = {"a": view(["cube"], [[(0, 0), (0, 1), (0, 2)]], [[0, 0, 3, 1]])}  # IoU 0.4
    q.update(pred, truth)
    q.update(pred_off, truth)
    got = q.compute()
    # equal confidences (1): the input order ranks them, TP then FP, of 2 objects
    assert got["box_ap"]["cube"] == pytest.approx(0.5)
    assert got["mask_iou"]["cube"] == pytest.approx((3 + 2) / (4 + 5))


def test_bad_input():
    with pytest.raises(ValueError, match="iou_threshold"):
        SegmentationQuality(0.0)
    q = SegmentationQuality()
    one = {"a": view(["cube"], [[(0, 0)]], [[0, 0, 1, 1]])}
    with pytest.raises(ValueError, match=r"`predicted` has the cameras \['a'\], `truth` \[\]"):
        q.update(one, {})
    bad = {"a": {**one["a"], "names": ["cube", "ball"]}}
    with pytest.raises(ValueError, match="camera 'a': `mask` and `names` differ"):
        q.update(bad, one)
    big = {"a": view(["cube"], [[(0, 0)]], [[0, 0, 1, 1]], size=(5, 5))}
    with pytest.raises(ValueError, match=r"predicted masks are \[5, 5\]"):
        q.update(big, one)
