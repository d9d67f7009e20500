"""Input checks shared by the graph ops.

Each check raises ``ValueError`` (``TypeError`` for a value that is not a tensor) with a
message that names the offending argument and what was wrong with it. Checks that need a
host sync (``.item()``) are skipped while ``torch.compile`` traces, so compiled graphs have
no breaks; eager calls always check.
"""

from __future__ import annotations

from collections.abc import Collection

import torch
from torch import Tensor


def tracing() -> bool:
    """``True`` while torch.compile / torch.jit traces (data-dependent checks are skipped)."""
    return bool(torch.compiler.is_compiling() or torch.jit.is_tracing())


def check_tensor(name: str, value: object) -> Tensor:
    """Return ``value`` if it is a tensor; else raise ``TypeError`` naming it."""
    if not isinstance(value, Tensor):
        raise TypeError(f"`{name}` must be a torch.Tensor, got {type(value).__name__}")
    return value


def check_not_meta(name: str, tensor: Tensor) -> None:
    """Raise if ``tensor`` is a meta tensor (a shape without data): the checks and the
    layout detection read values, which a meta tensor does not have. Skipped while
    compiling (the tracer's fake tensors stand in for real ones)."""
    if not tracing() and tensor.is_meta:
        raise ValueError(
            f"`{name}` is a meta tensor (shape {list(tensor.shape)}, no data); its values are "
            "read, so it must be on a real device (cpu, cuda, ...)"
        )


def allowed_dtypes(dtype: torch.dtype, device: torch.device) -> tuple[torch.dtype, ...]:
    """The floating dtypes an input of a module with parameters of ``dtype`` on ``device``
    may have: the parameters' own, and autocast's where autocast is on for that device
    (its ops hand the next module their lower-precision outputs)."""
    try:
        enabled = torch.is_autocast_enabled(device.type)
    except RuntimeError:  # a device type without autocast (e.g. meta)
        enabled = False
    if enabled:
        low = torch.get_autocast_dtype(device.type)
        if low != dtype:
            return (dtype, low)
    return (dtype,)


def check_dtype(name: str, tensor: Tensor, expected: Collection[torch.dtype], why: str) -> None:
    """Raise unless ``tensor.dtype`` is one of ``expected`` (``why``: whose dtype that is)."""
    if tensor.dtype not in expected:
        want = " or ".join(str(d) for d in expected)
        raise ValueError(f"`{name}` has dtype {tensor.dtype}, expected {want} ({why})")


def check_device(name: str, tensor: Tensor, expected: torch.device, why: str) -> None:
    """Raise unless ``tensor`` is on ``expected`` (``why``: whose device that is)."""
    if tensor.device != expected:
        raise ValueError(f"`{name}` is on device {tensor.device}, expected {expected} ({why})")


def check_shape(name: str, tensor: Tensor, shape: tuple[int | None, ...]) -> None:
    """Raise unless ``tensor`` has ``len(shape)`` dims matching ``shape`` (``None`` = any)."""
    ok = tensor.dim() == len(shape) and all(
        want is None or got == want for got, want in zip(tensor.shape, shape)
    )
    if not ok:
        pretty = ", ".join("*" if s is None else str(s) for s in shape)
        raise ValueError(f"`{name}` must have shape [{pretty}], got {list(tensor.shape)}")


def check_finite(name: str, tensor: Tensor) -> None:
    """Raise if ``tensor`` holds NaN or +-inf (skipped while compiling)."""
    if tracing() or not tensor.is_floating_point():
        return
    bad = ~torch.isfinite(tensor)
    if bool(bad.any()):
        where = bad.nonzero()[0].tolist()
        raise ValueError(
            f"`{name}` contains {int(bad.sum())} non-finite value(s) (NaN or inf), "
            f"first at index {where}"
        )


def check_range(name: str, tensor: Tensor, low: float | None, high: float | None) -> None:
    """Raise unless ``low <= tensor <= high`` elementwise (skipped while compiling)."""
    if tracing() or tensor.numel() == 0:
        return
    if low is not None and bool((tensor < low).any()):
        raise ValueError(f"`{name}` must be >= {low}, got min {float(tensor.min()):.6g}")
    if high is not None and bool((tensor > high).any()):
        raise ValueError(f"`{name}` must be <= {high}, got max {float(tensor.max()):.6g}")


def check_batch(name: str, batch: Tensor, num_nodes: int) -> int:
    """Validate a PyG batch vector for ``num_nodes`` nodes and return the number of graphs.

    The vector must be 1-D long, of length ``num_nodes``, sorted, start at 0, and leave no
    graph empty (an empty graph has no nodes to score, keep or pool).
    """
    if batch.dtype != torch.long:
        raise ValueError(f"`{name}` must be a long tensor, got {batch.dtype}")
    if batch.dim() != 1 or batch.numel() != num_nodes:
        raise ValueError(
            f"`{name}` must have shape [{num_nodes}] (one graph id per node), "
            f"got {list(batch.shape)}"
        )
    if num_nodes == 0:
        raise ValueError(f"`{name}` is empty: a batch needs at least one graph with one node")
    if tracing():
        return -1
    if int(batch[0]) != 0 or bool((batch[1:] < batch[:-1]).any()):
        raise ValueError(f"`{name}` must be sorted and start at 0 (PyG batch vector)")
    steps = batch[1:] - batch[:-1]
    if bool((steps > 1).any()):
        missing = int(batch[:-1][steps > 1][0]) + 1
        raise ValueError(f"`{name}` skips graph {missing}: every graph needs at least one node")
    return int(batch[-1]) + 1
