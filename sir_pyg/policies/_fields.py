"""Reading one dense field (``image``, ``points``) from an observation batch."""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor
from torch_geometric.data.data import BaseData

from sir_pyg.policies.base import ObsBatch


def batch_field(obs: ObsBatch | Mapping[str, Tensor], key: str, who: str) -> Tensor:
    """``obs[key]`` from a PyG ``Data``/``Batch`` or a ``dict`` holding ``key``.

    Raises:
        KeyError: naming ``who`` (the encoder), the missing field and the fields present.
    """
    if isinstance(obs, BaseData):
        if key in obs:
            return obs[key]
        present = sorted(obs.keys())
    elif isinstance(obs, Mapping):
        if key in obs and isinstance(obs[key], Tensor):
            return obs[key]
        present = sorted(obs)
    else:
        raise TypeError(f"{who}: expected a Batch or a dict, got {type(obs).__name__}")
    raise KeyError(f"{who} needs the batch field `{key}`; the batch has {present}")
