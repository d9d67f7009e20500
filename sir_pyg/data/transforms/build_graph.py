"""Graph builders: per-view node sets → Split-View graphs or one Fusion Graph."""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence

import torch
from torch import Tensor
from torch_geometric.data import Data
from torch_geometric.transforms import BaseTransform
from torch_geometric.utils import to_dense_batch

from sir_pyg import constants as c
from sir_pyg.data.scene_graph import (
    BOX_FEATURES,
    MODALITY_ORDER,
    fully_connected_edge_index,
    validate_scene_graph,
)
from sir_pyg.data.transforms.extract_instances import Views
from sir_pyg.data.transforms.view_nodes import ViewNodes

_FIELD = {"label": "x_label", "box": "x_box", "crop": "x_crop", "points": "x_points"}


def _check_modalities(modalities: Sequence[str]) -> tuple[str, ...]:
    unknown = [m for m in modalities if m not in MODALITY_ORDER]
    if unknown or not modalities:
        raise ValueError(
            f"`modalities` must be a non-empty subset of {MODALITY_ORDER}, got {list(modalities)}"
        )
    return tuple(m for m in MODALITY_ORDER if m in modalities)


def _relevant_k(relevant: Tensor) -> Tensor:
    # The task-specific k: relevant nodes visible in this graph, at least 1 (top-k needs k >= 1).
    return relevant.sum().clamp_min(1).view(1).long()


def _distance_edges(points: Tensor, edge_index: Tensor) -> Tensor:
    return (points[edge_index[0]] - points[edge_index[1]]).norm(dim=-1, keepdim=True).float()


@functools.lru_cache(maxsize=64)
def _pair_index(num_nodes: int, width: int) -> Tensor:
    """Flat indices into a ``[width, width]`` matrix of the edges of
    :func:`~sir_pyg.data.scene_graph.fully_connected_edge_index` ``(num_nodes)``."""
    src, dst = fully_connected_edge_index(num_nodes)
    return src * width + dst


def _distance_edges_many(points: list[Tensor], sizes: list[int]) -> list[Tensor]:
    """:func:`_distance_edges` over the fully connected graphs of many views at once
    (padded pairwise differences, one gather); each result has its own storage."""
    if len(points) == 1:
        return [_distance_edges(points[0], fully_connected_edge_index(sizes[0]))]
    width = max(sizes)
    dense, _ = to_dense_batch(
        torch.cat(points), torch.arange(len(sizes)).repeat_interleave(torch.tensor(sizes))
    )
    dist = (dense.unsqueeze(2) - dense.unsqueeze(1)).norm(dim=-1).float().view(-1)
    edges = [n * (n - 1) for n in sizes]
    index = torch.cat([_pair_index(n, width) for n in sizes]) + torch.arange(
        0, len(sizes) * width * width, width * width
    ).repeat_interleave(torch.tensor(edges))
    return [part.clone() for part in dist[index].view(-1, 1).split(edges)]


def _relevant_k_many(relevant: list[Tensor], sizes: list[int]) -> list[Tensor]:
    """:func:`_relevant_k` of many views with one segment sum."""
    if len(relevant) == 1:
        return [_relevant_k(relevant[0])]
    view_of = torch.arange(len(sizes)).repeat_interleave(torch.tensor(sizes))
    counts = torch.zeros(len(sizes), dtype=torch.long).index_add_(
        0, view_of, torch.cat(relevant).long()
    )
    return list(counts.clamp_min_(1).view(-1, 1).unbind(0))


def _check_fields(view: ViewNodes | Data, camera: str, modalities: tuple[str, ...]) -> None:
    for m in modalities:
        if _FIELD[m] not in view:
            raise ValueError(
                f"view {camera!r} has no `{_FIELD[m]}`: add the {m!r} feature transform before "
                f"the graph builder"
            )


