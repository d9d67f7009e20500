"""Instance masks from RGB-D images: a torchvision LR-ASPP network trained on the suite's
own renders, in place of the simulator's instance segmentation.

The network is torchvision's LR-ASPP head on a MobileNetV3 backbone (``weights=None``:
trained from scratch by :mod:`sir_pyg.pretrain.segmenter`), with a stem that reads RGB and
depth (4 channels) or RGB only. It is a *semantic* segmenter: one class per label plus
background. In the embedded suite every instance name occurs at most once per scene (the
names of a demo's ``id_to_name`` are its labels), so a label is an instance: the instance
of label ``l`` is the set of pixels predicted as ``l`` (:func:`label_masks`), optionally cut
to its largest connected component (:func:`select_instances`, ``components="largest"``),
and its confidence is the mean softmax probability of ``l`` over that mask.

:func:`save_segmenter` / :func:`load_segmenter` use the encoder checkpoint format of
:mod:`sir_pyg.encoders.checkpoint` (plain data, ``torch.load(weights_only=True)``); the
label list is part of the stored config, and :func:`load_segmenter` refuses a checkpoint
whose label set differs from the one the caller expects, naming both.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import torch
from torch import Tensor, nn
from torchvision.models import mobilenet_v3_small
from torchvision.models._utils import IntermediateLayerGetter
from torchvision.models.segmentation import lraspp_mobilenet_v3_large
from torchvision.models.segmentation.lraspp import LRASPP

from sir_pyg.encoders._registry import register_encoder
from sir_pyg.encoders.checkpoint import load_encoder, read_checkpoint, save_encoder

__all__ = [
    "COMPONENT_RULES",
    "SEGMENTER_ARCHS",
    "InstanceSegmenter",
    "Segmentation",
    "SegmentedInstances",
    "Segmenter",
    "label_masks",
    "largest_components",
    "load_segmenter",
    "mask_boxes",
    "save_segmenter",
    "select_instances",
]

#: Backbones of the LR-ASPP network (torchvision's MobileNetV3 variants).
SEGMENTER_ARCHS = ("lraspp_mobilenet_v3_small", "lraspp_mobilenet_v3_large")
#: How the mask of a predicted label becomes the instance's mask.
COMPONENT_RULES = ("all", "largest")
#: Fixed input scaling: ``(x - 0.5) / 0.25`` of RGB in [0, 1] and of depth / max_depth.
_CENTRE, _SCALE = 0.5, 0.25


@dataclass(frozen=True)
class Segmentation:
    """The per-pixel output of :meth:`InstanceSegmenter.segment` for a batch of images.

    Attributes:
        label: ``[B, H, W]`` long, the most probable class (``0`` = background, ``l >= 1``
            = ``labels[l - 1]``).
        probability: ``[B, L + 1, H, W]`` float32 softmax probabilities of the classes.
    """

    label: Tensor
    probability: Tensor


@dataclass(frozen=True)
class SegmentedInstances:
    """The instances found in one image (:meth:`InstanceSegmenter.predict`).

    Attributes:
        masks: ``[N, H, W]`` bool.
        labels: ``[N]`` long label ids, ascending (``l`` = ``labels[l - 1]`` of the
            segmenter).
        confidence: ``[N]`` float32, mean softmax probability of the label over its mask.
        boxes: ``[N, 4]`` long tight boxes ``(x0, y0, x1, y1)``, max exclusive.
        names: the label names, one per instance.
    """

    masks: Tensor
    labels: Tensor
    confidence: Tensor
    boxes: Tensor
    names: tuple[str, ...]


class Segmenter(Protocol):
    """What :class:`~sir_pyg.data.transforms.PredictedInstances` needs of a segmenter: its
    label names and per-pixel class probabilities (:class:`InstanceSegmenter`, or a stub)."""

    labels: tuple[str, ...]

    def segment(self, rgb: Tensor, depth: Tensor | None = None) -> Segmentation: ...


def _check_labels(labels: object) -> tuple[str, ...]:
    if isinstance(labels, str) or not isinstance(labels, Sequence) or not labels:
        raise ValueError(f"`labels` must be a non-empty sequence of names, got {labels!r}")
    out = tuple(labels)
    for name in out:
        if not isinstance(name, str) or not name:
            raise ValueError(f"`labels` entries must be non-empty strings, got {name!r}")
    dupes = sorted({n for n in out if out.count(n) > 1})
    if dupes:
        raise ValueError(f"`labels` has duplicates: {dupes}")
    return out


def _lraspp(arch: str, in_channels: int, num_classes: int, stem_stride: int) -> LRASPP:
    """torchvision's LR-ASPP network (untrained), its stem widened to ``in_channels``."""
    if arch == "lraspp_mobilenet_v3_large":
        # The library's own builder (an untrained backbone: nothing is downloaded).
        net = lraspp_mobilenet_v3_large(
            weights=None, weights_backbone=None, num_classes=num_classes
        )
    elif arch == "lraspp_mobilenet_v3_small":
        # torchvision has no builder for the small backbone; this is the large builder's
        # assembly: the stride-8 block feeds the head's "low" branch, the last block "high".
        features = mobilenet_v3_small(weights=None, dilated=True).features
        stages = [0, *(i for i, b in enumerate(features) if getattr(b, "_is_cn", False))]
        stages.append(len(features) - 1)
        low, high = stages[-4], stages[-1]
        backbone = IntermediateLayerGetter(
            features, return_layers={str(low): "low", str(high): "high"}
        )
        net = LRASPP(
            backbone,
            features[low].out_channels,
            features[high].out_channels,
            num_classes,
        )
    else:
        raise ValueError(f"`arch` must be one of {SEGMENTER_ARCHS}, got {arch!r}")
    stem = net.backbone["0"][0]
    net.backbone["0"][0] = nn.Conv2d(
        in_channels, stem.out_channels, 3, stride=stem_stride, padding=1, bias=False
    )
    nn.init.kaiming_normal_(net.backbone["0"][0].weight, mode="fan_out")
    for module in net.modules():
        if isinstance(module, nn.BatchNorm2d):
            # MobileNetV3's momentum of 0.01 suits fine-tuning from ImageNet statistics;
            # from scratch the running statistics would lag the weights by hundreds of steps.
            module.momentum = 0.1
    return net


