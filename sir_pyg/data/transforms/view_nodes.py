"""The per-view node set passed between the scene-graph transforms."""

from __future__ import annotations

import copy
from typing import Any

from torch import Tensor


class ViewNodes(dict[str, Any]):
    """One camera's node set between :class:`~sir_pyg.data.transforms.ExtractInstances`
    and the graph builders: a ``dict`` of fields with attribute access (``view.mask`` and
    ``view["mask"]`` are the same entry), like a :class:`~torch_geometric.data.Data`
    without its bookkeeping.

    The intermediate stages set a dozen fields per view and frame; on a
    :class:`~torch_geometric.data.Data` each assignment or ``key in data`` goes through
    its storage, attribute cache and key bookkeeping, which costs several times the work
    of the label and box stages themselves. The graph builders turn these into ``Data``.

    :func:`copy.copy` gives a shallow copy of the same type (the transforms assign into
    copies and never touch their input), :meth:`clone` a deep one. :attr:`num_nodes` is
    the length of ``instance``.
    """

    __slots__ = ()

    def __getattr__(self, key: str) -> Any:
        try:
            return self[key]
        except KeyError:
            raise AttributeError(
                f"{type(self).__name__} has no field {key!r} (fields: {sorted(self)})"
            ) from None

    def __setattr__(self, key: str, value: Any) -> None:
        self[key] = value

    def __delattr__(self, key: str) -> None:
        try:
            del self[key]
        except KeyError:
            raise AttributeError(key) from None

    def __copy__(self) -> ViewNodes:
        return type(self)(self)

    def clone(self) -> ViewNodes:
        """A deep copy: tensors cloned, lists copied (as :meth:`Data.clone`)."""
        return type(self)({k: _clone(v) for k, v in self.items()})

    @property
    def num_nodes(self) -> int:
        """Number of nodes (instances) of the view."""
        return len(self["instance"])

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={_describe(v)}" for k, v in self.items())
        return f"{type(self).__name__}({fields})"


def _clone(value: Any) -> Any:
    if isinstance(value, Tensor):
        return value.clone()
    return copy.deepcopy(value)


def _describe(value: Any) -> str:
    if isinstance(value, Tensor):
        return str(list(value.shape))
    if isinstance(value, (list, tuple)):
        return f"[{len(value)}]"
    return repr(value)
