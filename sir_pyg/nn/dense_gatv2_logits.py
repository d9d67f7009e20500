"""Fused, chunked GATv2 attention logits for dense (fully connected) graphs.

The GATv2 logit of every ordered node pair needs the pre-activation
``s[g, i, j, h, c] = xr[g, i, h, c] + xl[g, j, h, c] + (attr[g, i, j] @ W_e)[h, c]``, a
``[G, n, n, H, C]`` tensor: the largest thing in the layer. Autograd would keep it (and its
LeakyReLU) alive until backward and stream it through memory a dozen times.
:func:`dense_gatv2_logits` instead processes a few graphs at a time (or, for a graph whose
own ``[n, n, H, C]`` block exceeds a chunk, a few target rows ``i`` of it at a time) so each
chunk of ``s`` stays in cache, keeps only the ``[G, n, n, H]`` logits, and recomputes ``s``
chunk by chunk in backward. Peak extra memory is one chunk instead of the whole tensor.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

#: Elements of the ``[g, n, n, H, C]`` pre-activation per chunk (2 MiB of float32: a chunk
#: and its temporaries stay near a core's L2 cache; smaller chunks pay per-chunk overhead).
#: In forward + backward sweeps of 0.5-4 MiB chunks over batches of 64-256 graphs of 8-32
#: nodes (4 heads x 128 channels) it is within 10 % of the best size at every shape.
CHUNK_ELEMENTS = 1 << 19


def _preactivation(xr: Tensor, xl: Tensor, attr: Tensor | None, w_edge: Tensor | None) -> Tensor:
    """``s [g, r, n, H, C]`` of ``r`` target rows ``xr [g, r, H, C]`` against all sources."""
    s = xr.unsqueeze(2) + xl.unsqueeze(1)  # [g, i, j, H, C]
    if attr is not None and w_edge is not None:
        g, r, n, d = attr.shape
        if d == 1:
            s.addcmul_(attr.view(g, r, n, 1, 1), w_edge.view(1, 1, 1, *w_edge.shape[1:]))
        else:
            s += (attr.reshape(-1, d) @ w_edge.reshape(d, -1)).view_as(s)
    return s


def _pieces(
    num_graphs: int, n: int, per_row: int, chunk_elements: int
) -> list[tuple[int, int, int, int]]:
    """``(g0, g1, i0, i1)`` blocks of about ``chunk_elements`` pre-activation elements:
    several whole graphs when one fits, else row ranges of one graph at a time (a single
    large graph would otherwise be one chunk of ``n * n * H * C`` elements)."""
    per_graph = n * per_row
    if per_graph <= chunk_elements or n <= 1:
        step = max(1, chunk_elements // max(1, per_graph))
        return [(g0, min(num_graphs, g0 + step), 0, n) for g0 in range(0, num_graphs, step)]
    rows = max(1, chunk_elements // max(1, per_row))
    return [
        (g, g + 1, i0, min(n, i0 + rows)) for g in range(num_graphs) for i0 in range(0, n, rows)
    ]


class _DenseGATv2Logits(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        xr: Tensor,
        xl: Tensor,
        attr: Tensor | None,
        w_edge: Tensor | None,
        att: Tensor,
        negative_slope: float,
        chunk_elements: int,
    ) -> Tensor:
        G, n, H, C = xr.shape
        logits = xr.new_empty(G, n, n, H)
        for g0, g1, i0, i1 in _pieces(G, n, n * H * C, chunk_elements):
            a = None if attr is None else attr[g0:g1, i0:i1]
            s = _preactivation(xr[g0:g1, i0:i1], xl[g0:g1], a, w_edge)
            s = F.leaky_relu_(s, negative_slope)
            # Per-head dot product with `att` as a batched mat-vec: one read of the chunk.
            logits[g0:g1, i0:i1] = torch.einsum("mhc,hc->mh", s.view(-1, H, C), att).view(
                g1 - g0, i1 - i0, n, H
            )
        ctx.save_for_backward(xr, xl, attr, w_edge, att)
        ctx.negative_slope = negative_slope
        ctx.chunk_elements = chunk_elements
        return logits

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        xr, xl, attr, w_edge, att = ctx.saved_tensors
        slope = ctx.negative_slope
        need_xr, need_xl, need_attr, need_w, need_att = ctx.needs_input_grad[:5]
        G, n, H, C = xr.shape
        pieces = _pieces(G, n, n * H * C, ctx.chunk_elements)
        row_chunks = any(i1 - i0 < n for _, _, i0, i1 in pieces)
        d_xr = torch.empty_like(xr) if need_xr else None
        # Row chunks each add their rows' share to the source gradient.
        d_xl = (torch.zeros_like(xl) if row_chunks else torch.empty_like(xl)) if need_xl else None
        d_attr = torch.empty_like(attr) if need_attr and attr is not None else None
        d_w = torch.zeros_like(w_edge) if need_w and w_edge is not None else None
        d_att = torch.zeros_like(att) if need_att else None
        for g0, g1, i0, i1 in pieces:
            a = None if attr is None else attr[g0:g1, i0:i1]
            s = _preactivation(xr[g0:g1, i0:i1], xl[g0:g1], a, w_edge)
            gl = grad[g0:g1, i0:i1]  # [g, r, j, H]
            if d_att is not None:
                act = F.leaky_relu(s, slope).view(-1, H, C)
                d_att += torch.einsum("mh,mhc->hc", gl.reshape(-1, H), act)
            # ds = LeakyReLU'(s) * grad * att: one broadcast product, one fused backward op.
            ds = torch.ops.aten.leaky_relu_backward(gl.unsqueeze(-1) * att, s, slope, False)
            if d_xr is not None:
                d_xr[g0:g1, i0:i1] = ds.sum(dim=2)
            if d_xl is not None:
                if row_chunks:
                    d_xl[g0:g1] += ds.sum(dim=1)
                else:
                    torch.sum(ds, dim=1, out=d_xl[g0:g1])
            if a is not None and w_edge is not None:
                d = a.size(-1)
                flat_ds = ds.reshape(-1, w_edge[0].numel())
                if d_w is not None:
                    d_w += (a.reshape(-1, d).t() @ flat_ds).view_as(w_edge)
                if d_attr is not None:
                    d_attr[g0:g1, i0:i1] = (flat_ds @ w_edge.reshape(d, -1).t()).view_as(a)
        return d_xr, d_xl, d_attr, d_w, d_att, None, None


def dense_gatv2_logits(
    xr: Tensor,
    xl: Tensor,
    att: Tensor,
    negative_slope: float = 0.2,
    attr: Tensor | None = None,
    w_edge: Tensor | None = None,
    chunk_elements: int = CHUNK_ELEMENTS,
) -> Tensor:
    r"""GATv2 logits of all ordered pairs of nodes, per graph, without keeping the
    ``[G, n, n, H, C]`` pre-activation.

    .. math::
        e_{g,i,j,h} = \sum_c a_{h,c}\,\mathrm{LeakyReLU}\big(x^{r}_{g,i,h,c} + x^{l}_{g,j,h,c}
        + \textstyle\sum_d A_{g,i,j,d} W_{d,h,c}\big)

    First-order differentiable in every tensor argument (backward recomputes the
    pre-activation chunk by chunk; double backward is not supported).

    Args:
        xr: ``[G, n, H, C]`` target-side projections (``i``).
        xl: ``[G, n, H, C]`` source-side projections (``j``).
        att: ``[H, C]`` attention vector.
        negative_slope: LeakyReLU slope. (default: ``0.2``)
        attr: ``[G, n, n, D]`` dense edge features of the edge ``j -> i``. (default: ``None``)
        w_edge: ``[D, H, C]`` edge projection (``lin_edge.weight`` transposed and reshaped).
            (default: ``None``)
        chunk_elements: pre-activation elements processed per chunk. (default: ``2**19``)

    Returns:
        ``[G, n, n, H]`` logits.
    """
    H, C = xr.shape[2:]
    if xl.shape != xr.shape or att.shape != (H, C):
        raise ValueError(
            f"`xl` {list(xl.shape)} must match `xr` {list(xr.shape)} and `att` must be [{H}, {C}], "
            f"got {list(att.shape)}"
        )
    if (attr is None) != (w_edge is None):
        raise ValueError("`attr` and `w_edge` must be given together")
    return _DenseGATv2Logits.apply(xr, xl, attr, w_edge, att, negative_slope, chunk_elements)
