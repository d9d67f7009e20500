"""Nodes from a segmenter's masks: :class:`ExtractInstances` for observations without the
simulator's instance segmentation (a robot's RGB-D camera)."""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor
from torch_geometric.transforms import BaseTransform

from sir_pyg.data.observation import Observation
from sir_pyg.data.transforms.extract_instances import (
    ExtractInstances,
    Views,
    camera_jobs,
    view_nodes,
)
from sir_pyg.encoders.inference import for_inference
from sir_pyg.encoders.instance_segmenter import (
    COMPONENT_RULES,
    InstanceSegmenter,
    Segmenter,
    load_segmenter,
    mask_boxes,
    select_instances,
)

#: Extra per-node fields of :class:`PredictedInstances` (the graph builders drop them).
CONFIDENCE = "confidence"
MATCHED_INSTANCE = "matched_instance"
MATCHED_RELEVANT = "matched_relevant"


def match_instances(pred: Tensor, truth: Tensor, min_iou: float = 0.5) -> Tensor:
    """Match masks greedily by IoU, highest first, one to one.

    Args:
        pred: ``[N, H, W]`` bool predicted masks.
        truth: ``[G, H, W]`` bool ground-truth masks.
        min_iou: the smallest IoU of a match. (default: ``0.5``)

    Returns:
        ``[N]`` long: the index into ``truth`` of each predicted mask's match, ``-1`` for
        none.
    """
    out = torch.full((pred.size(0),), -1, dtype=torch.long)
    if pred.size(0) == 0 or truth.size(0) == 0:
        return out
    p, t = pred.flatten(1).float(), truth.flatten(1).float()
    inter = p @ t.T
    union = p.sum(1, keepdim=True) + t.sum(1) - inter
    iou = inter / union.clamp_min(1)
    taken = torch.zeros(truth.size(0), dtype=torch.bool)
    # Pairs by decreasing IoU (stable: ties go to the lower prediction, then truth index).
    order = torch.argsort(iou.flatten(), descending=True, stable=True)
    for flat in order.tolist():
        i, j = divmod(flat, truth.size(0))
        if float(iou[i, j]) < min_iou:
            break
        if out[i] < 0 and not taken[j]:
            out[i] = j
            taken[j] = True
    return out


