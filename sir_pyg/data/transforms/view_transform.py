"""Base class of the per-view feature transforms."""

from __future__ import annotations

import copy
from abc import abstractmethod

from torch_geometric.data import Data
from torch_geometric.transforms import BaseTransform

from sir_pyg.data.transforms.extract_instances import Views


class ViewTransform(BaseTransform):
    """A transform applied to every view of a sample (``dict`` camera → ``Data``).

    Subclasses implement :meth:`transform_view`, which receives a shallow copy of the
    view (assigning new fields never touches the caller's data) and returns it.
    """

    #: Fields a subclass needs from :class:`~sir_pyg.data.transforms.ExtractInstances`.
    requires: tuple[str, ...] = ("mask",)

    def forward(self, data: Views) -> Views:
        if not isinstance(data, dict) or not all(isinstance(v, Data) for v in data.values()):
            raise TypeError(
                f"{self.__class__.__name__} expects the per-view dict made by ExtractInstances, "
                f"got {type(data).__name__}"
            )
        out: Views = {}
        for cam, view in data.items():
            missing = [key for key in self.requires if key not in view]
            if missing:
                raise ValueError(
                    f"{self.__class__.__name__}: view {cam!r} lacks {missing}; run "
                    f"ExtractInstances first and keep it before the graph builder"
                )
            out[cam] = self.transform_view(copy.copy(view), cam)
        return out

    @abstractmethod
    def transform_view(self, view: Data, camera: str) -> Data:
        """Add this transform's fields to ``view`` (a shallow copy) and return it."""
