"""How well predicted node sets (:class:`~sir_pyg.data.transforms.PredictedInstances`) match
the ground-truth ones (:class:`~sir_pyg.data.transforms.ExtractInstances`): mask IoU per
label, box AP at IoU 0.5 per label and their means, and the share of views and frames whose
predicted labels are exactly the ground truth's."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor
from torchvision.ops import box_iou

__all__ = ["SegmentationQuality", "average_precision"]


def average_precision(scores: Tensor, true_positive: Tensor, num_truth: int) -> float:
    """Area under the all-point interpolated precision-recall curve (PASCAL VOC since
    2010): detections sorted by decreasing score (ties keep their order), precision made
    monotone from the right, summed over the recall steps.

    Args:
        scores: ``[D]`` detection scores.
        true_positive: ``[D]`` bool, whether each detection matched a ground-truth object.
        num_truth: ground-truth objects.

    Returns:
        The AP in ``[0, 1]``; ``nan`` when there is no ground-truth object.
    """
    if num_truth <= 0:
        return math.nan
    if scores.numel() == 0:
        return 0.0
    order = torch.argsort(scores, descending=True, stable=True)
    tp = true_positive[order].double()
    hits = tp.cumsum(0)
    recall = hits / num_truth
    precision = hits / torch.arange(1, tp.numel() + 1, dtype=torch.float64)
    recall = torch.cat([recall.new_zeros(1), recall, recall.new_ones(1)])
    precision = torch.cat([precision.new_zeros(1), precision, precision.new_zeros(1)])
    precision = precision.flip(0).cummax(0).values.flip(0)
    step = (recall[1:] != recall[:-1]).nonzero().view(-1)
    return float(((recall[step + 1] - recall[step]) * precision[step + 1]).sum())


@dataclass
class _Counts:
    intersection: defaultdict[str, int] = field(default_factory=lambda: defaultdict(int))
    union: defaultdict[str, int] = field(default_factory=lambda: defaultdict(int))
    scores: defaultdict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    hits: defaultdict[str, list[bool]] = field(default_factory=lambda: defaultdict(list))
    truths: defaultdict[str, int] = field(default_factory=lambda: defaultdict(int))
    views: int = 0
    views_equal: int = 0
    frames: int = 0
    frames_equal: int = 0


class SegmentationQuality:
    r"""Accumulates predicted vs ground-truth node sets frame by frame.

    A node set is what the instance transforms make per camera: a mapping with ``names``
    (labels), ``mask [N, H, W]`` bool, ``box [N, 4]`` (``x0, y0, x1, y1``, max exclusive)
    and, for predictions, ``confidence [N]`` (``1`` when absent).

    - **mask IoU per label**: intersection over union of the label's predicted and
      ground-truth pixels, each summed over all views (a label missed in a view adds its
      ground-truth pixels to the union, a false one its predicted pixels);
    - **box AP at IoU** :obj:`iou_threshold` **per label**: the label's predictions of
      all views ranked by confidence; a prediction is a true positive when its box has IoU
      >= the threshold with a not yet matched ground-truth box of the same label in its view
      (predictions of a view matched by decreasing confidence);
      :func:`average_precision` of the ranking;
    - **node-set accuracy**: the share of views whose set of predicted labels equals the
      ground truth's, and of frames where that holds in every view.

    Means are over the labels with ground truth (mask IoU: with any pixel predicted or
    true); a label never in the ground truth has no AP.

    Args:
        iou_threshold: the box IoU of a true positive. (default: ``0.5``)
    """

    def __init__(self, iou_threshold: float = 0.5) -> None:
        if not 0.0 < iou_threshold <= 1.0:
            raise ValueError(f"`iou_threshold` must be in (0, 1], got {iou_threshold}")
        self.iou_threshold = float(iou_threshold)
        self._counts = _Counts()

    def update(
        self, predicted: Mapping[str, Mapping[str, Any]], truth: Mapping[str, Mapping[str, Any]]
    ) -> None:
        """Add one frame: camera → predicted node set and camera → ground-truth node set
        (the same cameras)."""
        if set(predicted) != set(truth):
            raise ValueError(
                f"`predicted` has the cameras {sorted(predicted)}, `truth` {sorted(truth)}"
            )
        counts = self._counts
        all_equal = True
        for cam in truth:
            equal = self._update_view(predicted[cam], truth[cam], cam)
            counts.views += 1
            counts.views_equal += int(equal)
            all_equal &= equal
        counts.frames += 1
        counts.frames_equal += int(all_equal)

    def _update_view(self, pred: Mapping[str, Any], true: Mapping[str, Any], cam: str) -> bool:
        counts = self._counts
        p_names, t_names = list(pred["names"]), list(true["names"])
        p_mask, t_mask = torch.as_tensor(pred["mask"]).bool(), torch.as_tensor(true["mask"]).bool()
        if p_mask.size(0) != len(p_names) or t_mask.size(0) != len(t_names):
            raise ValueError(f"camera {cam!r}: `mask` and `names` differ in length")
        if p_mask.shape[1:] != t_mask.shape[1:] and p_mask.numel() and t_mask.numel():
            raise ValueError(
                f"camera {cam!r}: predicted masks are {list(p_mask.shape[1:])}, "
                f"ground-truth masks {list(t_mask.shape[1:])}"
            )
        conf = pred.get("confidence")
        scores = torch.ones(len(p_names)) if conf is None else torch.as_tensor(conf).float()
        for label in set(p_names) | set(t_names):
            p = _union([m for m, n in zip(p_mask, p_names) if n == label])
            t = _union([m for m, n in zip(t_mask, t_names) if n == label])
            if p is None or t is None:
                only = p if p is not None else t
                assert only is not None
                counts.union[label] += int(only.sum())
                counts.intersection[label] += 0
            else:
                counts.intersection[label] += int((p & t).sum())
                counts.union[label] += int((p | t).sum())
        p_box = torch.as_tensor(pred["box"]).reshape(-1, 4).float()
        t_box = torch.as_tensor(true["box"]).reshape(-1, 4).float()
        iou = box_iou(p_box, t_box) if len(p_names) and len(t_names) else None
        for name in t_names:
            counts.truths[name] += 1
        taken = [False] * len(t_names)
        for i in torch.argsort(scores, descending=True, stable=True).tolist():
            label = p_names[i]
            hit = False
            if iou is not None:
                best, best_j = self.iou_threshold, -1
                for j, name in enumerate(t_names):
                    if name == label and not taken[j] and float(iou[i, j]) >= best:
                        best, best_j = float(iou[i, j]), j
                if best_j >= 0:
                    taken[best_j] = hit = True
            counts.scores[label].append(float(scores[i]))
            counts.hits[label].append(hit)
        return set(p_names) == set(t_names)

    def compute(self) -> dict[str, Any]:
        """The metrics so far: ``mask_iou`` and ``box_ap`` (label → value),
        ``mean_mask_iou``, ``mean_box_ap``, ``node_set_accuracy`` (views),
        ``frame_node_set_accuracy``, ``views``, ``frames``, ``iou_threshold``."""
        counts = self._counts
        mask_iou = {
            label: counts.intersection[label] / counts.union[label]
            for label in sorted(counts.union)
            if counts.union[label] > 0
        }
        box_ap = {
            label: average_precision(
                torch.tensor(counts.scores[label]),
                torch.tensor(counts.hits[label], dtype=torch.bool),
                counts.truths[label],
            )
            for label in sorted(counts.truths)
        }
        return {
            "mask_iou": mask_iou,
            "mean_mask_iou": _mean(mask_iou.values()),
            "box_ap": box_ap,
            "mean_box_ap": _mean(box_ap.values()),
            "node_set_accuracy": counts.views_equal / counts.views if counts.views else math.nan,
            "frame_node_set_accuracy": (
                counts.frames_equal / counts.frames if counts.frames else math.nan
            ),
            "views": counts.views,
            "frames": counts.frames,
            "iou_threshold": self.iou_threshold,
        }

    def reset(self) -> None:
        self._counts = _Counts()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(iou_threshold={self.iou_threshold}, "
            f"{self._counts.frames} frames)"
        )


def _union(masks: list[Tensor]) -> Tensor | None:
    if not masks:
        return None
    out = masks[0].clone()
    for m in masks[1:]:
        out |= m
    return out


def _mean(values: Any) -> float:
    vals = [v for v in values if not math.isnan(v)]
    return sum(vals) / len(vals) if vals else math.nan