class BuildSplitViewGraphs(BaseTransform):
    """Per-view node sets → one scene graph per camera (Split-View).

    Node features ``x`` are the selected :obj:`modalities` concatenated in
    :data:`~sir_pyg.data.scene_graph.MODALITY_ORDER`. Edges are fully connected without
    self loops; ``edge_attr [E, 1]`` is the 3D distance between centroids when the
    ``points`` modality is used, the distance between normalised box centres when
    ``box`` is, and 1 otherwise (the paper's rule). ``k`` is the number of relevant nodes
    visible in the view (at least 1). A camera that sees no object raises (its graph would
    be empty); use :class:`BuildFusionGraph` to keep the other views' nodes.

    Args:
        modalities: subset of ``("label", "box", "crop", "points")``.
        validate: run :func:`~sir_pyg.data.scene_graph.validate_scene_graph` on every
            output (the builders construct the schema by design; tests turn it on).
            (default: ``False``)
    """

    def __init__(self, modalities: Sequence[str], validate: bool = False) -> None:
        self.modalities = _check_modalities(modalities)
        self.validate = validate

    def forward(self, data: Views) -> dict[str, Data]:
        return self.forward_many([data])[0]

    def forward_many(self, samples: list[Views]) -> list[dict[str, Data]]:
        """:meth:`forward` of many samples; the edge distances and ``k`` of all their
        views are computed together."""
        views: list[ViewNodes] = []
        sizes: list[int] = []
        for sample in samples:
            for cam, view in sample.items():
                _check_fields(view, cam, self.modalities)
                n = int(view.mask.size(0))
                if n == 0:
                    raise ValueError(
                        f"camera {cam!r} sees no object: its Split-View graph is empty"
                    )
                views.append(view)
                sizes.append(n)
        if "points" in self.modalities:
            edge_attr = _distance_edges_many([view[c.POS] for view in views], sizes)
        elif "box" in self.modalities:
            edge_attr = _distance_edges_many([view.box_centre for view in views], sizes)
        else:
            edge_attr = [torch.ones(n * (n - 1), 1) for n in sizes]
        k = _relevant_k_many([view.relevant for view in views], sizes)
        fields = [_FIELD[m] for m in self.modalities]
        out: list[dict[str, Data]] = []
        it = iter(zip(views, sizes, edge_attr, k))
        for sample in samples:
            graphs: dict[str, Data] = {}
            for cam, (view, n, attr, k_view) in zip(sample, itertools.islice(it, len(sample))):
                x = torch.cat([view[f] for f in fields], dim=1).float()
                # Item assignment: half the cost of Data's keyword/attribute path per field.
                g = Data()
                g[c.X] = x
                g[c.EDGE_INDEX] = fully_connected_edge_index(n)
                g[c.EDGE_ATTR] = attr
                g[c.LABEL] = view[c.LABEL] if c.LABEL in view else torch.full((n,), -1)
                g[c.NAMES] = list(view[c.NAMES])
                g[c.RELEVANT] = view.relevant
                g[c.K] = k_view
                if c.POS in view:
                    g[c.POS] = view[c.POS]
                graphs[cam] = (
                    validate_scene_graph(g, where=f"camera {cam!r}") if self.validate else g
                )
            out.append(graphs)
        return out

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(modalities={list(self.modalities)})"


