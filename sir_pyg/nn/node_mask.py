r"""Node masks: which scene-graph nodes the sparsifier keeps, and their node weights.

The node scorer predicts a score :math:`\text{NS}(n) \in [0, 1]` per node. A node mask
selects nodes per graph (top-k, threshold, random, or all) and turns scores into node
weights

.. math::
    \text{NW}(n) = \begin{cases} \text{NS}(n) & n \text{ kept} \\ 0 & \text{otherwise,}
    \end{cases}

with a straight-through gradient :math:`\partial\,\text{NW}(n) / \partial\,\text{NS}(n) = 1`
for every node, kept or not (paper, "Differentiability": "we keep the gradient of NS(n) as
the gradient of NW(n)"). Everything is batched over a PyG ``batch`` vector: no Python loop
over graphs. The result is one :class:`NodeMask` that the policy returns, so the explainer
never recomputes anything.

Ties are broken deterministically: among equal scores, the node with the lower index wins.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor
from torch_geometric.utils import degree

from sir_pyg.nn._validation import check_batch, check_finite, check_range, check_shape

__all__ = [
    "NoNodeMask",
    "NodeMask",
    "RandomNodeMask",
    "ThresholdNodeMask",
    "TopKNodeMask",
    "full_node_mask",
    "random_node_mask",
    "straight_through_weight",
    "threshold_node_mask",
    "topk_node_mask",
]


@dataclass(frozen=True, eq=False)
class NodeMask:
    r"""The output of a node mask: scores, weights, the hard mask and the kept count per graph.

    Attributes:
        score: ``[N]`` float, the node scores :math:`\text{NS}(n) \in [0, 1]`.
        weight: ``[N]`` float, the node weights :math:`\text{NW}(n) = \text{NS}(n) \cdot
            \text{mask}(n)` (straight-through: gradient 1 w.r.t. ``score`` everywhere).
        mask: ``[N]`` bool, ``True`` for kept nodes.
        k: ``[B]`` long, number of nodes kept per graph (after clipping to the graph size).
        batch: ``[N]`` long, the PyG batch vector.

    A kept node whose score is exactly ``0`` has weight ``0``: it is in :attr:`mask` and
    counted in :attr:`k`, but :func:`~sir_pyg.nn.weighted_mean_pool.weighted_mean_pool`
    (which counts ``NW > 0``, as in the paper) and the edge weights treat it as removed.
    """

    score: Tensor
    weight: Tensor
    mask: Tensor
    k: Tensor
    batch: Tensor

    def __post_init__(self) -> None:
        if not self.score.is_floating_point():
            raise ValueError(f"`NodeMask.score` must be a float tensor, got {self.score.dtype}")
        check_shape("NodeMask.score", self.score, (None,))
        n = self.score.size(0)
        if not self.weight.is_floating_point():
            raise ValueError(f"`NodeMask.weight` must be a float tensor, got {self.weight.dtype}")
        check_shape("NodeMask.weight", self.weight, (n,))
        if self.mask.dtype != torch.bool:
            raise ValueError(f"`NodeMask.mask` must be a bool tensor, got {self.mask.dtype}")
        check_shape("NodeMask.mask", self.mask, (n,))
        if self.batch.dtype != torch.long:
            raise ValueError(f"`NodeMask.batch` must be a long tensor, got {self.batch.dtype}")
        check_shape("NodeMask.batch", self.batch, (n,))
        if self.k.dtype != torch.long:
            raise ValueError(f"`NodeMask.k` must be a long tensor, got {self.k.dtype}")
        check_shape("NodeMask.k", self.k, (None,))

    @property
    def num_graphs(self) -> int:
        """Number of graphs ``B`` in the batch."""
        return int(self.k.numel())

    @property
    def num_nodes(self) -> int:
        """Total number of nodes ``N`` in the batch."""
        return int(self.score.numel())

    @property
    def num_kept(self) -> Tensor:
        """``[B]`` long, number of kept nodes per graph (same as :attr:`k`)."""
        return self.k

    def edge_weight(self, edge_index: Tensor) -> Tensor:
        r"""Edge weights :math:`\text{EdgeWeight}(u, v) = \text{NW}(u) \cdot \text{NW}(v)`.

        An edge touching a removed node gets weight ``0``, so no information leaves removed
        nodes during message passing; the gradient still reaches both scores.

        Args:
            edge_index: ``[2, E]`` long.

        Returns:
            ``[E]`` float edge weights.
        """
        if edge_index.dtype != torch.long:
            raise ValueError(f"`edge_index` must be a long tensor, got {edge_index.dtype}")
        check_shape("edge_index", edge_index, (2, None))
        return self.weight[edge_index[0]] * self.weight[edge_index[1]]

    def detach(self) -> NodeMask:
        """A copy with every tensor detached from autograd (e.g. for logging, explainers)."""
        return replace(self, score=self.score.detach(), weight=self.weight.detach())

    def to(self, device: torch.device | str) -> NodeMask:
        """A copy with every tensor moved to ``device`` (dtypes unchanged)."""
        return NodeMask(
            score=self.score.to(device),
            weight=self.weight.to(device),
            mask=self.mask.to(device),
            k=self.k.to(device),
            batch=self.batch.to(device),
        )

    def kept_fraction(self) -> Tensor:
        """``[B]`` float, the share of each graph's nodes that is kept (``k / num_nodes``)."""
        size = degree(self.batch, self.num_graphs, dtype=self.score.dtype)
        return self.k.to(self.score.dtype) / size.clamp_min(1)


