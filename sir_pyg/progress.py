"""One progress bar for the package's long loops (demo collection, the scene-graph cache
build, rollouts): tqdm on stderr when it is installed, a bar that draws nothing otherwise."""

from __future__ import annotations

import sys
from typing import Any, Protocol

__all__ = ["ProgressBar", "progress_bar"]


class ProgressBar(Protocol):
    """What the loops use of a bar (a subset of tqdm's API)."""

    def update(self, n: int = 1) -> Any: ...

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> Any: ...

    def close(self) -> Any: ...


class _NoBar:
    """Stands in for tqdm when it is not installed: counts, draws nothing."""

    def __init__(self, total: int, initial: int) -> None:
        self.total, self.n = total, initial

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None: ...

    def close(self) -> None: ...

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.n}/{self.total})"


def progress_bar(
    total: int, desc: str, unit: str = "it", enabled: bool = True, initial: int = 0
) -> ProgressBar:
    """A bar on stderr counting ``initial .. total`` ``unit`` s, labelled ``desc``.

    Args:
        total: the count at the end.
        desc: the label before the bar (tests and logs find a bar by it).
        unit: what is counted. (default: ``"it"``)
        enabled: ``False`` draws nothing (the bar still counts). (default: ``True``)
        initial: the count at the start, e.g. work an earlier run finished. (default: ``0``)
    """
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency, but optional here
        return _NoBar(total, initial)
    bar: ProgressBar = tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit=unit,
        disable=not enabled,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    return bar