@register_encoder
class InstanceSegmenter(nn.Module):
    r"""Per-pixel labels and instance masks of RGB-D images (torchvision LR-ASPP,
    MobileNetV3 backbone, trained from scratch).

    The input is RGB scaled to :math:`[0, 1]` and, with :obj:`use_depth`, metric depth
    clipped to :math:`[0, \text{max\_depth}]` and divided by it (invalid depth — zero,
    negative, non-finite — reads as 0), both as :math:`(x - 0.5) / 0.25`. The output has
    ``len(labels) + 1`` classes: background (0) and one per label.

    Args:
        labels (list[str]): The label names (class ``l`` is ``labels[l - 1]``), e.g. the
            instance names of the suite.
        arch (str, optional): ``"lraspp_mobilenet_v3_small"`` or
            ``"lraspp_mobilenet_v3_large"``. (default: :obj:`"lraspp_mobilenet_v3_small"`)
        use_depth (bool, optional): Read depth as a fourth channel. (default: :obj:`True`)
        max_depth (float, optional): Depth (metres) mapped to 1. (default: :obj:`4.0`)
        stem_stride (int, optional): Stride of the first convolution; ``1`` halves the
            output stride (finer masks of small objects, about 3× the compute).
            (default: :obj:`2`)
        image_size (tuple[int, int], optional): ``(H, W)`` of the training images; other
            sizes are refused. (default: :obj:`None`, any size)

    Shapes:
        - **input:** :math:`(B, C, H, W)` float (:meth:`inputs` makes it from images)
        - **output:** :math:`(B, L + 1, H, W)` logits
    """

    def __init__(
        self,
        labels: Sequence[str],
        arch: str = "lraspp_mobilenet_v3_small",
        use_depth: bool = True,
        max_depth: float = 4.0,
        stem_stride: int = 2,
        image_size: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        self.labels = _check_labels(labels)
        if not isinstance(use_depth, bool):
            raise ValueError(f"`use_depth` must be a bool, got {use_depth!r}")
        if isinstance(max_depth, bool) or not isinstance(max_depth, (int, float)):
            raise ValueError(f"`max_depth` must be a positive number, got {max_depth!r}")
        if not 0 < max_depth < float("inf"):
            raise ValueError(f"`max_depth` must be a positive number, got {max_depth!r}")
        if stem_stride not in (1, 2):
            raise ValueError(f"`stem_stride` must be 1 or 2, got {stem_stride!r}")
        size: tuple[int, int] | None = None
        if image_size is not None:
            if len(image_size) != 2 or any(
                isinstance(s, bool) or not isinstance(s, int) or s < 16 for s in image_size
            ):
                raise ValueError(f"`image_size` must be (H, W) ints >= 16, got {image_size!r}")
            size = (int(image_size[0]), int(image_size[1]))
        self.arch = arch
        self.use_depth = use_depth
        self.max_depth = float(max_depth)
        self.stem_stride = int(stem_stride)
        self.image_size = size
        self.net = _lraspp(arch, self.in_channels, self.num_classes, self.stem_stride)

    @property
    def in_channels(self) -> int:
        return 4 if self.use_depth else 3

    @property
    def num_classes(self) -> int:
        """Classes of the output: background and the labels."""
        return len(self.labels) + 1

    def config(self) -> dict[str, Any]:
        return {
            "labels": list(self.labels),
            "arch": self.arch,
            "use_depth": self.use_depth,
            "max_depth": self.max_depth,
            "stem_stride": self.stem_stride,
            "image_size": list(self.image_size) if self.image_size is not None else None,
        }

    def inputs(self, rgb: Tensor | np.ndarray, depth: Tensor | np.ndarray | None = None) -> Tensor:
        """The network input ``[B, C, H, W]`` float32 of images.

        Args:
            rgb: ``[B, H, W, 3]`` (or one ``[H, W, 3]``) uint8 images, top row first.
            depth: ``[B, H, W]`` (or ``[H, W]``) float metric depth; needed with
                :obj:`use_depth`, ignored without. (default: :obj:`None`)

        Raises:
            ValueError: naming ``rgb`` or ``depth``: wrong dtype or shape, another image
                size than the training images', or no depth for a depth-reading network.
        """
        rgb_t = torch.as_tensor(rgb)
        if rgb_t.dim() == 3:
            rgb_t = rgb_t.unsqueeze(0)
        if rgb_t.dim() != 4 or rgb_t.size(-1) != 3:
            raise ValueError(f"`rgb` must be [B, H, W, 3] images, got {list(rgb_t.shape)}")
        if rgb_t.dtype != torch.uint8:
            raise ValueError(f"`rgb` must be uint8, got {rgb_t.dtype}")
        hw = (int(rgb_t.size(1)), int(rgb_t.size(2)))
        if self.image_size is not None and hw != self.image_size:
            raise ValueError(
                f"`rgb` images are {hw[0]}×{hw[1]} but the segmenter was trained on "
                f"{self.image_size[0]}×{self.image_size[1]} images"
            )
        if min(hw) < 16:
            raise ValueError(f"`rgb` images must be at least 16×16, got {hw[0]}×{hw[1]}")
        x = rgb_t.permute(0, 3, 1, 2).float().div_(255.0)
        if self.use_depth:
            if depth is None:
                raise ValueError(
                    "`depth` is missing: this segmenter reads RGB-D images (use_depth=True)"
                )
            d = torch.as_tensor(depth)
            if d.dim() == 2:
                d = d.unsqueeze(0)
            if tuple(d.shape) != (rgb_t.size(0), *hw):
                raise ValueError(
                    f"`depth` must be [B, H, W] = {[rgb_t.size(0), *hw]} like `rgb`, "
                    f"got {list(d.shape)}"
                )
            if not d.is_floating_point():
                raise ValueError(f"`depth` must be float metres, got {d.dtype}")
            d = d.float()
            d = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))
            x = torch.cat([x, d.clamp_(max=self.max_depth).div_(self.max_depth).unsqueeze(1)], 1)
        return x.sub_(_CENTRE).div_(_SCALE)

    def forward(self, x: Tensor) -> Tensor:
        """Logits ``[B, L + 1, H, W]`` of inputs ``[B, C, H, W]`` (:meth:`inputs`)."""
        if x.dim() != 4 or x.size(1) != self.in_channels:
            raise ValueError(
                f"`x` must be [B, {self.in_channels}, H, W] (see `inputs`), got {list(x.shape)}"
            )
        logits: Tensor = self.net(x)["out"]
        return logits

    @torch.no_grad()
    def segment(
        self,
        rgb: Tensor | np.ndarray,
        depth: Tensor | np.ndarray | None = None,
        batch_size: int = 32,
    ) -> Segmentation:
        """Per-pixel class probabilities and most probable class of images, in inference
        mode (``eval()`` for the call), ``batch_size`` images per network call; results on
        the CPU.

        Args:
            rgb: as :meth:`inputs`.
            depth: as :meth:`inputs`. (default: :obj:`None`)
            batch_size: images per network call. (default: :obj:`32`)
        """
        x = self.inputs(rgb, depth)
        device = next(self.parameters()).device
        was_training = self.training
        if was_training:  # a walk over every submodule: only when the mode changes
            self.eval()
        try:
            probs = [
                self(part.to(device)).softmax(1).float().cpu()
                for part in x.split(max(int(batch_size), 1))
            ]
        finally:
            if was_training:
                self.train()
        probability = torch.cat(probs) if probs else x.new_zeros(0, self.num_classes, 1, 1)
        # max(1).indices: the first maximal class, as argmax(1), at a fraction of its cost
        # on [B, C, H, W] (a reduction over the strided class dimension).
        return Segmentation(label=probability.max(1).indices, probability=probability)

    def predict(
        self,
        rgb: Tensor | np.ndarray,
        depth: Tensor | np.ndarray | None = None,
        min_pixels: int = 10,
        components: str = "all",
        min_confidence: float = 0.0,
    ) -> list[SegmentedInstances]:
        """The instances of each image: :meth:`segment`, then :func:`label_masks` and
        :func:`select_instances` (no mask cleaning; the scene-graph transform
        :class:`~sir_pyg.data.transforms.PredictedInstances` adds the opening).

        Args:
            rgb: as :meth:`inputs`.
            depth: as :meth:`inputs`. (default: :obj:`None`)
            min_pixels: smallest mask kept. (default: :obj:`10`)
            components: ``"all"`` or ``"largest"`` (:func:`select_instances`).
                (default: :obj:`"all"`)
            min_confidence: smallest confidence kept. (default: :obj:`0.0`)
        """
        seg = self.segment(rgb, depth)
        out = []
        for label, probability in zip(seg.label, seg.probability):
            ids, masks = label_masks(label, self.num_classes)
            ids, masks, conf = select_instances(
                ids, masks, probability, min_pixels, components, min_confidence
            )
            out.append(
                SegmentedInstances(
                    masks=masks,
                    labels=ids,
                    confidence=conf,
                    boxes=mask_boxes(masks),
                    names=tuple(self.labels[i - 1] for i in ids.tolist()),
                )
            )
        return out

    def __repr__(self) -> str:
        size = "any" if self.image_size is None else f"{self.image_size[0]}×{self.image_size[1]}"
        return (
            f"{type(self).__name__}(arch={self.arch!r}, labels={len(self.labels)} + background, "
            f"in_channels={self.in_channels}, stem_stride={self.stem_stride}, image_size={size})"
        )


