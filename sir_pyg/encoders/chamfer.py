"""The Chamfer distance between batches of (optionally padded) point sets.

Paper: the point-cloud encoder *"was trained on an object point cloud reconstruction task,
using a Chamfer distance loss."* No maintained package that installs here provides a masked,
batched Chamfer distance for this torch (``chamferdist`` and ``pytorch3d`` build CUDA/C++
extensions against old torch releases), and :func:`torch.cdist` does the work.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sir_pyg.encoders._utils import check_point_mask
from sir_pyg.nn._validation import check_finite, check_shape

__all__ = ["chamfer_distance"]


def chamfer_distance(
    a: Tensor,
    b: Tensor,
    a_mask: Tensor | None = None,
    b_mask: Tensor | None = None,
) -> Tensor:
    r"""The symmetric Chamfer distance between two batches of point sets,

    .. math::
        \mathrm{CD}(A, B) = \frac{1}{|A|} \sum_{\mathbf{a} \in A}
            \min_{\mathbf{b} \in B} \lVert \mathbf{a} - \mathbf{b} \rVert_2^2
            + \frac{1}{|B|} \sum_{\mathbf{b} \in B}
            \min_{\mathbf{a} \in A} \lVert \mathbf{a} - \mathbf{b} \rVert_2^2,

    i.e. the *sum* of the two directed mean squared nearest-neighbour distances (PyTorch3D's
    ``chamfer_distance`` convention), one value per pair of sets. Masks select the real points
    of padded sets: padded points are ignored both as queries and as neighbours, may hold any
    value (even NaN), and get zero gradient. Distances are exact (``torch.cdist`` without the
    matrix-multiplication shortcut), so identical sets give exactly 0. Memory is
    :math:`O(B \cdot P \cdot Q)`.

    Args:
        a (torch.Tensor): Point sets :math:`(B, P, D)`.
        b (torch.Tensor): Point sets :math:`(B, Q, D)`.
        a_mask (torch.Tensor, optional): :math:`(B, P)` bool, True = real point; every set
            needs at least one. (default: :obj:`None`, all real)
        b_mask (torch.Tensor, optional): :math:`(B, Q)` bool. (default: :obj:`None`)

    Returns:
        torch.Tensor: :math:`(B)` distances, differentiable in :obj:`a` and :obj:`b`.
    """
    check_shape("a", a, (None, None, None))
    check_shape("b", b, (a.size(0), None, a.size(2)))
    if not (a.is_floating_point() and b.is_floating_point()):
        raise ValueError(f"`a` and `b` must be floating-point, got {a.dtype} and {b.dtype}")
    if a.size(1) == 0 or b.size(1) == 0:
        raise ValueError(
            f"point sets must not be empty, got `a` {list(a.shape)} and `b` {list(b.shape)}"
        )
    a_mask = check_point_mask("a_mask", a_mask, a)
    b_mask = check_point_mask("b_mask", b_mask, b)
    if a_mask is not None:
        a = a.masked_fill(~a_mask.unsqueeze(-1), 0.0)
    if b_mask is not None:
        b = b.masked_fill(~b_mask.unsqueeze(-1), 0.0)
    check_finite("a", a)
    check_finite("b", b)

    dist = torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist").pow(2)  # [B, P, Q]
    inf = torch.tensor(float("inf"), dtype=dist.dtype, device=dist.device)
    a_to_b = dist if b_mask is None else torch.where(b_mask.unsqueeze(1), dist, inf)
    b_to_a = dist if a_mask is None else torch.where(a_mask.unsqueeze(2), dist, inf)
    near_a = a_to_b.amin(dim=2)  # [B, P]: each point of a to its nearest point of b
    near_b = b_to_a.amin(dim=1)  # [B, Q]
    if a_mask is None:
        term_a = near_a.mean(1)
    else:
        term_a = near_a.masked_fill(~a_mask, 0.0).sum(1) / a_mask.sum(1).to(dist.dtype)
    if b_mask is None:
        term_b = near_b.mean(1)
    else:
        term_b = near_b.masked_fill(~b_mask, 0.0).sum(1) / b_mask.sum(1).to(dist.dtype)
    return term_a + term_b
