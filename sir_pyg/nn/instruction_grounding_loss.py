r"""Instruction-grounding L1 loss: node weights high on instruction-relevant nodes only.

SIR guides the sparsifier with an L1 loss on the node weights, "encouraging NW(n) to be high
for instruction-relevant nodes and low for irrelevant ones" (paper, "Scene Graph
Sparsification"). With the straight-through node weights of
:func:`~sir_pyg.nn.node_mask.straight_through_weight`, a relevant node that was dropped
(``NW = 0``) still pushes its score up.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch_geometric.utils import scatter

from sir_pyg.nn._validation import check_shape
from sir_pyg.nn.node_mask import _check_node_values, _resolve_num_graphs

__all__ = ["InstructionGroundingLoss", "instruction_grounding_loss"]


def instruction_grounding_loss(
    weight: Tensor, relevant: Tensor, batch: Tensor, num_graphs: int | None = None
) -> Tensor:
    r"""Mean over graphs of the mean absolute error between node weights and relevance.

    .. math::
        \mathcal{L} = \frac{1}{B} \sum_{g=1}^{B} \frac{1}{|V_g|} \sum_{n \in V_g}
        \big|\text{NW}(n) - r_n\big|, \qquad r_n \in \{0, 1\}.

    Every graph counts equally, whatever its size.

    Args:
        weight: ``[N]`` float node weights in ``[0, 1]`` (``NodeMask.weight``).
        relevant: ``[N]`` bool, ``True`` for instruction-relevant nodes.
        batch: ``[N]`` long PyG batch vector.
        num_graphs: number of graphs ``B``; inferred if ``None``. (default: ``None``)

    Shapes:
        - **input:** weight :math:`(N)`, relevant :math:`(N)`, batch :math:`(N)`
        - **output:** scalar :math:`()`

    Returns:
        Scalar loss tensor (differentiable w.r.t. ``weight``).
    """
    _check_node_values("weight", weight)
    if relevant.dtype != torch.bool:
        raise ValueError(f"`relevant` must be a bool tensor, got {relevant.dtype}")
    check_shape("relevant", relevant, (weight.numel(),))
    num_graphs = _resolve_num_graphs(batch, weight.numel(), num_graphs)
    error = (weight - relevant.to(weight.dtype)).abs()
    return scatter(error, batch, dim=0, dim_size=num_graphs, reduce="mean").mean()


class InstructionGroundingLoss(torch.nn.Module):
    r"""Module form of :func:`instruction_grounding_loss`.

    Shapes:
        - **input:** weight :math:`(N)`, relevant :math:`(N)`, batch :math:`(N)`
        - **output:** scalar :math:`()`
    """

    def forward(
        self, weight: Tensor, relevant: Tensor, batch: Tensor, num_graphs: int | None = None
    ) -> Tensor:
        """Return the instruction-grounding L1 loss."""
        return instruction_grounding_loss(weight, relevant, batch, num_graphs)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}()"