def label_masks(label: Tensor, num_classes: int) -> tuple[Tensor, Tensor]:
    """The classes present in a label image and their masks.

    Args:
        label: ``[H, W]`` integer classes (``0`` = background).
        num_classes: classes of the segmenter (background included).

    Returns:
        ``(ids [N] long ascending, masks [N, H, W] bool)`` of the non-background classes
        that occur.
    """
    if label.dim() != 2:
        raise ValueError(f"`label` must be an [H, W] label image, got {list(label.shape)}")
    counts = torch.bincount(label.reshape(-1).long(), minlength=num_classes)
    ids = counts[1:].nonzero().view(-1) + 1
    return ids, label.unsqueeze(0) == ids.view(-1, 1, 1).to(label.dtype)


def largest_components(masks: Tensor) -> Tensor:
    """Each ``[N, H, W]`` bool mask cut to its largest 8-connected component (ties: the
    component OpenCV numbers first); empty masks stay empty."""
    if masks.numel() == 0:
        return masks
    out = masks.clone()
    for i, m in enumerate(masks.numpy().view(np.uint8)):
        n, comp, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n > 2:  # background and more than one component
            keep = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            out[i] = torch.from_numpy(comp == keep)
    return out


def mask_boxes(masks: Tensor) -> Tensor:
    """Tight boxes ``[N, 4]`` long ``(x0, y0, x1, y1)``, max exclusive, of ``[N, H, W]``
    bool masks (as :class:`~sir_pyg.data.transforms.ExtractInstances` makes them)."""
    boxes = np.array(
        [cv2.boundingRect(m) for m in masks.numpy().view(np.uint8)], dtype=np.int64
    ).reshape(-1, 4)
    boxes[:, 2:] += boxes[:, :2]
    return torch.from_numpy(boxes)


