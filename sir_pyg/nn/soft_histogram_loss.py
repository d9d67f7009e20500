r"""Soft histogram loss: spread each graph's node scores uniformly over ``[0, 1]``.

Without it, learned node scores collapse to one value and top-k selection becomes arbitrary
(paper, "Scene Graph Sparsification"; the "Naive NR" ablation drops it). Each score is
softly assigned to histogram bins with a Gaussian kernel, the assignments are summed per
graph into a differentiable histogram, normalised, and compared with the uniform
distribution by mean squared error.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch_geometric.utils import scatter

from sir_pyg.constants import HISTOGRAM_BINS, HISTOGRAM_SIGMA
from sir_pyg.nn.node_mask import _check_node_values, _resolve_num_graphs

__all__ = ["SoftHistogramLoss", "soft_histogram_loss"]


def _check_hparams(num_bins: int, sigma: float) -> None:
    if isinstance(num_bins, bool) or not isinstance(num_bins, int) or num_bins < 2:
        raise ValueError(f"`num_bins` must be an int >= 2, got {num_bins!r}")
    if not isinstance(sigma, (int, float)) or not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"`sigma` must be a finite number > 0, got {sigma!r}")


def soft_histogram_loss(
    score: Tensor,
    batch: Tensor,
    num_bins: int = HISTOGRAM_BINS,
    sigma: float = HISTOGRAM_SIGMA,
    num_graphs: int | None = None,
) -> Tensor:
    r"""Mean over graphs of the MSE between each graph's soft score histogram and uniform.

    With bin centres :math:`c_b = b / (K - 1)`, :math:`b = 0, \dots, K - 1`:

    .. math::
        a_{n,b} = \exp\!\Big(-\tfrac{1}{2}\Big(\frac{s_n - c_b}{\sigma}\Big)^2\Big),
        \qquad
        p_{g,b} = \frac{\sum_{n \in V_g} a_{n,b}}{\sum_{b'} \sum_{n \in V_g} a_{n,b'}},

    .. math::
        \mathcal{L} = \frac{1}{B} \sum_{g=1}^{B} \frac{1}{K} \sum_{b=0}^{K-1}
        \Big(p_{g,b} - \frac{1}{K}\Big)^2.

    The loss is near ``0`` when a graph's scores sit evenly on the bin centres and largest
    (close to :math:`(1 - 1/K)/K`) when they all collapse onto one centre. The normaliser is
    clamped to the smallest positive float, so a graph whose scores all lie many ``sigma``
    from every centre (possible only when ``sigma`` is much smaller than the bin spacing)
    gives a finite constant, not NaN.

    Args:
        score: ``[N]`` float node scores in ``[0, 1]``.
        batch: ``[N]`` long PyG batch vector.
        num_bins: number of bins ``K >= 2``. (default: ``HISTOGRAM_BINS`` = 10)
        sigma: Gaussian kernel width, ``> 0``. (default: ``HISTOGRAM_SIGMA`` = 0.05)
        num_graphs: number of graphs ``B``; inferred if ``None``. (default: ``None``)

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`
        - **output:** scalar :math:`()`

    Returns:
        Scalar loss tensor (differentiable w.r.t. ``score``).
    """
    _check_hparams(num_bins, sigma)
    _check_node_values("score", score)
    num_graphs = _resolve_num_graphs(batch, score.numel(), num_graphs)
    centre = torch.linspace(0.0, 1.0, num_bins, device=score.device, dtype=score.dtype)
    assign = torch.exp(-0.5 * ((score.unsqueeze(-1) - centre) / sigma) ** 2)  # [N, K]
    hist = scatter(assign, batch, dim=0, dim_size=num_graphs, reduce="sum")  # [B, K]
    total = hist.sum(dim=-1, keepdim=True).clamp_min(torch.finfo(hist.dtype).tiny)
    per_graph = ((hist / total - 1.0 / num_bins) ** 2).mean(dim=-1)  # [B]
    return per_graph.mean()


class SoftHistogramLoss(torch.nn.Module):
    r"""Module form of :func:`soft_histogram_loss`.

    Args:
        num_bins: number of bins ``K >= 2``. (default: ``HISTOGRAM_BINS`` = 10)
        sigma: Gaussian kernel width, ``> 0``. (default: ``HISTOGRAM_SIGMA`` = 0.05)

    Shapes:
        - **input:** score :math:`(N)`, batch :math:`(N)`
        - **output:** scalar :math:`()`
    """

    def __init__(self, num_bins: int = HISTOGRAM_BINS, sigma: float = HISTOGRAM_SIGMA) -> None:
        super().__init__()
        _check_hparams(num_bins, sigma)
        self.num_bins = num_bins
        self.sigma = float(sigma)

    def forward(self, score: Tensor, batch: Tensor, num_graphs: int | None = None) -> Tensor:
        """Return the soft histogram loss of ``score`` per graph of ``batch``."""
        return soft_histogram_loss(score, batch, self.num_bins, self.sigma, num_graphs)

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(num_bins={self.num_bins}, sigma={self.sigma})"