def straight_through_weight(score: Tensor, mask: Tensor) -> Tensor:
    r"""Node weights ``score * mask`` whose gradient w.r.t. ``score`` is ``1`` everywhere.

    .. math::
        \text{NW} = \text{NS} + \operatorname{sg}(\text{NS} \cdot m - \text{NS}),
        \qquad \frac{\partial\,\text{NW}}{\partial\,\text{NS}} = 1,

    with :math:`\operatorname{sg}` the stop-gradient (``detach``). The forward value equals
    ``score * mask`` exactly (for finite scores :math:`s + (s - s) = s` and
    :math:`s + (0 - s) = 0` hold in floating point).

    Args:
        score: ``[N]`` float node scores.
        mask: ``[N]`` bool, ``True`` for kept nodes.

    Returns:
        ``[N]`` float node weights.
    """
    return score + (score * mask - score).detach()


# --- shared checks and ranking (also used by the losses and the pool) --------------------


def _check_node_values(
    name: str, tensor: Tensor, low: float | None = 0.0, high: float | None = 1.0
) -> None:
    """Raise unless ``tensor`` is a 1-D float tensor of finite values in ``[low, high]``."""
    if not tensor.is_floating_point():
        raise ValueError(f"`{name}` must be a floating-point tensor, got {tensor.dtype}")
    check_shape(name, tensor, (None,))
    check_finite(name, tensor)
    check_range(name, tensor, low, high)


def _resolve_num_graphs(batch: Tensor, num_nodes: int, num_graphs: int | None) -> int:
    """Validate ``batch`` for ``num_nodes`` nodes and return the number of graphs ``B``.

    An explicit ``num_graphs`` must agree with ``batch`` (trailing empty graphs are an error:
    an empty graph has nothing to keep or pool). While compiling, ``batch`` is not checked.
    """
    found = check_batch("batch", batch, num_nodes)
    if num_graphs is not None:
        if isinstance(num_graphs, bool) or not isinstance(num_graphs, int) or num_graphs < 1:
            raise ValueError(f"`num_graphs` must be a positive int, got {num_graphs!r}")
        if found >= 0 and num_graphs != found:
            raise ValueError(
                f"`num_graphs`={num_graphs} but `batch` holds {found} graph(s) "
                "(every graph needs at least one node)"
            )
        return num_graphs
    return found if found >= 0 else int(batch[-1]) + 1


def _graph_ptr(batch: Tensor, num_graphs: int) -> tuple[Tensor, Tensor]:
    """``([B] node count, [B] index of each graph's first node)`` for a sorted ``batch``."""
    size = degree(batch, num_graphs, dtype=torch.long)
    return size, torch.cumsum(size, 0) - size


