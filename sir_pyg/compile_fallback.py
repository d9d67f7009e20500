"""``torch.compile``'d inference paths that fall back instead of failing: the settings to
try in order (Inductor's C++ wrapper first on CPU, then the plain settings), then eager
execution, with a warning at each step."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

__all__ = [
    "CompileGaveUpError",
    "FallbackCompiled",
    "compile_attempts",
    "on_cpu",
    "warn_compile_failed",
]

_WITHOUT_CPP_WRAPPER = "compiling it without the C++ wrapper"


def warn_compile_failed(owner: str, what: str, fallback: str, err: Exception) -> None:
    """Warn (``RuntimeWarning``) that ``owner``'s compiled ``what`` failed with ``err`` and
    that it continues with ``fallback`` (e.g. ``"sampling eagerly"``)."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    first = lines[0] if lines else ""
    if first.endswith(":") and len(lines) > 1:  # "backend='inductor' raised:" + the cause
        first = f"{first} {lines[1]}"
    first = first[:200]
    warnings.warn(
        f"{owner}: the compiled {what} failed ({type(err).__name__}: {first}); {fallback}",
        RuntimeWarning,
        stacklevel=3,
    )


def on_cpu(module: nn.Module) -> bool:
    """Whether every parameter and buffer of ``module`` is on the CPU."""
    tensors = [*module.parameters(), *module.buffers()]
    return all(t.device.type == "cpu" for t in tensors)


def compile_attempts(
    base: dict[str, Any], options: dict[str, Any], cpp_wrapper: bool | None, cpu: bool
) -> list[dict[str, Any]]:
    """The :func:`torch.compile` keyword sets to try in order: ``base`` updated by
    ``options``; preceded by the same with Inductor's ``cpp_wrapper`` (the compiled graph
    calls its kernels from C++, not Python: less per-call overhead for small graphs) when
    ``cpp_wrapper`` is ``True``, or when it is ``None`` and the module is on the CPU
    (``cpu``) with the Inductor backend and no ``mode`` (which excludes ``options``)."""
    kwargs = {**base, **options}
    if cpp_wrapper is None:
        cpp_wrapper = (
            cpu and kwargs.get("backend", "inductor") == "inductor" and "mode" not in kwargs
        )
    if not cpp_wrapper:
        return [kwargs]
    inductor = dict(kwargs.get("options") or {})
    return [{**kwargs, "options": {**inductor, "cpp_wrapper": True}}, kwargs]


def _cpp_wrapper(kwargs: dict[str, Any]) -> bool:
    return bool((kwargs.get("options") or {}).get("cpp_wrapper"))


class CompileGaveUpError(RuntimeError):
    """Every compile setting of a :class:`FallbackCompiled` failed: run eagerly."""


class FallbackCompiled:
    """``fn`` compiled with the first of ``attempts`` (:func:`compile_attempts`); a call
    that fails recompiles with the next setting and retries, warning once per step, and
    raises :class:`CompileGaveUpError` (after warning ``"{eager}"``) when none is left, so the
    owner runs ``fn`` eagerly from then on.

    Args:
        fn: the function to compile.
        attempts: :func:`torch.compile` keyword sets, tried in order.
        owner: the owner's name for the warnings (e.g. ``"DiffusionHead"``).
        what: what is compiled, for the warnings (e.g. ``"sampler"``).
        eager: the last warning's fallback (e.g. ``"sampling eagerly"``).
    """

    def __init__(
        self,
        fn: Callable[..., Any],
        attempts: list[dict[str, Any]],
        owner: str,
        what: str,
        eager: str,
    ) -> None:
        if not attempts:
            raise ValueError("FallbackCompiled needs at least one set of compile settings")
        self.fn, self.attempts = fn, attempts
        self.owner, self.what, self.eager = owner, what, eager
        self.index = 0
        self.compiled = torch.compile(fn, **attempts[0])

    @property
    def settings(self) -> dict[str, Any]:
        """The compile settings in effect."""
        return self.attempts[self.index]

    def __call__(self, *args: Any) -> Any:
        while True:
            try:
                return self.compiled(*args)
            except Exception as err:
                self.index += 1
                if self.index >= len(self.attempts):
                    warn_compile_failed(self.owner, self.what, self.eager, err)
                    raise CompileGaveUpError(f"{self.owner}: no compile setting worked") from err
                failed, settings = self.attempts[self.index - 1], self.settings
                step = (
                    _WITHOUT_CPP_WRAPPER
                    if _cpp_wrapper(failed) and not _cpp_wrapper(settings)
                    else f"compiling it with {settings}"
                )
                warn_compile_failed(self.owner, self.what, step, err)
                self.compiled = torch.compile(self.fn, **settings)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.owner}.{self.what}, settings={self.settings})"