def select_instances(
    ids: Tensor,
    masks: Tensor,
    probability: Tensor,
    min_pixels: int = 1,
    components: str = "all",
    min_confidence: float = 0.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """The instances kept of a label image's class masks, and their confidences.

    Rule, in order: with ``components="largest"`` each mask is cut to its largest
    connected component (``"all"`` keeps every pixel of the label, as the instance
    segmentation does for an instance seen in pieces, e.g. an arm behind an object);
    masks under ``min_pixels`` pixels are dropped; the confidence of an instance is the
    mean probability of its class over its mask; instances under ``min_confidence`` are
    dropped.

    Args:
        ids: ``[N]`` long class ids (``>= 1``).
        masks: ``[N, H, W]`` bool masks.
        probability: ``[C, H, W]`` class probabilities of the image.
        min_pixels: smallest mask kept. (default: :obj:`1`)
        components: ``"all"`` or ``"largest"``. (default: :obj:`"all"`)
        min_confidence: smallest confidence kept. (default: :obj:`0.0`)

    Returns:
        ``(ids [M], masks [M, H, W], confidence [M] float32)``.
    """
    if components not in COMPONENT_RULES:
        raise ValueError(f"`components` must be one of {COMPONENT_RULES}, got {components!r}")
    if components == "largest":
        masks = largest_components(masks)
    counts = masks.flatten(1).sum(1)
    keep = counts >= min_pixels
    ids, masks, counts = ids[keep], masks[keep], counts[keep]
    if ids.numel() == 0:
        return ids, masks, torch.zeros(0)
    per_class = probability.index_select(0, ids)
    confidence = (per_class * masks).flatten(1).sum(1).float() / counts.float()
    keep = confidence >= min_confidence
    return ids[keep], masks[keep], confidence[keep]


def save_segmenter(
    segmenter: InstanceSegmenter, path: str | os.PathLike[str], meta: dict[str, Any] | None = None
) -> Path:
    """Write :obj:`segmenter` as an encoder checkpoint (label list in its config; written
    to a temporary file and renamed). ``meta``: plain-data extras, e.g. the training
    settings."""
    if not isinstance(segmenter, InstanceSegmenter):
        raise ValueError(
            f"`segmenter` must be an InstanceSegmenter, got {type(segmenter).__name__}"
        )
    return save_encoder(segmenter, path, meta=meta)


def load_segmenter(
    path: str | os.PathLike[str], labels: Sequence[str] | None = None
) -> InstanceSegmenter:
    """Load a segmenter written by :func:`save_segmenter`: frozen, on the CPU, ``eval()``.

    Args:
        path: the checkpoint.
        labels: the label set the caller expects (order free); ``None``: any.
            (default: :obj:`None`)

    Raises:
        FileNotFoundError: :obj:`path` does not exist.
        ValueError: not a segmenter checkpoint, or its label set differs from
            :obj:`labels` (the message names both sets and the difference).
    """
    meta = read_checkpoint(path)["meta"]
    if meta["class"] != InstanceSegmenter.__name__:
        raise ValueError(
            f"encoder checkpoint '{path}' holds a {meta['class']}, expected InstanceSegmenter"
        )
    stored = meta["config"].get("labels")
    if labels is not None:
        expected = _check_labels(labels)
        if not isinstance(stored, list) or set(stored) != set(expected):
            have = set(stored) if isinstance(stored, list) else set()
            raise ValueError(
                f"segmenter checkpoint '{path}' segments the labels {sorted(have)}, but the "
                f"expected vocabulary is {sorted(expected)} (not in the checkpoint: "
                f"{sorted(set(expected) - have)}; not expected: {sorted(have - set(expected))})"
            )
    module = load_encoder(path, expected_class=InstanceSegmenter)
    assert isinstance(module, InstanceSegmenter)
    return module
