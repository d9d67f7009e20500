"""Argument and input checks shared by the pre-trained node-feature encoders."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from sir_pyg.nn._validation import check_finite, check_shape, tracing

__all__ = [
    "check_images",
    "check_point_mask",
    "check_points",
    "check_positive_int",
    "check_widths",
]


RANGE_TOLERANCE = 1e-3


def check_positive_int(name: str, value: object) -> int:
    """Raise unless ``value`` is a positive ``int`` (``bool`` is refused); return it."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"`{name}` must be a positive int, got {value!r}")
    return value


def check_widths(name: str, widths: object) -> tuple[int, ...]:
    """Raise unless ``widths`` is a non-empty sequence of positive ints; return it as a tuple."""
    if isinstance(widths, (str, bytes)) or not isinstance(widths, Sequence) or not widths:
        raise ValueError(f"`{name}` must be a non-empty sequence of positive ints, got {widths!r}")
    for i, width in enumerate(widths):
        check_positive_int(f"{name}[{i}]", width)
    return tuple(int(w) for w in widths)


def check_images(name: str, images: Tensor, channels: int) -> None:
    """Raise unless ``images`` is a finite float ``[B, channels, H, W]`` batch in ``[0, 1]``
    (up to :data:`RANGE_TOLERANCE`; the range check is skipped while compiling)."""
    check_shape(name, images, (None, channels, None, None))
    if not images.is_floating_point():
        raise ValueError(f"`{name}` must be a floating-point tensor in [0, 1], got {images.dtype}")
    if tracing() or images.numel() == 0:
        return
    # One pass: min and max propagate NaN and show inf, so finite extremes mean all finite.
    lo, hi = torch.aminmax(images)
    low, high = float(lo), float(hi)
    if not (math.isfinite(low) and math.isfinite(high)):
        check_finite(name, images)  # the message names the count and the first index
    # A small tolerance: interpolation (roi_align, resize) may overshoot [0, 1] by rounding.
    if low < -RANGE_TOLERANCE or high > 1.0 + RANGE_TOLERANCE:
        raise ValueError(
            f"`{name}` must be in [0, 1] (e.g. a uint8 image divided by 255), "
            f"got values in [{low:.6g}, {high:.6g}]"
        )


def check_points(name: str, points: Tensor, channels: int | None) -> None:
    """Raise unless ``points`` is a float ``[B, P, channels]`` batch with ``P >= 1``."""
    check_shape(name, points, (None, None, channels))
    if not points.is_floating_point():
        raise ValueError(f"`{name}` must be a floating-point tensor, got {points.dtype}")
    if points.size(1) == 0:
        raise ValueError(f"`{name}` must hold at least one point per set, got {list(points.shape)}")


def check_point_mask(name: str, mask: Tensor | None, points: Tensor) -> Tensor | None:
    """Raise unless ``mask`` is ``None`` or a ``[B, P]`` bool mask of ``points`` that leaves no
    set empty (the emptiness check is skipped while compiling); return it."""
    if mask is None:
        return None
    check_shape(name, mask, (points.size(0), points.size(1)))
    if mask.dtype != torch.bool:
        raise ValueError(f"`{name}` must be a bool tensor (True = real point), got {mask.dtype}")
    if not tracing():
        empty = mask.sum(1) == 0
        if bool(empty.any()):
            first = int(empty.nonzero()[0])
            raise ValueError(f"`{name}` leaves point set {first} empty: every set needs a point")
    return mask