class PredictedInstances(BaseTransform):
    r"""Turn an :class:`~sir_pyg.data.observation.Observation` into per-view node sets from
    a segmenter's predictions instead of the simulator's instance segmentation; the output
    has the type and fields of :class:`ExtractInstances`' (so every node modality, both
    graph layouts and every policy work unchanged), and an observation whose cameras have
    no ``segmentation`` (``None``) is valid input.

    Per camera, the segmenter's most probable class per pixel is a label image (each
    label is one instance of the scene), cleaned exactly as :class:`ExtractInstances`
    cleans the simulator's: a per-label morphological opening of side :obj:`opening`.
    Then, in this order (:func:`~sir_pyg.encoders.instance_segmenter.select_instances`):
    a label's mask is cut to its largest connected component with
    ``components="largest"``; masks under :obj:`min_pixels` pixels are dropped; the
    confidence of a node is the mean softmax probability of its label over its mask, and
    nodes under :obj:`min_confidence` are dropped. Nodes are ordered by label. Given the
    ground truth as its prediction, the transform returns :class:`ExtractInstances`'
    nodes (tested).

    Fields as :class:`ExtractInstances`: ``mask``, ``box``, ``names`` (the label names),
    ``relevant`` (the name is one of the observation's ``relevant`` names, as the policy
    sees it when it runs), the camera's ``rgb``, ``depth``, ``intrinsics``,
    ``extrinsics``, ``instruction``, ``task``; ``instance`` is the label id
    (``1 + index`` in the segmenter's labels), the same in every view, so the Fusion
    Graph joins the views of a label. Added: ``confidence [N]``; where the camera has a
    ground-truth segmentation, ``matched_instance [N]`` (the ground-truth instance id
    whose mask has IoU >= :obj:`match_iou` with the node's, matched one to one by
    decreasing IoU, ``-1`` for none) and ``matched_relevant [N]`` (that instance is
    relevant) for metrics; both absent without one.

    Unlike :class:`ExtractInstances`, a view in which nothing is found is kept, empty, and
    a frame may be empty in every view: the graph builders then refuse it with a
    ``ValueError`` naming the camera (Split-View) or the cameras (Fusion), before any
    network sees it.

    Args:
        segmenter: an :class:`~sir_pyg.encoders.instance_segmenter.InstanceSegmenter`
            (or any :class:`~sir_pyg.encoders.instance_segmenter.Segmenter`), or the path
            of its checkpoint.
        cameras: cameras to use, in order (default: all, in the observation's order).
        min_pixels: masks with fewer pixels after cleaning are dropped. (default: ``10``)
        opening: side of the opening's square; ``0`` or ``1`` disables it.
            (default: ``3``)
        min_confidence: nodes whose confidence is lower are dropped. (default: ``0.5``)
        components: ``"all"`` (every pixel of the label) or ``"largest"`` (its largest
            connected component). (default: ``"all"``)
        labels: the label set the segmenter must have (order free); a checkpoint or module
            with another is refused, naming both. (default: ``None``, any)
        match_iou: the smallest mask IoU of a match with a ground-truth instance.
            (default: ``0.5``)
        allow_invalid_depth: pass invalid depth through (the point-cloud transform skips
            those pixels; the segmenter reads it as 0) instead of rejecting the
            observation. (default: ``True``)
        batch_size: views per network call in :meth:`forward_many`. (default: ``32``)
    """

    def __init__(
        self,
        segmenter: Segmenter | str | os.PathLike[str],
        cameras: list[str] | None = None,
        min_pixels: int = 10,
        opening: int = 3,
        min_confidence: float = 0.5,
        components: str = "all",
        labels: Sequence[str] | None = None,
        match_iou: float = 0.5,
        allow_invalid_depth: bool = True,
        batch_size: int = 32,
    ) -> None:
        if min_pixels < 1:
            raise ValueError(f"`min_pixels` must be >= 1, got {min_pixels}")
        if opening < 0:
            raise ValueError(f"`opening` must be >= 0, got {opening}")
        if not 0.0 <= min_confidence <= 1.0:
            raise ValueError(f"`min_confidence` must be in [0, 1], got {min_confidence}")
        if components not in COMPONENT_RULES:
            raise ValueError(f"`components` must be one of {COMPONENT_RULES}, got {components!r}")
        if not 0.0 < match_iou <= 1.0:
            raise ValueError(f"`match_iou` must be in (0, 1], got {match_iou}")
        if batch_size < 1:
            raise ValueError(f"`batch_size` must be >= 1, got {batch_size}")
        self.source = os.fspath(segmenter) if isinstance(segmenter, (str, os.PathLike)) else None
        if isinstance(segmenter, (str, os.PathLike)):
            # BatchNorms folded into the convolutions, channels-last (as the crop encoders).
            loaded = for_inference(load_segmenter(segmenter, labels))
            assert isinstance(loaded, InstanceSegmenter)
            segmenter = loaded
        elif labels is not None and set(labels) != set(segmenter.labels):
            have, want = set(segmenter.labels), set(labels)
            raise ValueError(
                f"the segmenter segments the labels {sorted(have)}, but the expected "
                f"vocabulary is {sorted(want)} (not in the segmenter: {sorted(want - have)}; "
                f"not expected: {sorted(have - want)})"
            )
        self.segmenter: Segmenter = segmenter
        self.cameras = list(cameras) if cameras is not None else None
        self.min_pixels = min_pixels
        self.opening = opening
        self.min_confidence = float(min_confidence)
        self.components = components
        self.match_iou = float(match_iou)
        self.allow_invalid_depth = allow_invalid_depth
        self.batch_size = batch_size
        # The ground-truth path's cleaning of label images (an exact per-label opening,
        # batched over views in OpenCV), here of the predicted label images.
        self._clean = ExtractInstances(min_pixels=1, opening=opening)

    @property
    def labels(self) -> tuple[str, ...]:
        """The segmenter's label names (node ``instance`` ``l`` is ``labels[l - 1]``)."""
        return tuple(self.segmenter.labels)

    def forward(self, data: Observation, where: str = "") -> Views:
        return self._predict([data], where)[0]

    def forward_many(self, samples: list[Observation]) -> list[Views]:
        """:meth:`forward` of many observations, the segmenter run over their views in
        batches of :obj:`batch_size` (views of one image size per call)."""
        return self._predict(samples, "")

    def _predict(self, samples: list[Observation], where: str) -> list[Views]:
        jobs, per_sample = camera_jobs(
            samples, where, self.cameras, self.allow_invalid_depth, require_segmentation=False
        )
        found = self._segment_views(
            [o.cameras[cam].rgb for o, cam in jobs], [o.cameras[cam].depth for o, cam in jobs]
        )
        labels = self.labels
        out: list[Views] = []
        it = iter(zip(jobs, found))
        for count in per_sample:
            views: Views = {}
            for (obs, cam), (masks, ids, boxes, conf) in itertools.islice(it, count):
                frame = obs.cameras[cam]
                names = [labels[i - 1] for i in ids.tolist()]
                view = view_nodes(obs, cam, masks, ids, boxes, names)
                view[CONFIDENCE] = conf
                if frame.segmentation is not None:
                    matched, relevant = self._match(obs, frame.segmentation, masks)
                    view[MATCHED_INSTANCE] = matched
                    view[MATCHED_RELEVANT] = relevant
                views[cam] = view
            out.append(views)
        return out

    def _segment_views(
        self, rgb: list[np.ndarray], depth: list[np.ndarray]
    ) -> list[tuple[Tensor, Tensor, Tensor, Tensor]]:
        """Per view: ``(masks [N, H, W] bool, label ids [N] long, boxes [N, 4] long,
        confidence [N] float32)``."""
        out: list[tuple[Tensor, Tensor, Tensor, Tensor]] = [None] * len(rgb)  # type: ignore[list-item]
        by_shape: dict[tuple[int, ...], list[int]] = {}
        for i, image in enumerate(rgb):
            by_shape.setdefault(image.shape, []).append(i)
        num_labels = len(self.labels)
        dtype = np.uint8 if num_labels < 2**8 else np.int64
        for members in by_shape.values():
            for start in range(0, len(members), self.batch_size):
                part = members[start : start + self.batch_size]
                seg = self.segmenter.segment(
                    torch.from_numpy(np.stack([rgb[i] for i in part])),
                    torch.from_numpy(np.stack([depth[i] for i in part]).astype(np.float32)),
                )
                label_images = [label.numpy().astype(dtype) for label in seg.label]
                cleaned = self._clean._instances_many(label_images, [num_labels] * len(part))
                for i, (mask_np, ids_np, _), probability in zip(part, cleaned, seg.probability):
                    ids, masks, conf = select_instances(
                        torch.from_numpy(ids_np),
                        torch.from_numpy(mask_np),
                        probability,
                        self.min_pixels,
                        self.components,
                        self.min_confidence,
                    )
                    out[i] = (masks, ids, mask_boxes(masks), conf)
        return out

    def _match(self, obs: Observation, seg: np.ndarray, masks: Tensor) -> tuple[Tensor, Tensor]:
        """Ground-truth instance ids ``[N]`` (``-1``: none) of the nodes and whether they are
        relevant ``[N]``."""
        ids = np.unique(seg)
        ids = ids[ids != 0]
        truth = torch.from_numpy(seg[None] == ids[:, None, None])
        match = match_instances(masks, truth, self.match_iou)
        gt = torch.from_numpy(np.append(ids.astype(np.int64), -1))
        matched = gt[match]  # index -1 is the appended "no match"
        relevant = torch.tensor(
            [i >= 0 and obs.id_to_name[i] in obs.relevant for i in matched.tolist()],
            dtype=torch.bool,
        )
        return matched, relevant

    def __repr__(self) -> str:
        source = self.source if self.source is not None else type(self.segmenter).__name__
        return (
            f"{self.__class__.__name__}(segmenter={source!r}, cameras={self.cameras}, "
            f"min_pixels={self.min_pixels}, opening={self.opening}, "
            f"min_confidence={self.min_confidence}, components={self.components!r})"
        )