def _rank_in_graph(key: Tensor, batch: Tensor, ptr: Tensor) -> Tensor:
    """Rank ``[N]`` of each node inside its graph by ``key`` descending (0 = largest).

    Two stable sorts (by key descending, then by graph) keep equal keys in index order, so
    ties go to the lower node index. ``batch`` must be sorted (PyG batch vector).
    """
    order = torch.argsort(key, descending=True, stable=True)
    order = order[torch.argsort(batch[order], stable=True)]
    # After the second sort, position p holds a node of graph batch[p] (batch is sorted).
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=order.device) - ptr[batch]
    return rank


def _per_graph_k(k: int | Tensor, size: Tensor, num_graphs: int) -> Tensor:
    """``[B]`` long k, validated (``k >= 1``) and clipped to each graph's size."""
    if isinstance(k, Tensor):
        if k.dtype != torch.long:
            raise ValueError(f"`k` must be an int or a long tensor, got a {k.dtype} tensor")
        check_shape("k", k, (num_graphs,))
        check_range("k", k, 1, None)
        return torch.minimum(k.to(size.device), size)
    if isinstance(k, bool) or not isinstance(k, int):
        raise ValueError(
            f"`k` must be an int or a [num_graphs] long tensor, got {type(k).__name__}"
        )
    if k < 1:
        raise ValueError(f"`k` must be >= 1, got {k}")
    return size.clamp(max=k)


def _prepare(score: Tensor, batch: Tensor, num_graphs: int | None) -> tuple[int, Tensor, Tensor]:
    """Validate ``score``/``batch``; return ``(B, [B] size, [B] ptr)``."""
    _check_node_values("score", score)
    num_graphs = _resolve_num_graphs(batch, score.numel(), num_graphs)
    size, ptr = _graph_ptr(batch, num_graphs)
    return num_graphs, size, ptr


def _build(score: Tensor, mask: Tensor, k: Tensor, batch: Tensor) -> NodeMask:
    return NodeMask(
        score=score, weight=straight_through_weight(score, mask), mask=mask, k=k, batch=batch
    )


# --- pure functions ------------------------------------------------------------------------


def topk_node_mask(
    score: Tensor, batch: Tensor, k: int | Tensor, num_graphs: int | None = None
) -> NodeMask:
    r"""Keep the ``k`` highest-scored nodes of every graph.

    .. math::
        \text{mask}(n) = \big[\operatorname{rank}_{g(n)}(n) < \min(k_{g(n)}, |V_{g(n)}|)\big],

    where :math:`\operatorname{rank}_g` orders graph :math:`g`'s nodes by score descending,
    ties broken by lower node index. Weights follow :func:`straight_through_weight`.

    Args:
        score: ``[N]`` float node scores in ``[0, 1]``.
        batch: ``[N]`` long PyG batch vector (sorted, no empty graph).
        k: nodes to keep per graph: an ``int`` for all graphs, or a ``[B]`` long tensor (the
            task-specific k). Must be ``>= 1``; clipped to each graph's size.
        num_graphs: number of graphs ``B``; inferred from ``batch`` if ``None``.
            (default: ``None``)

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`, k :math:`()` or :math:`(B)`
        - **output:** :class:`NodeMask` with ``k`` :math:`(B)`

    Returns:
        :class:`NodeMask` with exactly ``min(k_g, |V_g|)`` kept nodes in graph ``g``.
    """
    num_graphs, size, ptr = _prepare(score, batch, num_graphs)
    k_eff = _per_graph_k(k, size, num_graphs)
    rank = _rank_in_graph(score.detach(), batch, ptr)
    mask = rank < k_eff[batch]
    return _build(score, mask, k_eff, batch)


