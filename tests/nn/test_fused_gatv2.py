"""Tests for sir_pyg.nn.fused_gatv2 (chunked sparse GATv2 kernels) and the layer paths."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch_geometric.utils import scatter

from sir_pyg.nn import SparseGATv2
from sir_pyg.nn.fused_gatv2 import fused_gatv2_aggregate, fused_gatv2_logits


def reference_logits(xr, xl, edge_index, att, slope, attr, w_edge):  # type: ignore[no-untyped-def]
    s = xr[edge_index[1]] + xl[edge_index[0]]
    if attr is not None:
        s = s + torch.einsum("ed,dhc->ehc", attr, w_edge)
    return (F.leaky_relu(s, slope) * att).sum(-1)


def reference_aggregate(alpha, xl, edge_index, num_nodes):  # type: ignore[no-untyped-def]
    msg = xl[edge_index[0]] * alpha.unsqueeze(-1)
    return scatter(msg, edge_index[1], 0, num_nodes, reduce="sum")


def random_case(seed: int, n_src: int, n_dst: int, e: int, d: int | None):  # type: ignore[no-untyped-def]
    gen = torch.Generator().manual_seed(seed)
    H, C = 2, 3

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=torch.float64).requires_grad_()

    edge_index = torch.stack(
        [torch.randint(0, n_src, (e,), generator=gen), torch.randint(0, n_dst, (e,), generator=gen)]
    )
    attr = r(e, d) if d else None
    w_edge = r(d, H, C) if d else None
    return r(n_dst, H, C), r(n_src, H, C), edge_index, r(H, C), attr, w_edge


@pytest.mark.parametrize("d", [None, 1, 3])
@pytest.mark.parametrize("chunk_edges", [1, 7, 1000])
@pytest.mark.parametrize("slope", [0.2, 0.0])
def test_logits_match_reference_values_and_grads(
    d: int | None, chunk_edges: int, slope: float
) -> None:
    xr, xl, ei, att, attr, w = random_case(0, 6, 5, 40, d)
    got = fused_gatv2_logits(xr, xl, ei, att, slope, attr, w, chunk_elements=chunk_edges * 6)
    want = reference_logits(xr, xl, ei, att, slope, attr, w)
    torch.testing.assert_close(got, want)
    inputs = [t for t in (xr, xl, att, attr, w) if t is not None]
    g = torch.randn_like(want)
    got_grads = torch.autograd.grad(got, inputs, g)
    want_grads = torch.autograd.grad(want, inputs, g)
    for a, b in zip(got_grads, want_grads):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("d", [None, 2])
def test_logits_gradcheck(d: int | None) -> None:
    xr, xl, ei, att, attr, w = random_case(1, 4, 4, 12, d)

    def f(*args: torch.Tensor) -> torch.Tensor:
        a, b, c = args[:3]
        rest = args[3:] if d else (None, None)
        return fused_gatv2_logits(a, b, ei, c, 0.2, rest[0], rest[1], chunk_elements=30)

    inputs = tuple(t for t in (xr, xl, att, attr, w) if t is not None)
    assert torch.autograd.gradcheck(f, inputs)


@pytest.mark.parametrize("chunk_edges", [1, 5, 1000])
def test_aggregate_matches_reference_and_gradcheck(chunk_edges: int) -> None:
    _, xl, ei, _, _, _ = random_case(2, 5, 7, 30, None)
    alpha = torch.rand(30, 2, dtype=torch.float64, requires_grad=True)
    got = fused_gatv2_aggregate(alpha, xl, ei, 7, chunk_elements=chunk_edges * 6)
    want = reference_aggregate(alpha, xl, ei, 7)
    torch.testing.assert_close(got, want)
    assert torch.autograd.gradcheck(
        lambda a, x: fused_gatv2_aggregate(a, x, ei, 7, chunk_elements=chunk_edges * 6),
        (alpha, xl),
    )


def test_logits_reject_half_edge_features() -> None:
    xr, xl, ei, att, attr, _ = random_case(3, 3, 3, 5, 1)
    with pytest.raises(ValueError, match="given together"):
        fused_gatv2_logits(xr, xl, ei, att, 0.2, attr, None)


@pytest.mark.parametrize("edge_dim", [None, 2])
def test_fused_sparse_path_equals_message_passing_path(edge_dim: int | None) -> None:
    """A registered message hook switches to PyG's propagate; both paths agree (values, grads)."""
    torch.manual_seed(0)
    n, e = 12, 50
    x = torch.randn(n, 8)
    ei = torch.randint(0, n, (2, e))
    ea = torch.randn(e, edge_dim) if edge_dim else None
    w = torch.rand(e)
    w[::4] = 0.0
    layer = SparseGATv2(8, 5, heads=3, edge_dim=edge_dim)
    results = []
    for hooked in (False, True):
        handle = layer.register_message_forward_hook(lambda *_: None) if hooked else None
        xg = x.clone().requires_grad_()
        wg = w.clone().requires_grad_()
        out, (_, alpha) = layer(xg, ei, ea, edge_weight=wg, return_attention_weights=True)
        out.pow(2).sum().backward()
        results.append((layer.last_path, out, alpha, xg.grad, wg.grad, layer.att.grad.clone()))
        layer.zero_grad()
        if handle is not None:
            handle.remove()
    (p0, *fused), (p1, *mp) = results
    assert (p0, p1) == ("sparse", "message_passing")
    for a, b in zip(fused, mp):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
