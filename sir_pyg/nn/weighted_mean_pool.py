r"""Weighted mean pooling over the kept nodes: the SIR graph embedding.

The paper pools node features with the node weights and divides by the number of kept
nodes (eq. "GraphEmbedding"): the pooled value equals a mean over kept nodes scaled by
their scores, removed nodes pass no information in, and the node scores still receive a
gradient through the numerator.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch_geometric.utils import scatter

from sir_pyg.nn._validation import check_shape
from sir_pyg.nn.node_mask import _check_node_values, _resolve_num_graphs

__all__ = ["WeightedMeanPool", "weighted_mean_pool"]


def weighted_mean_pool(
    x: Tensor, weight: Tensor, batch: Tensor, num_graphs: int | None = None
) -> Tensor:
    r"""Pool node features into one vector per graph, weighted by the node weights.

    .. math::
        \mathbf{h}_g = \frac{\sum_{n \in V_g} \text{NW}(n)\, \mathbf{x}_n}
        {\max\big(1, \sum_{n \in V_g} \mathbb{1}[\text{NW}(n) > 0]\big)}.

    With 0/1 weights this is the mean over kept nodes. A graph with no positive weight
    pools to the zero vector (its count is clamped to 1 instead of dividing by zero); with
    the masks of :mod:`sir_pyg.nn.node_mask` this happens only for ``min_keep=0`` or kept
    nodes whose score is exactly 0. Zero-weight nodes do not change the output, but the
    gradient w.r.t. their weight is :math:`\mathbf{x}_n / \text{count}`, which the
    straight-through node weights pass on to the scores.

    Args:
        x: ``[N, F]`` float node features.
        weight: ``[N]`` float node weights, finite and ``>= 0`` (``NodeMask.weight``).
        batch: ``[N]`` long PyG batch vector.
        num_graphs: number of graphs ``B``; inferred if ``None``. (default: ``None``)

    Shapes:
        - **input:** x :math:`(N, F)`, weight :math:`(N)`, batch :math:`(N)`
        - **output:** :math:`(B, F)`

    Returns:
        ``[B, F]`` graph embeddings, in ``x``'s dtype.
    """
    if not x.is_floating_point():
        raise ValueError(f"`x` must be a floating-point tensor, got {x.dtype}")
    check_shape("x", x, (None, None))
    _check_node_values("weight", weight, low=0.0, high=None)
    check_shape("weight", weight, (x.size(0),))
    num_graphs = _resolve_num_graphs(batch, x.size(0), num_graphs)
    total = scatter(weight.to(x.dtype).unsqueeze(-1) * x, batch, 0, num_graphs, reduce="sum")
    count = scatter((weight > 0).to(x.dtype), batch, 0, num_graphs, reduce="sum")
    return total / count.clamp_min(1).unsqueeze(-1)


class WeightedMeanPool(torch.nn.Module):
    r"""Module form of :func:`weighted_mean_pool`.

    Shapes:
        - **input:** x :math:`(N, F)`, weight :math:`(N)`, batch :math:`(N)`
        - **output:** :math:`(B, F)`
    """

    def forward(
        self, x: Tensor, weight: Tensor, batch: Tensor, num_graphs: int | None = None
    ) -> Tensor:
        """Return the ``[B, F]`` weighted mean of ``x`` per graph."""
        return weighted_mean_pool(x, weight, batch, num_graphs)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}()"
