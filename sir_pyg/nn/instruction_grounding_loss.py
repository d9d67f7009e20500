r"""Instruction-grounding loss: node weights high on instruction-relevant nodes only.

SIR guides the sparsifier with an L1 loss on the node weights, "encouraging NW(n) to be high
for instruction-relevant nodes and low for irrelevant ones" (paper, "Scene Graph
Sparsification"). With the straight-through node weights of
:func:`~sir_pyg.nn.node_mask.straight_through_weight`, a relevant node that was dropped
(``NW = 0``) still pushes its score up.

:func:`instruction_grounding_bce` is the binary cross-entropy form on the node *scores*.
The L1 form has a failure mode measured on the embedded lift suite (five candidate objects,
one of them relevant): while object features do not yet tell the target apart, the L1
optimum for every object node is the *median* relevance, 0, so all object scores are
pushed into the saturated end of the sigmoid, where the gradient ``NS (1 - NS)`` vanishes,
and the target stays unselected. Trained offline on the main job's cached scene graphs
(scorer only, 600 steps, with the 0.1 soft-histogram loss), the L1 form kept every relevant
node in 56-59 % of the validation graphs, the BCE form in 100 % after 200 steps. The
cross-entropy's gradient with respect to the logit, ``NS - r``, does not vanish on a wrong
saturated score.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor
from torch_geometric.utils import scatter

from sir_pyg.nn._validation import check_shape
from sir_pyg.nn.node_mask import _check_node_values, _resolve_num_graphs

__all__ = [
    "GROUNDING_LOSSES",
    "InstructionGroundingLoss",
    "instruction_grounding_bce",
    "instruction_grounding_loss",
]

#: The forms of the grounding loss: ``"l1"`` on the node weights (paper), ``"bce"`` on the
#: node scores.
GROUNDING_LOSSES = ("l1", "bce")


def _check_inputs(
    name: str, values: Tensor, relevant: Tensor, batch: Tensor, num_graphs: int | None
) -> int:
    """Validate per-node values in [0, 1], the relevance mask and the batch; return ``B``."""
    _check_node_values(name, values)
    if relevant.dtype != torch.bool:
        raise ValueError(f"`relevant` must be a bool tensor, got {relevant.dtype}")
    check_shape("relevant", relevant, (values.numel(),))
    return _resolve_num_graphs(batch, values.numel(), num_graphs)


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
    num_graphs = _check_inputs("weight", weight, relevant, batch, num_graphs)
    error = (weight - relevant.to(weight.dtype)).abs()
    return scatter(error, batch, dim=0, dim_size=num_graphs, reduce="mean").mean()


def instruction_grounding_bce(
    score: Tensor, relevant: Tensor, batch: Tensor, num_graphs: int | None = None
) -> Tensor:
    r"""Mean over graphs of the mean binary cross-entropy between node scores and relevance.

    .. math::
        \mathcal{L} = -\frac{1}{B} \sum_{g=1}^{B} \frac{1}{|V_g|} \sum_{n \in V_g}
        \big[r_n \log \text{NS}(n) + (1 - r_n) \log (1 - \text{NS}(n))\big].

    Scores are clamped to :math:`[10^{-6}, 1 - 10^{-6}]`. Every graph counts equally.

    Args:
        score: ``[N]`` float node scores in ``[0, 1]`` (``NodeMask.score``).
        relevant: ``[N]`` bool, ``True`` for instruction-relevant nodes.
        batch: ``[N]`` long PyG batch vector.
        num_graphs: number of graphs ``B``; inferred if ``None``. (default: ``None``)

    Shapes:
        - **input:** score :math:`(N)`, relevant :math:`(N)`, batch :math:`(N)`
        - **output:** scalar :math:`()`
    """
    num_graphs = _check_inputs("score", score, relevant, batch, num_graphs)
    p = score.clamp(1e-6, 1 - 1e-6)
    error = F.binary_cross_entropy(p, relevant.to(p.dtype), reduction="none")
    return scatter(error, batch, dim=0, dim_size=num_graphs, reduce="mean").mean()


class InstructionGroundingLoss(torch.nn.Module):
    r"""Module form of :func:`instruction_grounding_loss` (``kind="l1"``, on the node
    weights) and :func:`instruction_grounding_bce` (``kind="bce"``, on the node scores).

    Args:
        kind (str, optional): ``"l1"`` or ``"bce"``. (default: ``"l1"``)

    Shapes:
        - **input:** weight or score :math:`(N)`, relevant :math:`(N)`, batch :math:`(N)`
        - **output:** scalar :math:`()`
    """

    def __init__(self, kind: str = "l1") -> None:
        super().__init__()
        if kind not in GROUNDING_LOSSES:
            raise ValueError(f"`kind` must be one of {GROUNDING_LOSSES}, got {kind!r}")
        self.kind = kind

    def forward(
        self, values: Tensor, relevant: Tensor, batch: Tensor, num_graphs: int | None = None
    ) -> Tensor:
        """Return the loss (``values``: node weights for ``l1``, node scores for ``bce``)."""
        if self.kind == "bce":
            return instruction_grounding_bce(values, relevant, batch, num_graphs)
        return instruction_grounding_loss(values, relevant, batch, num_graphs)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(kind={self.kind!r})"
