"""Label modality: one-hot label per node over a configurable vocabulary."""

from __future__ import annotations

import torch
from torch_geometric.data import Data

from sir_pyg import constants as c
from sir_pyg.data.transforms.view_transform import ViewTransform
from sir_pyg.data.vocabulary import LabelVocabulary


class AddLabelFeatures(ViewTransform):
    """Adds ``label [N]`` (vocabulary index) and ``x_label [N, V]`` (one-hot, float32).

    Args:
        vocabulary: the :class:`~sir_pyg.data.vocabulary.LabelVocabulary`; an instance
            name it does not know raises unless the vocabulary has an ``other`` class.
    """

    requires = ("mask", c.NAMES)

    def __init__(self, vocabulary: LabelVocabulary) -> None:
        self.vocabulary = vocabulary
        self._one_hot = torch.eye(len(vocabulary))  # rows indexed by label (a copy each time)

    def transform_view(self, view: Data, camera: str) -> Data:
        try:
            label = torch.tensor(self.vocabulary.indices(view[c.NAMES]), dtype=torch.long)
        except KeyError as err:
            raise ValueError(f"camera {camera!r}: {err.args[0]}") from None
        view[c.LABEL] = label
        view.x_label = self._one_hot[label]
        return view

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.vocabulary!r})"
