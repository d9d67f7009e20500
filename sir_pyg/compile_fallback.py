"""The warning given once when a ``torch.compile``'d inference path fails (no C++
compiler, an unsupported op) and its owner goes back to eager execution."""

from __future__ import annotations

import warnings

__all__ = ["warn_compile_failed"]


def warn_compile_failed(owner: str, what: str, fallback: str, err: Exception) -> None:
    """Warn (``RuntimeWarning``) that ``owner``'s compiled ``what`` failed with ``err`` and
    that it continues with ``fallback`` (e.g. ``"sampling eagerly"``)."""
    first = str(err).splitlines()[0][:200] if str(err) else ""
    warnings.warn(
        f"{owner}: the compiled {what} failed ({type(err).__name__}: {first}); {fallback}",
        RuntimeWarning,
        stacklevel=3,
    )