def threshold_node_mask(
    score: Tensor,
    batch: Tensor,
    threshold: float = 0.5,
    min_keep: int = 1,
    num_graphs: int | None = None,
) -> NodeMask:
    r"""Keep every node with ``score > threshold``, and at least ``min_keep`` per graph.

    .. math::
        \text{mask}(n) = \big[\text{NS}(n) > \tau\big] \lor
        \big[\operatorname{rank}_{g(n)}(n) < \text{min\_keep}\big].

    The fallback keeps the ``min_keep`` top-scored nodes (ties: lower index) of a graph even
    when fewer clear the threshold, so no graph ends up empty: an empty sub-graph carries
    no information to the policy, and the weighted mean pool divides by the kept count
    (a graph with none kept pools to a zero vector). ``min_keep=0`` gives the pure threshold
    rule and allows empty graphs.

    Args:
        score: ``[N]`` float node scores in ``[0, 1]``.
        batch: ``[N]`` long PyG batch vector.
        threshold: keep nodes scored strictly above this, in ``[0, 1]``. (default: ``0.5``)
        min_keep: minimum kept nodes per graph (clipped to the graph size), ``>= 0``.
            (default: ``1``)
        num_graphs: number of graphs ``B``; inferred if ``None``. (default: ``None``)

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`
        - **output:** :class:`NodeMask` with ``k`` :math:`(B)` the kept count per graph

    Returns:
        :class:`NodeMask`.
    """
    _check_threshold(threshold, min_keep)
    num_graphs, _, ptr = _prepare(score, batch, num_graphs)
    mask = score.detach() > threshold
    if min_keep > 0:
        mask = mask | (_rank_in_graph(score.detach(), batch, ptr) < min_keep)
    k = degree(batch[mask], num_graphs, dtype=torch.long)
    return _build(score, mask, k, batch)


def random_node_mask(
    score: Tensor,
    batch: Tensor,
    k: int | Tensor,
    generator: torch.Generator | None = None,
    num_graphs: int | None = None,
) -> NodeMask:
    r"""Keep ``k`` uniformly random nodes of every graph (the "random node removal" ablation).

    Each node draws a key :math:`u_n \sim \mathcal{U}(0, 1)`; the ``min(k_g, |V_g|)`` nodes
    with the largest keys are kept, which is a uniformly random subset. Weights are still
    ``score * mask`` with the straight-through gradient, so the scorer gets gradients.

    Args:
        score: ``[N]`` float node scores in ``[0, 1]``.
        batch: ``[N]`` long PyG batch vector.
        k: nodes per graph, an ``int`` or a ``[B]`` long tensor, ``>= 1``; clipped to the
            graph size.
        generator: random generator (any device: keys are drawn on its device and moved);
            the global RNG of ``score``'s device if ``None``. (default: ``None``)
        num_graphs: number of graphs ``B``; inferred if ``None``. (default: ``None``)

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`
        - **output:** :class:`NodeMask` with ``k`` :math:`(B)`

    Returns:
        :class:`NodeMask`.
    """
    num_graphs, size, ptr = _prepare(score, batch, num_graphs)
    k_eff = _per_graph_k(k, size, num_graphs)
    device = generator.device if generator is not None else score.device
    key = torch.rand(score.numel(), generator=generator, device=device).to(score.device)
    mask = _rank_in_graph(key, batch, ptr) < k_eff[batch]
    return _build(score, mask, k_eff, batch)


def full_node_mask(score: Tensor, batch: Tensor, num_graphs: int | None = None) -> NodeMask:
    r"""Keep every node (the fully connected baseline): ``weight == score``, gradient 1.

    Args:
        score: ``[N]`` float node scores in ``[0, 1]``.
        batch: ``[N]`` long PyG batch vector.
        num_graphs: number of graphs ``B``; inferred if ``None``. (default: ``None``)

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`
        - **output:** :class:`NodeMask` with ``k`` :math:`(B)` the graph sizes

    Returns:
        :class:`NodeMask`.
    """
    _, size, _ = _prepare(score, batch, num_graphs)
    mask = torch.ones_like(score, dtype=torch.bool)
    return _build(score, mask, size, batch)


def _check_threshold(threshold: float, min_keep: int) -> None:
    if not isinstance(threshold, (int, float)) or not 0.0 <= float(threshold) <= 1.0:
        raise ValueError(f"`threshold` must be a number in [0, 1], got {threshold!r}")
    if isinstance(min_keep, bool) or not isinstance(min_keep, int) or min_keep < 0:
        raise ValueError(f"`min_keep` must be an int >= 0, got {min_keep!r}")


def _check_module_k(k: int | None) -> None:
    if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
        raise ValueError(f"`k` must be None or an int >= 1, got {k!r}")


