"""Tests for sir_pyg.nn.dense_gatv2_logits (fused, chunked GATv2 logits of dense graphs)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from sir_pyg.nn.dense_gatv2_logits import CHUNK_ELEMENTS, dense_gatv2_logits


def naive_logits(
    xr: torch.Tensor,
    xl: torch.Tensor,
    att: torch.Tensor,
    slope: float,
    attr: torch.Tensor | None,
    w_edge: torch.Tensor | None,
) -> torch.Tensor:
    """e[g, i, j, h] = sum_c att[h, c] * leaky(xr[g, i] + xl[g, j] + attr[g, i, j] @ W)[h, c]."""
    G, n, H, _ = xr.shape
    out = torch.zeros(G, n, n, H, dtype=xr.dtype)
    for g in range(G):
        for i in range(n):
            for j in range(n):
                s = xr[g, i] + xl[g, j]
                if attr is not None and w_edge is not None:
                    s = s + torch.einsum("d,dhc->hc", attr[g, i, j], w_edge)
                out[g, i, j] = (F.leaky_relu(s, slope) * att).sum(-1)
    return out


def make_inputs(
    seed: int, g: int, n: int, h: int, c: int, d: int | None, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, ...]:
    """Random ``xr, xl [g, n, h, c]``, ``att [h, c]`` and (if ``d``) ``attr``, ``w_edge``."""
    gen = torch.Generator().manual_seed(seed)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=dtype)

    xr, xl, att = r(g, n, h, c), r(g, n, h, c), r(h, c)
    attr = r(g, n, n, d) if d is not None else None
    w_edge = r(d, h, c) if d is not None else None
    return xr, xl, att, attr, w_edge


def chunk_elements_for(chunk: int, n: int, h: int, c: int) -> int:
    """`chunk_elements` that makes the function process `chunk` graphs at a time."""
    return chunk * n * n * h * c


@pytest.mark.parametrize("d", [None, 1, 3])
@pytest.mark.parametrize("chunk", [1, 2, 3, 100])
@pytest.mark.parametrize("slope", [0.2, 0.0, 1.5])
def test_matches_naive_formula(d: int | None, chunk: int, slope: float) -> None:
    G, n, H, C = 5, 4, 2, 3
    xr, xl, att, attr, w_edge = make_inputs(0, G, n, H, C, d)
    got = dense_gatv2_logits(
        xr, xl, att, slope, attr, w_edge, chunk_elements=chunk_elements_for(chunk, n, H, C)
    )
    want = naive_logits(xr, xl, att, slope, attr, w_edge)
    assert got.shape == (G, n, n, H)
    torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-10)


def test_float32_default_chunk_and_tiny_chunk_agree() -> None:
    G, n, H, C = 7, 6, 3, 4
    xr, xl, att, attr, w_edge = make_inputs(1, G, n, H, C, 2, dtype=torch.float32)
    default = dense_gatv2_logits(xr, xl, att, 0.2, attr, w_edge)
    tiny = dense_gatv2_logits(xr, xl, att, 0.2, attr, w_edge, chunk_elements=1)
    want = naive_logits(xr.double(), xl.double(), att.double(), 0.2, attr.double(), w_edge.double())
    torch.testing.assert_close(default.double(), want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(tiny, default, atol=1e-6, rtol=1e-6)
    assert n * n * H * C <= CHUNK_ELEMENTS  # the default really is one chunk here


@pytest.mark.parametrize("d", [None, 1, 3])
@pytest.mark.parametrize("chunk", [1, 2, 10])
def test_gradcheck_all_inputs(d: int | None, chunk: int) -> None:
    G, n, H, C = 3, 3, 2, 2  # chunk 1 and 2 are smaller than G (2 leaves a ragged last chunk)
    inputs = [t.requires_grad_() if t is not None else None for t in make_inputs(2, G, n, H, C, d)]
    xr, xl, att, attr, w_edge = inputs
    elements = chunk_elements_for(chunk, n, H, C)

    def fn(*args: torch.Tensor) -> torch.Tensor:
        r, l_, a = args[:3]
        edge = args[3:] if len(args) == 5 else (None, None)
        return dense_gatv2_logits(r, l_, a, 0.2, *edge, chunk_elements=elements)

    args = (xr, xl, att) if d is None else (xr, xl, att, attr, w_edge)
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("d", [None, 3])
def test_backward_matches_autograd_of_naive(d: int | None) -> None:
    G, n, H, C = 4, 5, 2, 3
    base = make_inputs(3, G, n, H, C, d)
    gen = torch.Generator().manual_seed(4)
    upstream = torch.randn(G, n, n, H, generator=gen, dtype=torch.float64)

    def grads(fused: bool) -> list[torch.Tensor]:
        ts = [t.clone().requires_grad_() for t in base if t is not None]
        xr, xl, att = ts[:3]
        attr, w_edge = (ts[3], ts[4]) if d is not None else (None, None)
        if fused:
            out = dense_gatv2_logits(xr, xl, att, 0.2, attr, w_edge, chunk_elements=7)
        else:
            out = naive_logits(xr, xl, att, 0.2, attr, w_edge)
        return list(torch.autograd.grad((out * upstream).sum(), ts))

    for got, want in zip(grads(True), grads(False)):
        torch.testing.assert_close(got, want, atol=1e-10, rtol=1e-10)


def test_partial_requires_grad() -> None:
    """Only some inputs need grads: the others are skipped, the needed ones still match."""
    G, n, H, C = 3, 4, 2, 2
    xr, xl, att, attr, w_edge = make_inputs(5, G, n, H, C, 2)
    xl.requires_grad_()
    w_edge.requires_grad_()
    out = dense_gatv2_logits(xr, xl, att, 0.2, attr, w_edge, chunk_elements=1)
    g_xl, g_w = torch.autograd.grad(out.sum(), [xl, w_edge])
    xl2, w2 = xl.detach().clone().requires_grad_(), w_edge.detach().clone().requires_grad_()
    ref = naive_logits(xr, xl2, att, 0.2, attr, w2)
    r_xl, r_w = torch.autograd.grad(ref.sum(), [xl2, w2])
    torch.testing.assert_close(g_xl, r_xl)
    torch.testing.assert_close(g_w, r_w)


def test_single_node_graphs_and_zero_graphs() -> None:
    xr, xl, att, attr, w_edge = make_inputs(6, 4, 1, 2, 3, 1)
    got = dense_gatv2_logits(xr, xl, att, 0.2, attr, w_edge)
    torch.testing.assert_close(got, naive_logits(xr, xl, att, 0.2, attr, w_edge))
    empty = dense_gatv2_logits(xr[:0], xl[:0], att)
    assert empty.shape == (0, 1, 1, 2)


def test_errors() -> None:
    xr, xl, att, attr, w_edge = make_inputs(7, 2, 3, 2, 2, 2)
    with pytest.raises(ValueError, match="must match"):
        dense_gatv2_logits(xr, xl[:, :2], att)
    with pytest.raises(ValueError, match="`att` must be"):
        dense_gatv2_logits(xr, xl, att[:1])
    with pytest.raises(ValueError, match="given together"):
        dense_gatv2_logits(xr, xl, att, 0.2, attr, None)
    with pytest.raises(ValueError, match="given together"):
        dense_gatv2_logits(xr, xl, att, 0.2, None, w_edge)


@pytest.mark.parametrize("d", [None, 1, 3])
@pytest.mark.parametrize("rows", [1, 2, 4])
def test_row_chunks_of_one_large_graph_match_naive_and_gradcheck(d: int | None, rows: int) -> None:
    """A graph bigger than a chunk is split into target-row ranges (ragged last range
    included); values and gradients of every input stay exact."""
    G, n, H, C = 2, 5, 2, 2
    inputs = [t.requires_grad_() if t is not None else None for t in make_inputs(8, G, n, H, C, d)]
    xr, xl, att, attr, w_edge = inputs
    elements = rows * n * H * C  # `rows` target rows per chunk, less than one graph
    got = dense_gatv2_logits(xr, xl, att, 0.2, attr, w_edge, chunk_elements=elements)
    torch.testing.assert_close(
        got, naive_logits(xr, xl, att, 0.2, attr, w_edge), atol=1e-12, rtol=1e-10
    )

    def fn(*args: torch.Tensor) -> torch.Tensor:
        edge = args[3:] if len(args) == 5 else (None, None)
        return dense_gatv2_logits(*args[:3], 0.2, *edge, chunk_elements=elements)

    args = (xr, xl, att) if d is None else (xr, xl, att, attr, w_edge)
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5)


def test_chunks_never_exceed_the_budget_beyond_one_row() -> None:
    from sir_pyg.nn.dense_gatv2_logits import _pieces

    for G, n, per_row, budget in [(3, 100, 64 * 100, 10_000), (1, 1000, 1000 * 512, 1 << 19)]:
        pieces = _pieces(G, n, per_row, budget)
        covered = sorted(
            (g, i) for g0, g1, i0, i1 in pieces for g in range(g0, g1) for i in range(i0, i1)
        )
        assert covered == [(g, i) for g in range(G) for i in range(n)]  # each row exactly once
        assert all(
            (g1 - g0) * (i1 - i0) * per_row <= max(budget, per_row) for g0, g1, i0, i1 in pieces
        )
