"""Run several observation transforms and merge their ``Data`` outputs (baselines)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch_geometric.data import Data
from torch_geometric.transforms import BaseTransform


class MergeObservations(BaseTransform):
    """Applies each transform to the same observation and merges the resulting ``Data``
    objects' fields into one (e.g. ``image`` and ``points`` for the image + point-cloud
    baseline). Two transforms writing the same field is an error.

    Args:
        transforms: transforms from an observation to ``Data``.
    """

    def __init__(self, transforms: Sequence[BaseTransform]) -> None:
        if not transforms:
            raise ValueError("MergeObservations needs at least one transform")
        self.transforms = list(transforms)

    def forward(self, data: Any) -> Data:
        out = Data()
        for t in self.transforms:
            part = t(data)
            if not isinstance(part, Data):
                raise TypeError(f"{t!r} returned {type(part).__name__}, expected Data")
            for key, value in part.items():
                if key in out:
                    raise ValueError(f"MergeObservations: field {key!r} written by two transforms")
                out[key] = value
        return out

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.transforms})"
