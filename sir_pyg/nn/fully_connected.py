"""Exact detection of batches of fully connected graphs, and their dense layout.

Scene graphs are small complete digraphs without self loops, batched by PyG into one
block-diagonal ``edge_index``. :func:`fully_connected_layout` recognises exactly that
structure from ``edge_index`` alone (no ``batch`` vector needed, any edge order) and returns
a :class:`FullyConnectedLayout` that maps nodes and edges to padded dense tensors. Graphs are
grouped into *buckets* of similar size so mixed sizes waste little padding.

Detection is exact: it returns ``None`` for any graph that is not a disjoint union of
complete digraphs over contiguous node ranges (self loops, duplicate or missing edges,
interleaved node ranges). Its cost is a few ``O(E)`` passes, small next to one attention
layer's ``O(E · heads · channels)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class DenseBucket:
    """Graphs of one padded size ``size``, laid out as ``[num_graphs, size, ...]``.

    Attributes:
        size: padded node count of every graph in the bucket.
        node_index: ``[num_graphs * size]`` long; the global node id at each dense slot, or
            ``N`` (one past the last node) for padding, so ``cat([x, zeros(1, F)])[index]``
            gathers with zero padding.
        valid: ``[num_graphs, size]`` bool; ``True`` at real (non-padding) slots.
        edge_id: ``[E_b]`` long; global ids of the edges inside this bucket.
        edge_slot: ``[E_b]`` long; flat slot ``(g * size + i) * size + j`` of each such edge,
            ``i`` the local target and ``j`` the local source.
    """

    size: int
    node_index: Tensor
    valid: Tensor
    edge_id: Tensor
    edge_slot: Tensor

    @property
    def num_graphs(self) -> int:
        return int(self.valid.size(0))


@dataclass(frozen=True)
class FullyConnectedLayout:
    """Dense layout of a batch of complete digraphs (see :func:`fully_connected_layout`).

    Attributes:
        num_nodes: total node count ``N``.
        num_edges: total edge count ``E``.
        graph_size: ``[B]`` long node count per graph, in node order.
        buckets: the :class:`DenseBucket` groups covering every graph exactly once.
        max_graph_size: node count of the largest graph (checked against
            :attr:`~sir_pyg.nn.SparseGATv2.dense_max_nodes`).
    """

    num_nodes: int
    num_edges: int
    graph_size: Tensor
    buckets: tuple[DenseBucket, ...]
    max_graph_size: int

    @property
    def num_graphs(self) -> int:
        return int(self.graph_size.numel())

    @property
    def num_pairs(self) -> int:
        """Ordered node pairs (padding included) the dense layout computes: ``sum G n^2``
        over the buckets."""
        return sum(b.num_graphs * b.size * b.size for b in self.buckets)

    @property
    def padding_fraction(self) -> float:
        """Share of dense node slots that are padding (0 for equal sizes)."""
        slots = sum(b.valid.numel() for b in self.buckets)
        return 1.0 - self.num_nodes / max(slots, 1)


def fully_connected_layout(
    edge_index: Tensor,
    num_nodes: int,
    bucket_multiple: int = 4,
) -> FullyConnectedLayout | None:
    r"""Return the dense layout if ``edge_index`` is a batch of complete digraphs, else ``None``.

    A batch qualifies when its nodes split into contiguous ranges
    :math:`[s_g, e_g]` such that the edge set is exactly
    :math:`\{(j, i) : s_g \le i, j \le e_g,\ i \ne j\}` (every ordered pair, no self loops,
    no duplicates). Isolated nodes count as one-node graphs. Edge order is arbitrary.

    Args:
        edge_index: ``[2, E]`` long, ``edge_index[0]`` source, ``edge_index[1]`` target.
        num_nodes: number of nodes ``N``.
        bucket_multiple: graphs are grouped by size rounded up to this multiple
            (``1`` = exact sizes, no padding at all). (default: ``4``)
    """
    if edge_index.dim() != 2 or edge_index.size(0) != 2 or num_nodes <= 0:
        return None
    if bucket_multiple < 1:
        raise ValueError(f"`bucket_multiple` must be >= 1, got {bucket_multiple}")
    device = edge_index.device
    src, dst = edge_index[0], edge_index[1]
    num_edges = int(src.numel())
    arange = torch.arange(num_nodes, device=device)
    if num_edges > 0:
        if int(src.min()) < 0 or int(torch.maximum(src, dst).max()) >= num_nodes:
            return None
        if bool((src == dst).any()):
            return None
    # Each node's block is [min, max] over itself and its out-neighbours.
    start = arange.scatter_reduce(0, src, dst, reduce="amin", include_self=True)
    end = arange.scatter_reduce(0, src, dst, reduce="amax", include_self=True)
    size = end - start + 1
    out_degree = torch.bincount(src, minlength=num_nodes)
    if bool((out_degree != size - 1).any()):
        return None
    if num_edges > 0:
        # Every edge stays inside one block, and both ends agree on the block.
        if bool((start[src] != start[dst]).any()) or bool((end[src] != end[dst]).any()):
            return None
        # Out-neighbours are distinct: count each (source, local target) slot at most once.
        max_size = int(size.max())
        slot = src * max_size + (dst - start[src])
        if int(torch.bincount(slot, minlength=num_nodes * max_size).max()) > 1:
            return None
    # Blocks must tile [0, N): node i starts a block iff start[i] == i, and each block's
    # members all report that start.
    is_first = start == arange
    if bool((start[start] != start).any()) or bool((end[start] != end).any()):
        return None
    firsts = arange[is_first]
    graph_size = size[firsts]
    if int(graph_size.sum()) != num_nodes:
        return None
    return _build_layout(edge_index, num_nodes, firsts, graph_size, start, bucket_multiple)


def _build_layout(
    edge_index: Tensor,
    num_nodes: int,
    firsts: Tensor,
    graph_size: Tensor,
    start: Tensor,
    bucket_multiple: int,
) -> FullyConnectedLayout:
    device = edge_index.device
    num_graphs = int(graph_size.numel())
    node_graph = torch.repeat_interleave(torch.arange(num_graphs, device=device), graph_size)
    local = torch.arange(num_nodes, device=device) - start
    padded = (graph_size + bucket_multiple - 1) // bucket_multiple * bucket_multiple
    src, dst = edge_index[0], edge_index[1]
    edge_graph = node_graph[src]

    buckets = []
    for bucket_size in torch.unique(padded).tolist():
        graphs = (padded == bucket_size).nonzero().view(-1)
        count = int(graphs.numel())
        # Slot of each graph inside the bucket (or -1 when not in it).
        position = torch.full((num_graphs,), -1, dtype=torch.long, device=device)
        position[graphs] = torch.arange(count, device=device)
        slots = torch.arange(bucket_size, device=device)
        valid = slots.view(1, -1) < graph_size[graphs].view(-1, 1)
        node_index = firsts[graphs].view(-1, 1) + slots.view(1, -1)
        node_index = torch.where(valid, node_index, torch.full_like(node_index, num_nodes))
        in_bucket = position[edge_graph] >= 0
        edge_id = in_bucket.nonzero().view(-1)
        g = position[edge_graph[edge_id]]
        i = local[dst[edge_id]]
        j = local[src[edge_id]]
        edge_slot = (g * bucket_size + i) * bucket_size + j
        buckets.append(
            DenseBucket(
                size=int(bucket_size),
                node_index=node_index.view(-1),
                valid=valid,
                edge_id=edge_id,
                edge_slot=edge_slot,
            )
        )
    return FullyConnectedLayout(
        num_nodes=num_nodes,
        num_edges=int(edge_index.size(1)),
        graph_size=graph_size,
        buckets=tuple(buckets),
        max_graph_size=int(graph_size.max()),
    )
