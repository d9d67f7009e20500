"""Cropped-image modality: masked object crops encoded by a frozen image encoder."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from sir_pyg.data.transforms.box_features import mask_boxes
from sir_pyg.data.transforms.extract_instances import binary_dilation
from sir_pyg.data.transforms.view_nodes import ViewNodes
from sir_pyg.data.transforms.view_transform import EncodedViewTransform


def extract_crops(
    rgb: Tensor,
    masks: Tensor,
    size: int = 64,
    dilation: int = 2,
    boxes: Tensor | None = None,
) -> Tensor:
    """Square object crops ``[N, 3, size, size]`` in [0, 1], batched over masks.

    Each mask is dilated by ``dilation`` pixels, everything outside it is blacked out, and
    the square around the dilated box (side = the box's longer side, so the aspect ratio is
    kept; parts outside the image are black padding) is resampled to ``size × size``.

    The resampling is RoIAlign's (``torchvision.ops.roi_align`` with ``aligned=True`` and
    ``sampling_ratio=2``: each output pixel averages 2 × 2 bilinear samples of its bin) on
    the zero-extended masked image, computed for all masks at once as two separable
    matrix products over a window around each box (bilinear weights of rows and of
    columns); the tests check it against ``roi_align`` itself.

    Args:
        rgb: ``[H, W, 3]`` uint8 image, top row first.
        masks: ``[N, H, W]`` bool.
        size: output side. (default: ``64``)
        dilation: mask dilation in pixels. (default: ``2``)
        boxes: the masks' tight boxes ``[N, 4]`` (x0, y0, x1, y1, max exclusive) when
            known (:class:`~sir_pyg.data.transforms.ExtractInstances` stores them); computed
            from ``masks`` otherwise. (default: ``None``)
    """
    return extract_crops_many([rgb], [masks], size, dilation, [boxes])[0]


def extract_crops_many(
    rgbs: list[Tensor],
    masks: list[Tensor],
    size: int = 64,
    dilation: int = 2,
    boxes: list[Tensor | None] | None = None,
) -> list[Tensor]:
    """:func:`extract_crops` of several images of one size (e.g. the views of a frame)
    in one resampling call: ``[extract_crops(rgbs[i], masks[i], ...) for i ...]``.

    Args:
        rgbs: ``[H, W, 3]`` uint8 images, all of one size.
        masks: per image, ``[N_i, H, W]`` bool.
        size: output side. (default: ``64``)
        dilation: mask dilation in pixels. (default: ``2``)
        boxes: per image, the tight boxes ``[N_i, 4]`` or ``None``. (default: ``None``)
    """
    if len(masks) != len(rgbs) or (boxes is not None and len(boxes) != len(rgbs)):
        raise ValueError(
            f"need one mask stack (and box set) per image: {len(rgbs)} images, "
            f"{len(masks)} mask stacks, {None if boxes is None else len(boxes)} box sets"
        )
    if not rgbs:
        return []
    h, w = rgbs[0].shape[:2]
    for i, (rgb, m) in enumerate(zip(rgbs, masks)):
        if rgb.dim() != 3 or tuple(rgb.shape) != (h, w, 3):
            raise ValueError(f"image {i} is {list(rgb.shape)}; all must be [{h}, {w}, 3]")
        if m.dim() != 3 or tuple(m.shape[1:]) != (h, w):
            raise ValueError(f"masks {i} are {list(m.shape)}; they must be [N, {h}, {w}]")
    counts = [int(m.size(0)) for m in masks]
    n = sum(counts)
    if n == 0:
        return [rgbs[0].new_zeros((0, 3, size, size), dtype=torch.float32) for _ in rgbs]
    per_image = []
    for i, m in enumerate(masks):
        b = None if boxes is None else boxes[i]
        if b is None:
            b = mask_boxes(m)
        elif b.shape != (m.size(0), 4):
            raise ValueError(
                f"`boxes` must be [{m.size(0)}, 4] like the masks, got {tuple(b.shape)}"
            )
        per_image.append(b)
    box = torch.cat(per_image)
    grown = binary_dilation(torch.cat(masks), dilation)
    # The tight box of a mask dilated by a (2p+1) square is its box grown by p, clipped.
    limit = torch.tensor([w, h], device=box.device)
    lo = (box[:, :2] - dilation).clamp_min(0).float()
    hi = torch.minimum(box[:, 2:] + dilation, limit).float()
    centre = (lo + hi) / 2
    half = (hi - lo).amax(dim=1, keepdim=True) / 2  # [N, 1]
    # Sample s of bin j lies at start + (j + (s + 0.5) / 2) · side / size, in pixel
    # coordinates with pixel centres at integers (RoIAlign's aligned convention).
    device = box.device
    bins = torch.arange(size, dtype=torch.float32, device=device)
    sub = torch.tensor([0.25, 0.75], device=device)
    frac = (sub[:, None] + bins[None]) / size  # [2, S]
    pos = (centre - half)[:, None, None] + frac[None, :, :, None] * (2 * half)[:, None, None]
    # Bilinear sampling on a grid of rows × columns is separable: the 2 × 2 samples of a
    # bin average to (row weights) ⊗ (column weights), so a crop is Ay · image · Axᵀ per
    # channel, Ay and Ax [S, ·] holding each output row's (column's) four bilinear
    # weights / 2. Each crop only reads a window of its image around the box's square
    # (with the samples' bilinear neighbours); the windows are gathered, masked and
    # multiplied in groups of one side (multiples of 16 pixels). Pixels past the image get
    # weight 0: black, as zero padding makes them. Reading a window per crop instead of
    # masking one whole image per object and sampling it with grid_sample (4 · S² samples
    # per crop) makes a batch of 32 frames of two 128 × 128 views about 2.7× cheaper per
    # frame; one frame per call costs about the same either way.
    origin = torch.floor(centre - half - 0.5).long()  # [N, 2] (x, y) of the window
    need = torch.floor(centre + half - 0.5).long() + 2 - origin  # pixels to cover
    side = (need.amax(dim=1).clamp_min(1) + 15) // 16 * 16
    widest = int(side.max())
    # pixel indices of the samples in window coordinates: [N, 2 (sub-sample), S]
    ay = _interpolation(pos[..., 1] - origin[:, 1:2, None] - 0.5, origin[:, 1], h, widest)
    ax = _interpolation(pos[..., 0] - origin[:, 0:1, None] - 0.5, origin[:, 0], w, widest)
    images = torch.stack(rgbs).permute(0, 3, 1, 2).float().div_(255.0)  # [V, 3, H, W]
    which = torch.repeat_interleave(torch.arange(len(rgbs)), torch.tensor(counts)).to(device)
    channel = torch.arange(3, device=device)[None, :, None, None]
    crops = torch.empty(n, 3, size, size, device=device)
    for b in torch.unique(side).tolist():
        idx = (side == b).nonzero().view(-1)
        steps = torch.arange(b, device=device)
        r = (origin[idx, 1:2] + steps).clamp(0, h - 1)[:, :, None]  # [Nb, B, 1]
        c = (origin[idx, 0:1] + steps).clamp(0, w - 1)[:, None, :]  # [Nb, 1, B]
        keep = grown[idx[:, None, None], r, c].unsqueeze(1)  # [Nb, 1, B, B]
        window = images[which[idx][:, None, None, None], channel, r[:, None], c[:, None]]
        crops[idx] = (
            ay[idx, :, :b].unsqueeze(1)
            @ (window * keep)
            @ ax[idx, :, :b].transpose(1, 2).unsqueeze(1)
        )
    return list(crops.split(counts))


def _interpolation(coord: Tensor, origin: Tensor, limit: int, width: int) -> Tensor:
    """Matrices ``[N, S, width]`` averaging the linear interpolation weights of each output
    position's two samples ``coord [N, 2, S]`` (pixel indices of a window starting at
    pixel ``origin [N]`` of an image ``limit`` pixels wide; centres at integers, all in
    ``[0, width - 1)``). Pixels outside the image get weight 0."""
    n, _, s = coord.shape
    low = coord.floor()
    upper = coord - low  # weight of the pixel after `low`
    index = torch.stack([low, low + 1], dim=-1).long()  # [N, 2, S, 2]
    weight = torch.stack([1 - upper, upper], dim=-1) * 0.5
    pixel = index + origin.view(-1, 1, 1, 1)
    weight = weight * ((pixel >= 0) & (pixel < limit))
    out = coord.new_zeros(n, s, width)
    # rows of `out` = output positions; the 2 samples × 2 neighbours of each added up
    out.scatter_add_(
        2, index.permute(0, 2, 1, 3).reshape(n, s, 4), weight.permute(0, 2, 1, 3).reshape(n, s, 4)
    )
    return out


def _resolve_encoder(encoder: nn.Module | str | Path, precision: str = "float32") -> nn.Module:
    from sir_pyg.encoders.inference import resolve_precision

    dtype = resolve_precision(precision)  # checked for modules too: a typo is an error
    if isinstance(encoder, nn.Module):
        return encoder.eval().requires_grad_(False)
    from sir_pyg.encoders import load_encoder
    from sir_pyg.encoders.inference import for_inference

    # A loaded checkpoint is ours to optimise: BatchNorms folded, channels-last weights,
    # the requested precision.
    return for_inference(load_encoder(encoder), dtype)


class AddCropFeatures(EncodedViewTransform):
    """Adds ``x_crop [N, D]``: :func:`extract_crops` encoded by a frozen encoder.

    Args:
        encoder: an ``nn.Module`` mapping ``[B, 3, S, S]`` to ``[B, D]`` (used as given, put
            in ``eval()`` mode), or the path of a checkpoint written by
            :func:`sir_pyg.encoders.save_encoder` (loaded with ``torch.load(weights_only=True)``
            and made an inference copy: :func:`sir_pyg.encoders.inference.for_inference`).
        crop_size: crop side ``S``. (default: ``64``)
        dilation: mask dilation in pixels. (default: ``2``)
        precision: dtype of a checkpoint's inference copy, ``"float32"``, ``"bfloat16"``
            or ``"auto"`` (bfloat16 on CPUs with native bfloat16 units:
            :func:`~sir_pyg.encoders.inference.resolve_precision`); features are float32
            either way. A module passed in runs as given. (default: ``"float32"``)
    """

    requires = ("mask", "rgb")
    field = "x_crop"

    def __init__(
        self,
        encoder: nn.Module | str | Path,
        crop_size: int = 64,
        dilation: int = 2,
        precision: str = "float32",
    ) -> None:
        self.encoder = _resolve_encoder(encoder, precision)
        self.crop_size = crop_size
        self.dilation = dilation

    def inputs(self, view: ViewNodes, camera: str) -> Tensor:
        return self.inputs_many([(view, camera)])[0]

    def inputs_many(self, views: list[tuple[ViewNodes, str]]) -> list[Tensor]:
        """The crops of several views in one resampling call when their images share a
        size (:func:`extract_crops_many`), else view by view."""
        if len({tuple(v.rgb.shape) for v, _ in views}) > 1:
            return [self.inputs_many([pair])[0] for pair in views]
        crops = extract_crops_many(
            [v.rgb for v, _ in views],
            [v.mask for v, _ in views],
            self.crop_size,
            self.dilation,
            [v.box if "box" in v else None for v, _ in views],
        )
        return [c.contiguous(memory_format=torch.channels_last) for c in crops]

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.encoder.__class__.__name__}, "
            f"crop_size={self.crop_size}, dilation={self.dilation})"
        )
