"""Label modality: one-hot label per node over a configurable vocabulary."""

from __future__ import annotations

import torch

from sir_pyg import constants as c
from sir_pyg.data.transforms.extract_instances import Views
from sir_pyg.data.transforms.view_nodes import ViewNodes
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

    def transform_view(self, view: ViewNodes, camera: str) -> ViewNodes:
        try:
            label = torch.tensor(self.vocabulary.indices(view[c.NAMES]), dtype=torch.long)
        except KeyError as err:
            raise ValueError(f"camera {camera!r}: {err.args[0]}") from None
        view[c.LABEL] = label
        view.x_label = self._one_hot[label]
        return view

    def forward_many(self, samples: list[Views]) -> list[Views]:
        """All views of many samples with one label lookup and one one-hot gather."""
        copies = [self._copies(sample) for sample in samples]
        views = [view for sample in copies for view in sample.values()]
        names = [name for view in views for name in view[c.NAMES]]
        try:
            index = self.vocabulary.indices(names)
        except KeyError:  # find the view, to name its camera
            return [self(sample) for sample in samples]
        label = torch.tensor(index, dtype=torch.long)
        sizes = [len(view[c.NAMES]) for view in views]
        for view, lab, hot in zip(views, label.split(sizes), self._one_hot[label].split(sizes)):
            view[c.LABEL] = lab.clone()  # its own storage: it goes into the graph
            view.x_label = hot
        return copies

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.vocabulary!r})"
