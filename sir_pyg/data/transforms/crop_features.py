"""Cropped-image modality: masked object crops encoded by a frozen image encoder."""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.data import Data
from torchvision.ops import roi_align

from sir_pyg.data.transforms.box_features import mask_boxes
from sir_pyg.data.transforms.extract_instances import binary_dilation
from sir_pyg.data.transforms.view_transform import EncodedViewTransform


def extract_crops(rgb: Tensor, masks: Tensor, size: int = 64, dilation: int = 2) -> Tensor:
    """Square object crops ``[N, 3, size, size]`` in [0, 1], batched over masks.

    Each mask is dilated by ``dilation`` pixels, everything outside it is blacked out, and
    the square around the dilated box (side = the box's longer side, so the aspect ratio is
    kept; parts outside the image are black padding) is resampled to ``size × size``.

    Args:
        rgb: ``[H, W, 3]`` uint8 image, top row first.
        masks: ``[N, H, W]`` bool, non-empty.
        size: output side. (default: ``64``)
        dilation: mask dilation in pixels. (default: ``2``)
    """
    n = masks.size(0)
    if n == 0:
        return rgb.new_zeros((0, 3, size, size), dtype=torch.float32)
    grown = binary_dilation(masks, dilation)
    image = rgb.permute(2, 0, 1).float().div_(255.0)  # [3, H, W]
    # [N, 3, H + 2, W + 2]: a 1-pixel black frame, because roi_align clamps samples within
    # one pixel outside the image to the edge row/column (the padding would repeat the edge).
    masked = F.pad(image.unsqueeze(0) * grown.unsqueeze(1), (1, 1, 1, 1))
    box = mask_boxes(grown).float() + 1.0
    centre = (box[:, :2] + box[:, 2:]) / 2
    half = (box[:, 2:] - box[:, :2]).amax(dim=1, keepdim=True) / 2
    rois = torch.cat(
        [torch.arange(n, dtype=torch.float32).view(-1, 1), centre - half, centre + half], 1
    )
    return roi_align(
        masked, rois, output_size=size, spatial_scale=1.0, sampling_ratio=2, aligned=True
    )


def _resolve_encoder(encoder: nn.Module | str | Path) -> nn.Module:
    if isinstance(encoder, nn.Module):
        return encoder.eval().requires_grad_(False)
    from sir_pyg.encoders import load_encoder
    from sir_pyg.encoders.inference import for_inference

    # A loaded checkpoint is ours to optimise: BatchNorms folded, channels-last weights.
    return for_inference(load_encoder(encoder))


class AddCropFeatures(EncodedViewTransform):
    """Adds ``x_crop [N, D]``: :func:`extract_crops` encoded by a frozen encoder.

    Args:
        encoder: an ``nn.Module`` mapping ``[B, 3, S, S]`` to ``[B, D]`` (used as given, put
            in ``eval()`` mode), or the path of a checkpoint written by
            :func:`sir_pyg.encoders.save_encoder` (loaded with ``torch.load(weights_only=True)``
            and made an inference copy: :func:`sir_pyg.encoders.inference.for_inference`).
        crop_size: crop side ``S``. (default: ``64``)
        dilation: mask dilation in pixels. (default: ``2``)
    """

    requires = ("mask", "rgb")
    field = "x_crop"

    def __init__(
        self, encoder: nn.Module | str | Path, crop_size: int = 64, dilation: int = 2
    ) -> None:
        self.encoder = _resolve_encoder(encoder)
        self.crop_size = crop_size
        self.dilation = dilation

    def inputs(self, view: Data, camera: str) -> Tensor:
        crops = extract_crops(view.rgb, view.mask, self.crop_size, self.dilation)
        return crops.contiguous(memory_format=torch.channels_last)

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.encoder.__class__.__name__}, "
            f"crop_size={self.crop_size}, dilation={self.dilation})"
        )