def _module_k(
    module: torch.nn.Module, fixed: int | None, given: int | Tensor | None
) -> int | Tensor:
    """The constructor's k if set, else the per-graph k given to forward (required then)."""
    use = fixed if fixed is not None else given
    if use is None:
        name = type(module).__name__
        raise ValueError(
            f"`k` is required: {name}(k=None) takes the per-graph k from forward(score, batch, k)"
        )
    return use


# --- modules --------------------------------------------------------------------------------


class TopKNodeMask(torch.nn.Module):
    r"""Learned top-k node selection (the SIR and TopK variants); see :func:`topk_node_mask`.

    Args:
        k: fixed number of nodes per graph (TopK variant). If ``None``, the per-graph k
            (task-specific, SIR variant) must be passed to :meth:`forward`; an int here
            overrides whatever :meth:`forward` receives. (default: ``None``)

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`, k :math:`(B)` (optional)
        - **output:** :class:`NodeMask`
    """

    def __init__(self, k: int | None = None) -> None:
        super().__init__()
        _check_module_k(k)
        self.k = k

    def forward(
        self,
        score: Tensor,
        batch: Tensor,
        k: int | Tensor | None = None,
        num_graphs: int | None = None,
    ) -> NodeMask:
        """Select the top-k nodes of every graph; ``k`` is required when ``self.k`` is None."""
        return topk_node_mask(score, batch, _module_k(self, self.k, k), num_graphs=num_graphs)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(k={self.k})"


class ThresholdNodeMask(torch.nn.Module):
    r"""Keep nodes with ``score > threshold`` (at least ``min_keep`` per graph).

    See :func:`threshold_node_mask`. ``forward``'s ``k`` is accepted and ignored.

    Args:
        threshold: score threshold in ``[0, 1]``. (default: ``0.5``)
        min_keep: minimum kept nodes per graph, ``>= 0``. (default: ``1``)

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`
        - **output:** :class:`NodeMask`
    """

    def __init__(self, threshold: float = 0.5, min_keep: int = 1) -> None:
        super().__init__()
        _check_threshold(threshold, min_keep)
        self.threshold = float(threshold)
        self.min_keep = min_keep

    def forward(
        self,
        score: Tensor,
        batch: Tensor,
        k: int | Tensor | None = None,
        num_graphs: int | None = None,
    ) -> NodeMask:
        """Threshold the scores of every graph (``k`` is ignored)."""
        return threshold_node_mask(
            score, batch, self.threshold, self.min_keep, num_graphs=num_graphs
        )

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(threshold={self.threshold}, min_keep={self.min_keep})"


class RandomNodeMask(torch.nn.Module):
    r"""Keep ``k`` random nodes per graph (ablation); see :func:`random_node_mask`.

    The module owns a CPU :class:`torch.Generator` seeded at construction, so two modules
    built with the same seed produce the same sequence of masks. The generator state is
    not part of the ``state_dict``.

    Args:
        k: fixed nodes per graph; if ``None`` the per-graph k passed to :meth:`forward` is
            required. (default: ``None``)
        seed: seed of the module's generator. (default: ``0``)

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`, k :math:`(B)` (optional)
        - **output:** :class:`NodeMask`
    """

    def __init__(self, k: int | None = None, seed: int = 0) -> None:
        super().__init__()
        _check_module_k(k)
        self.k = k
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)

    def forward(
        self,
        score: Tensor,
        batch: Tensor,
        k: int | Tensor | None = None,
        num_graphs: int | None = None,
    ) -> NodeMask:
        """Draw a random mask; ``k`` is required when ``self.k`` is None."""
        use = _module_k(self, self.k, k)
        return random_node_mask(score, batch, use, self.generator, num_graphs=num_graphs)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(k={self.k}, seed={self.seed})"


class NoNodeMask(torch.nn.Module):
    r"""Keep every node (fully connected variant); see :func:`full_node_mask`.

    ``forward``'s ``k`` is accepted and ignored.

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`
        - **output:** :class:`NodeMask`
    """

    def forward(
        self,
        score: Tensor,
        batch: Tensor,
        k: int | Tensor | None = None,
        num_graphs: int | None = None,
    ) -> NodeMask:
        """Keep all nodes (``k`` is ignored)."""
        return full_node_mask(score, batch, num_graphs=num_graphs)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}()"
