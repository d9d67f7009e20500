"""Fused, chunked GATv2 kernels for arbitrary (sparse) graphs.

GATv2's message passing materialises several ``[E, H, C]`` tensors (gathered source and
target features, the pre-activation, its LeakyReLU, the messages) and autograd keeps them
until backward. The two functions here process the edges in chunks so each ``[E_c, H, C]``
temporary stays in cache, keep only ``[E, H]`` tensors between forward and backward, and
recompute the rest chunk by chunk in backward:

- :func:`fused_gatv2_logits`: ``e[k, h] = Σ_c a[h, c] · LeakyReLU(xr[dst_k] + xl[src_k] +
  attr_k W)[h, c]``;
- :func:`fused_gatv2_aggregate`: ``out[i] = Σ_{k: dst_k = i} alpha[k, h] · xl[src_k]``.

Both are first-order differentiable in every tensor input (no double backward). They use
``index_add_``, which is deterministic on CPU.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

#: ``[E_c, H, C]`` elements per chunk (2 MiB of float32): a chunk and its temporaries stay
#: near a core's L2 cache. Larger chunks spill to memory (16 MiB chunks make logits +
#: aggregation, forward + backward over 7,168 edges, 1.4-1.8x slower); smaller ones pay
#: per-chunk overhead.
CHUNK_ELEMENTS = 1 << 19


def _chunks(num_edges: int, per_edge: int, chunk_elements: int) -> list[tuple[int, int]]:
    step = max(1, chunk_elements // max(1, per_edge))
    return [(e0, min(num_edges, e0 + step)) for e0 in range(0, num_edges, step)]


def _preactivation(
    xr: Tensor,
    xl: Tensor,
    src: Tensor,
    dst: Tensor,
    attr: Tensor | None,
    w_edge: Tensor | None,
) -> Tensor:
    s = xr.index_select(0, dst).add_(xl.index_select(0, src))  # [E_c, H, C]
    if attr is not None and w_edge is not None:
        s += (attr @ w_edge.reshape(attr.size(1), -1)).view_as(s)
    return s


class _FusedLogits(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        xr: Tensor,
        xl: Tensor,
        attr: Tensor | None,
        w_edge: Tensor | None,
        att: Tensor,
        src: Tensor,
        dst: Tensor,
        negative_slope: float,
        chunk_elements: int,
    ) -> Tensor:
        _, H, C = xl.shape
        logits = xl.new_empty(src.numel(), H)
        for e0, e1 in _chunks(src.numel(), H * C, chunk_elements):
            a = None if attr is None else attr[e0:e1]
            s = _preactivation(xr, xl, src[e0:e1], dst[e0:e1], a, w_edge)
            s = F.leaky_relu_(s, negative_slope)
            logits[e0:e1] = torch.einsum("ehc,hc->eh", s, att)
        ctx.save_for_backward(xr, xl, attr, w_edge, att, src, dst)
        ctx.negative_slope = negative_slope
        ctx.chunk_elements = chunk_elements
        return logits

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        xr, xl, attr, w_edge, att, src, dst = ctx.saved_tensors
        slope = ctx.negative_slope
        need_xr, need_xl, need_attr, need_w, need_att = ctx.needs_input_grad[:5]
        _, H, C = xl.shape
        d_xr = torch.zeros_like(xr) if need_xr else None
        d_xl = torch.zeros_like(xl) if need_xl else None
        d_attr = torch.empty_like(attr) if need_attr and attr is not None else None
        d_w = torch.zeros_like(w_edge) if need_w and w_edge is not None else None
        d_att = torch.zeros_like(att) if need_att else None
        for e0, e1 in _chunks(src.numel(), H * C, ctx.chunk_elements):
            a = None if attr is None else attr[e0:e1]
            s_c, d_c = src[e0:e1], dst[e0:e1]
            s = _preactivation(xr, xl, s_c, d_c, a, w_edge)
            g = grad[e0:e1]
            if d_att is not None:
                act = F.leaky_relu(s, slope).to(g.dtype)
                d_att += torch.einsum("eh,ehc->hc", g, act).to(d_att.dtype)
            ds = torch.ops.aten.leaky_relu_backward(
                g.unsqueeze(-1) * att, s.to(att.dtype), slope, False
            )
            # Under autocast the projections are bfloat16 while att, attr and w_edge stay
            # float32, and the backward runs outside autocast: accumulate in ds' dtype and
            # cast into each gradient's own.
            if d_xr is not None:
                d_xr.index_add_(0, d_c, ds.to(d_xr.dtype))
            if d_xl is not None:
                d_xl.index_add_(0, s_c, ds.to(d_xl.dtype))
            if a is not None and w_edge is not None:
                flat = ds.reshape(e1 - e0, -1)
                if d_w is not None:
                    d_w += (a.t().to(flat.dtype) @ flat).view_as(w_edge).to(d_w.dtype)
                if d_attr is not None:
                    w = w_edge.reshape(a.size(1), -1).t().to(flat.dtype)
                    d_attr[e0:e1] = (flat @ w).to(d_attr.dtype)
        return d_xr, d_xl, d_attr, d_w, d_att, None, None, None, None


class _FusedAggregate(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        alpha: Tensor,
        xl: Tensor,
        src: Tensor,
        dst: Tensor,
        num_nodes: int,
        chunk_elements: int,
    ) -> Tensor:
        _, H, C = xl.shape
        out = xl.new_zeros(num_nodes, H, C)
        for e0, e1 in _chunks(src.numel(), H * C, chunk_elements):
            msg = xl.index_select(0, src[e0:e1]).mul_(alpha[e0:e1].unsqueeze(-1))
            out.index_add_(0, dst[e0:e1], msg)
        ctx.save_for_backward(alpha, xl, src, dst)
        ctx.chunk_elements = chunk_elements
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        alpha, xl, src, dst = ctx.saved_tensors
        need_alpha, need_xl = ctx.needs_input_grad[:2]
        _, H, C = xl.shape
        d_alpha = torch.empty_like(alpha) if need_alpha else None
        d_xl = torch.zeros_like(xl) if need_xl else None
        for e0, e1 in _chunks(src.numel(), H * C, ctx.chunk_elements):
            s_c, d_c = src[e0:e1], dst[e0:e1]
            g = grad.index_select(0, d_c)  # [E_c, H, C]
            if d_alpha is not None:
                x_src = xl.index_select(0, s_c).to(g.dtype)
                d_alpha[e0:e1] = torch.einsum("ehc,ehc->eh", g, x_src)
            if d_xl is not None:
                msg = g.mul_(alpha[e0:e1].unsqueeze(-1).to(g.dtype))  # g: a fresh gather
                d_xl.index_add_(0, s_c, msg.to(d_xl.dtype))
        return d_alpha, d_xl, None, None, None, None


def fused_gatv2_logits(
    xr: Tensor,
    xl: Tensor,
    edge_index: Tensor,
    att: Tensor,
    negative_slope: float = 0.2,
    attr: Tensor | None = None,
    w_edge: Tensor | None = None,
    chunk_elements: int = CHUNK_ELEMENTS,
) -> Tensor:
    r"""GATv2 attention logits of every edge without keeping ``[E, H, C]`` tensors.

    .. math::
        e_{k,h} = \sum_c a_{h,c}\,\mathrm{LeakyReLU}\big(x^{r}_{t_k,h,c} + x^{l}_{s_k,h,c}
        + \textstyle\sum_d A_{k,d} W_{d,h,c}\big), \qquad (s_k, t_k) = \text{edge } k

    Args:
        xr: ``[N_dst, H, C]`` target projections.
        xl: ``[N_src, H, C]`` source projections.
        edge_index: ``[2, E]`` long (row 0 source, row 1 target).
        att: ``[H, C]`` attention vector.
        negative_slope: LeakyReLU slope. (default: ``0.2``)
        attr: ``[E, D]`` edge features. (default: ``None``)
        w_edge: ``[D, H, C]`` edge projection. (default: ``None``)
        chunk_elements: ``[E_c, H, C]`` elements per chunk. (default: ``2**19``)

    Returns:
        ``[E, H]`` logits.
    """
    if (attr is None) != (w_edge is None):
        raise ValueError("`attr` and `w_edge` must be given together")
    return _FusedLogits.apply(
        xr, xl, attr, w_edge, att, edge_index[0], edge_index[1], negative_slope, chunk_elements
    )


def fused_gatv2_aggregate(
    alpha: Tensor,
    xl: Tensor,
    edge_index: Tensor,
    num_nodes: int,
    chunk_elements: int = CHUNK_ELEMENTS,
) -> Tensor:
    r"""Sum of attention-weighted messages per target without keeping ``[E, H, C]`` tensors.

    .. math::
        \mathbf{o}_{i,h} = \sum_{k : t_k = i} \alpha_{k,h}\, \mathbf{x}^{l}_{s_k,h}

    Args:
        alpha: ``[E, H]`` coefficients (attention times edge weight).
        xl: ``[N_src, H, C]`` source projections.
        edge_index: ``[2, E]`` long (row 0 source, row 1 target).
        num_nodes: number of targets ``N_dst``.
        chunk_elements: ``[E_c, H, C]`` elements per chunk. (default: ``2**19``)

    Returns:
        ``[N_dst, H, C]`` aggregated messages.
    """
    return _FusedAggregate.apply(alpha, xl, edge_index[0], edge_index[1], num_nodes, chunk_elements)
