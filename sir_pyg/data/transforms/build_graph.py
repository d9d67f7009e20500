"""Graph builders: per-view node sets → Split-View graphs or one Fusion Graph."""

from __future__ import annotations

import functools
import itertools
from collections.abc import Iterable, Sequence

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
    set_fields,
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


def _cat(tensors: list[Tensor], dim: int = 0) -> Tensor:
    """``torch.cat`` that returns a lone tensor as it is (no copy)."""
    return tensors[0] if len(tensors) == 1 else torch.cat(tensors, dim=dim)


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
                items = {
                    c.X: x,
                    c.EDGE_INDEX: fully_connected_edge_index(n),
                    c.EDGE_ATTR: attr,
                    c.LABEL: view[c.LABEL] if c.LABEL in view else torch.full((n,), -1),
                    c.NAMES: list(view[c.NAMES]),
                    c.RELEVANT: view.relevant,
                    c.K: k_view,
                }
                if c.POS in view:
                    items[c.POS] = view[c.POS]
                g = set_fields(Data(), items)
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
        return self.forward_many([data])[0]

    def forward_many(self, samples: list[Views]) -> list[Data]:
        """:meth:`forward` of many samples with the same cameras, all frames' nodes handled
        together: one sort for the node order, one scatter per view and field, one gather
        for the edge features (samples with other cameras are built one by one). Each
        output owns its storage."""
        if not samples:
            return []
        cams = list(samples[0])
        if any(list(sample) != cams for sample in samples[1:]):
            return [self.forward_many([sample])[0] for sample in samples]
        for sample in samples:
            for cam in cams:
                _check_fields(sample[cam], cam, self.modalities)
        frames, v = len(samples), len(cams)
        for sample in samples:
            if all(sample[cam].instance.numel() == 0 for cam in cams):
                raise ValueError(f"no object is visible in any of the cameras {cams}")
        # Per camera, the views of every frame in a row, and their instance ids.
        views = [[sample[cam] for sample in samples] for cam in cams]
        instance = [[view.instance.long() for view in row] for row in views]
        # One key per (frame, instance): the sorted unique keys are the nodes of all frames,
        # frame by frame and, within a frame, by instance id (the order of `forward`).
        if frames == 1:  # keys are the instance ids
            key = [row[0] for row in instance]
            ids = torch.unique(_cat(key))
            size_list = [int(ids.numel())]
        else:
            flat = torch.cat([i for row in instance for i in row])
            low = int(flat.min())
            span = int(flat.max()) - low + 1
            key = [torch.cat([i + (f * span - low) for f, i in enumerate(row)]) for row in instance]
            ids = torch.unique(torch.cat(key))
            ends = torch.searchsorted(ids, torch.arange(1, frames + 1) * span).tolist()
            size_list = [b - a for a, b in zip([0, *ends[:-1]], ends)]
        n = int(ids.numel())
        slot = [torch.searchsorted(ids, k) for k in key]
        present = torch.zeros(n, v, dtype=torch.bool)
        for j, s in enumerate(slot):
            present[s, j] = True
        # The name, relevance and label of a node: from the last camera that sees it.
        names: list[str | None] = [None] * n
        relevant = torch.zeros(n, dtype=torch.bool)
        label = torch.full((n,), -1, dtype=torch.long)
        for row, s in zip(views, slot):
            for i, name in zip(s.tolist(), itertools.chain.from_iterable(w[c.NAMES] for w in row)):
                names[i] = name
            relevant[s] = _cat([w.relevant for w in row])
            labelled = [c.LABEL in w for w in row]
            if all(labelled):
                label[s] = _cat([w[c.LABEL] for w in row])
            elif any(labelled):
                seen = torch.cat(
                    [torch.full((w.instance.numel(),), has) for w, has in zip(row, labelled)]
                )
                label[s[seen]] = _cat([w[c.LABEL] for w, has in zip(row, labelled) if has])
        parts: list[Tensor] = []
        if "label" in self.modalities:
            width = samples[0][cams[0]].x_label.size(1)
            onehot = torch.zeros(n, width)
            for row, s in zip(views, slot):
                onehot[s] = _cat([w.x_label for w in row])
            parts.append(onehot)
        per_view = [m for m in self.modalities if m != "label"]
        for j, (row, s) in enumerate(zip(views, slot)):
            parts.append(present[:, j : j + 1].float())
            for m in per_view:
                feat = _cat([w[_FIELD[m]] for w in row])
                block = torch.zeros(n, feat.size(1))
                block[s] = feat.float()
                parts.append(block)
        x = torch.cat(parts, dim=1)
        # Every frame's fully connected edges, as global node indices.
        local = [fully_connected_edge_index(m) for m in size_list]
        num_edges = [int(e.size(1)) for e in local]
        offsets = itertools.accumulate(size_list[:-1], initial=0)
        src, dst = _cat([e + o if o else e for e, o in zip(local, offsets)], dim=1)
        pos: Tensor | None = None
        if "points" in self.modalities:
            pos = torch.zeros(n, 3)
            for row, s in zip(views, slot):
                pos[s] += _cat([w[c.POS] for w in row])
            pos = pos / present.sum(1, keepdim=True).clamp_min(1)
            edge_attr = (pos[src] - pos[dst]).norm(dim=-1, keepdim=True).float()
        elif "box" in self.modalities:
            cols = []
            for j, (row, s) in enumerate(zip(views, slot)):
                centre = torch.zeros(n, 2)
                centre[s] = _cat([w.box_centre for w in row])
                both = (present[src, j] & present[dst, j]).float().view(-1, 1)
                cols += [
                    (centre[src] - centre[dst]).norm(dim=-1, keepdim=True).float() * both,
                    both,
                ]
            edge_attr = torch.cat(cols, dim=1)
        else:
            edge_attr = torch.ones(src.numel(), 1)
        if frames == 1:
            k = relevant.sum().clamp_min(1).view(1).long()
        else:
            k = (
                torch.zeros(frames, dtype=torch.long)
                .index_add_(0, ids // span, relevant.long())
                .clamp_min_(1)
            )
        fields = [x, edge_attr, label, relevant, present, pos]
        splits = [size_list, num_edges, size_list, size_list, size_list, size_list]
        if frames == 1:  # fresh tensors of this frame only
            per_frame: Iterable[Sequence[Tensor | None]] = [fields]
        else:  # clones, so that no output keeps the whole batch's storage alive (or pickles it)
            per_frame = zip(
                *(
                    [t.clone() for t in f.split(m)] if f is not None else [None] * frames
                    for f, m in zip(fields, splits, strict=True)
                )
            )
        out: list[Data] = []
        start = 0
        for f, (x_f, attr_f, label_f, relevant_f, present_f, pos_f) in enumerate(per_frame):
            count = size_list[f]
            # In the field order of a single-frame build.
            items: dict[str, object] = {c.X: x_f, c.EDGE_INDEX: local[f]}
            if pos_f is not None:
                items[c.POS] = pos_f
            items.update(
                {
                    c.EDGE_ATTR: attr_f,
                    c.LABEL: label_f,
                    c.NAMES: [str(name) for name in names[start : start + count]],
                    c.RELEVANT: relevant_f,
                    c.K: k[f : f + 1].clone() if frames > 1 else k,
                    "present": present_f,
                }
            )
            g = set_fields(Data(), items)
            start += count
            out.append(validate_scene_graph(g, where="fusion graph") if self.validate else g)
        return out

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