class BuildFusionGraph(BaseTransform):
    """Per-view node sets → one Fusion Graph over the union of the views' instances.

    One node per instance seen by at least one view, ordered by instance id. Features:
    ``[label one-hot] | for each view: [presence flag, box (10), crop, points] | ...`` with
    zeros for a view that does not see the object (the label comes from whichever view
    sees it — unlike the authors' release, which zeroes it when the first view misses the
    object). ``pos`` is the mean of the per-view centroids over the views that see the
    object. ``edge_attr`` is the centroid distance ``[E, 1]`` with points; with boxes, per
    view the box-centre distance and a both-visible flag ``[E, 2V]``; else ones ``[E, 1]``.

    Args:
        modalities: subset of ``("label", "box", "crop", "points")``.
        validate: run :func:`~sir_pyg.data.scene_graph.validate_scene_graph` on every
            output (the builders construct the schema by design; tests turn it on).
            (default: ``False``)
    """

    def __init__(self, modalities: Sequence[str], validate: bool = False) -> None:
        self.modalities = _check_modalities(modalities)
        self.validate = validate

    def forward(self, data: Views) -> Data:
        cams = list(data)
        for cam in cams:
            _check_fields(data[cam], cam, self.modalities)
        ids = torch.unique(torch.cat([data[cam].instance for cam in cams]))
        n, v = int(ids.numel()), len(cams)
        if n == 0:
            raise ValueError(f"no object is visible in any of the cameras {cams}")
        slot = [torch.searchsorted(ids, data[cam].instance) for cam in cams]
        present = torch.zeros(n, v, dtype=torch.bool)
        for j, s in enumerate(slot):
            present[s, j] = True
        names: list[str | None] = [None] * n
        relevant = torch.zeros(n, dtype=torch.bool)
        label = torch.full((n,), -1, dtype=torch.long)
        for cam, s in zip(cams, slot):
            view = data[cam]
            for i, name in zip(s.tolist(), view[c.NAMES]):
                names[i] = name
            relevant[s] = view.relevant
            if c.LABEL in view:
                label[s] = view[c.LABEL]
        parts: list[Tensor] = []
        if "label" in self.modalities:
            width = data[cams[0]].x_label.size(1)
            onehot = torch.zeros(n, width)
            for cam, s in zip(cams, slot):
                onehot[s] = data[cam].x_label
            parts.append(onehot)
        per_view = [m for m in self.modalities if m != "label"]
        for j, (cam, s) in enumerate(zip(cams, slot)):
            view = data[cam]
            parts.append(present[:, j : j + 1].float())
            for m in per_view:
                feat = view[_FIELD[m]]
                block = torch.zeros(n, feat.size(1))
                block[s] = feat.float()
                parts.append(block)
        x = torch.cat(parts, dim=1)
        edge_index = fully_connected_edge_index(n)
        g = Data(x=x, edge_index=edge_index)
        if "points" in self.modalities:
            pos = torch.zeros(n, 3)
            for cam, s in zip(cams, slot):
                pos[s] += data[cam][c.POS]
            pos = pos / present.sum(1, keepdim=True).clamp_min(1)
            g[c.POS] = pos
            g.edge_attr = _distance_edges(pos, edge_index)
        elif "box" in self.modalities:
            cols = []
            for j, (cam, s) in enumerate(zip(cams, slot)):
                centre = torch.zeros(n, 2)
                centre[s] = data[cam].box_centre
                both = (present[edge_index[0], j] & present[edge_index[1], j]).float().view(-1, 1)
                cols += [_distance_edges(centre, edge_index) * both, both]
            g.edge_attr = torch.cat(cols, dim=1)
        else:
            g.edge_attr = torch.ones(edge_index.size(1), 1)
        g[c.LABEL] = label
        g[c.NAMES] = [str(name) for name in names]
        g[c.RELEVANT] = relevant
        g[c.K] = _relevant_k(relevant)
        g.present = present
        return validate_scene_graph(g, where="fusion graph") if self.validate else g

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(modalities={list(self.modalities)})"


def node_feature_dim(
    modalities: Sequence[str],
    num_labels: int = 0,
    crop_dim: int = 0,
    point_dim: int = 0,
    num_views: int = 1,
    fusion: bool = False,
) -> int:
    """Width of ``x`` for a modality selection (to size the model from the config)."""
    mods = _check_modalities(modalities)
    width = {"label": num_labels, "box": BOX_FEATURES, "crop": crop_dim, "points": point_dim}
    if not fusion:
        return sum(width[m] for m in mods)
    per_view = 1 + sum(width[m] for m in mods if m != "label")
    return (num_labels if "label" in mods else 0) + num_views * per_view


def edge_feature_dim(modalities: Sequence[str], num_views: int = 1, fusion: bool = False) -> int:
    """Width of ``edge_attr`` for a modality selection."""
    mods = _check_modalities(modalities)
    if fusion and "points" not in mods and "box" in mods:
        return 2 * num_views
    return 1
