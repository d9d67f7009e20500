"""Tests for sir_pyg.nn.SparseGATv2 (edge-weighted GATv2, sparse path and dense fast path)."""

from __future__ import annotations

import functools
import inspect
import itertools
import re
import zlib
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import torch
import torch.nn.functional as F
from conftest import complete_edges
from torch import Tensor
from torch_geometric.nn import GATv2Conv
from torch_geometric.utils import to_torch_coo_tensor, to_torch_csr_tensor

from sir_pyg.nn import SparseGATv2
from sir_pyg.nn.fully_connected import fully_connected_layout

FILLS: list[Any] = ["mean", "add", "sum", "max", "min", "mul", 0.5, "tensor", None]
REDUCE_FILLS = ["mean", "add", "max", "min", "mul"]
BOOL_TRIPLES = list(itertools.product([True, False], repeat=3))  # bias, share_weights, residual
#: The dense path on every fully connected batch, however small or padded: most tests check
#: what the dense path computes on graphs below the default rule's crossover, where a
#: default layer takes the sparse path (the rule itself is tested in section 12).
DENSE_ANY_SIZE: dict[str, Any] = {"dense_min_elements": 0, "dense_max_padding": None}


@pytest.fixture(autouse=True)
def _seed() -> Iterator[None]:
    torch.manual_seed(0)
    yield


# ----------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------
def fill_arg(fill: Any, edge_dim: int | None) -> Any:
    """The constructor's `fill_value` for a grid entry ("tensor" -> a random tensor)."""
    if fill != "tensor":
        return fill
    return torch.randn(edge_dim) if edge_dim is not None else torch.tensor(0.7)


def random_graph(
    gen: torch.Generator, num_nodes: int, num_edges: int, self_loops: bool = False
) -> Tensor:
    """Random edges with duplicates and two isolated nodes (never fully connected);
    `num_nodes >= 4`."""
    others = torch.randperm(num_nodes, generator=gen)[2:]  # the first two stay isolated
    ei = others[torch.randint(others.numel(), (2, num_edges), generator=gen)]
    if not self_loops:
        ei = ei[:, ei[0] != ei[1]]
    ei = torch.cat([ei, others[:2].view(2, 1)], dim=1)  # at least one edge
    ei = torch.cat([ei, ei[:, torch.randint(ei.size(1), (3,), generator=gen)]], dim=1)
    return ei[:, torch.randperm(ei.size(1), generator=gen)]


def seed_of(*parts: Any) -> int:
    """A deterministic seed per parametrisation (`hash` of strings varies between runs)."""
    return zlib.crc32(repr(parts).encode())


def make_pair(in_channels: Any, out_channels: int, **kwargs: Any) -> tuple[GATv2Conv, SparseGATv2]:
    """A GATv2Conv with non-trivial parameters (bias too) and a SparseGATv2 loaded from it."""
    ref = GATv2Conv(in_channels, out_channels, **kwargs)
    with torch.no_grad():
        for p in ref.parameters():
            p.add_(0.3 * torch.randn_like(p))
    layer = SparseGATv2(in_channels, out_channels, **{**DENSE_ANY_SIZE, **kwargs})
    layer.load_state_dict(ref.state_dict())  # strict
    return ref.eval(), layer.eval()


def loops(num_nodes: int) -> Tensor:
    return torch.arange(num_nodes).repeat(2, 1)


def weighted_reference(
    ref: GATv2Conv, x: Tensor, ei: Tensor, ea: Tensor | None, w: Tensor
) -> Tensor:
    """SparseGATv2's output built from GATv2Conv: attention on the positive-weight subgraph
    (so zero-weight edges are out of the softmax denominator), each message times its weight
    (self loops weight 1). `ei` must have no self loops."""
    keep = w > 0
    sub_attr = ea[keep] if ea is not None else None
    _, (full, alpha) = ref(x, ei[:, keep], sub_attr, return_attention_weights=True)
    H, C = ref.heads, ref.out_channels
    x_l = ref.lin_l(x).view(-1, H, C)
    weight = torch.cat([w[keep], w.new_ones(full.size(1) - int(keep.sum()))])
    msg = x_l[full[0]] * (alpha * weight.view(-1, 1)).unsqueeze(-1)
    out = torch.zeros(x.size(0), H, C, dtype=x.dtype).index_add(0, full[1], msg)
    out = out.reshape(-1, H * C) if ref.concat else out.mean(dim=1)
    if ref.res is not None:
        out = out + ref.res(x)
    if ref.bias is not None:
        out = out + ref.bias
    return out


def grads(
    layer: SparseGATv2,
    x: Tensor,
    ei: Tensor,
    ea: Tensor | None,
    w: Tensor | None,
    upstream: Tensor,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Output and gradients of `(out * upstream).sum()` w.r.t. inputs and parameters."""
    leaves = {"x": x.detach().clone().requires_grad_()}
    if ea is not None:
        leaves["edge_attr"] = ea.detach().clone().requires_grad_()
    if w is not None:
        leaves["edge_weight"] = w.detach().clone().requires_grad_()
    out = layer(leaves["x"], ei, leaves.get("edge_attr"), leaves.get("edge_weight"))
    params = dict(layer.named_parameters())
    targets = {**leaves, **params}
    got = torch.autograd.grad((out * upstream).sum(), list(targets.values()), allow_unused=True)
    result = {
        k: (g if g is not None else torch.zeros_like(v)) for (k, v), g in zip(targets.items(), got)
    }
    return out.detach(), result


def assert_grads_close(a: dict[str, Tensor], b: dict[str, Tensor], atol: float = 1e-5) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=atol, rtol=1e-4, msg=lambda m, k=k: f"{k}: {m}")


# ----------------------------------------------------------------------------------------
# 1. Drop-in for GATv2Conv
# ----------------------------------------------------------------------------------------
def test_constructor_and_state_dict_match_gatv2conv() -> None:
    ours = inspect.signature(SparseGATv2.__init__).parameters
    for name, param in inspect.signature(GATv2Conv.__init__).parameters.items():
        assert name in ours, name
        if param.default is not inspect.Parameter.empty:
            assert ours[name].default == param.default, name
    for kwargs in [
        {},
        dict(heads=3, edge_dim=2, residual=True, share_weights=True),
        dict(bias=False, concat=False, heads=2),
    ]:
        ref = GATv2Conv(5, 4, **kwargs)
        layer = SparseGATv2(5, 4, **kwargs)
        assert list(ref.state_dict()) == list(layer.state_dict())
        layer.load_state_dict(ref.state_dict(), strict=True)
        assert isinstance(layer, GATv2Conv)


@pytest.mark.parametrize("graph", ["random", "fully_connected"])
@pytest.mark.parametrize("fill", FILLS, ids=str)
def test_matches_gatv2conv_over_constructor_grid(fill: Any, graph: str) -> None:
    """Every heads/concat/edge_dim/add_self_loops combination, each with two different
    bias/share_weights/residual triples (every triple six times per fill value); outputs and
    returned attention equal GATv2Conv's."""
    gen = torch.Generator().manual_seed(seed_of(fill, graph))
    core = itertools.product([1, 3], [True, False], [None, 1, 3], [True, False], [0, 4])
    for idx, (heads, concat, edge_dim, add_loops, shift) in enumerate(core):
        bias, share, residual = BOOL_TRIPLES[(idx // 2 + shift + FILLS.index(fill)) % 8]
        ref, layer = make_pair(
            5,
            4,
            negative_slope=(0.2, 0.05)[idx % 2],
            heads=heads,
            concat=concat,
            edge_dim=edge_dim,
            add_self_loops=add_loops,
            fill_value=fill_arg(fill, edge_dim),
            bias=bias,
            share_weights=share,
            residual=residual,
        )
        if graph == "random":
            num_nodes = int(torch.randint(4, 12, (1,), generator=gen))
            ei = random_graph(gen, num_nodes, 3 * num_nodes)
        else:
            sizes = torch.randint(1, 7, (4,), generator=gen).tolist()
            num_nodes, ei = sum(sizes), complete_edges(sizes, gen)
        x = torch.randn(num_nodes, 5, generator=gen)
        ea = torch.randn(ei.size(1), edge_dim, generator=gen) if edge_dim else None
        want, (want_ei, want_alpha) = ref(x, ei, ea, return_attention_weights=True)
        got, (got_ei, got_alpha) = layer(x, ei, ea, return_attention_weights=True)
        assert layer.last_path == ("sparse" if graph == "random" else "dense")
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        assert torch.equal(got_ei, want_ei)
        torch.testing.assert_close(got_alpha, want_alpha, atol=1e-5, rtol=1e-5)
        # Without return_attention_weights, the same output.
        torch.testing.assert_close(layer(x, ei, ea), want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("graph", ["random", "fully_connected"])
def test_gradients_match_gatv2conv(graph: str) -> None:
    gen = torch.Generator().manual_seed(1)
    for fill, concat, residual in itertools.product(
        ["mean", "max", 0.5], [True, False], [True, False]
    ):
        ref, layer = make_pair(
            4, 3, heads=2, edge_dim=2, fill_value=fill, concat=concat, residual=residual
        )
        if graph == "random":
            num_nodes, ei = 10, random_graph(gen, 10, 30)
        else:
            num_nodes, ei = 12, complete_edges([5, 1, 6], gen)
        x = torch.randn(num_nodes, 4, generator=gen)
        ea = torch.randn(ei.size(1), 2, generator=gen)
        upstream = torch.randn(num_nodes, 6 if concat else 3, generator=gen)
        out, g = grads(layer, x, ei, ea, None, upstream)
        ref_out, ref_g = grads(ref, x, ei, ea, None, upstream)  # type: ignore[arg-type]
        torch.testing.assert_close(out, ref_out, atol=1e-5, rtol=1e-5)
        assert_grads_close(g, ref_g)


@pytest.mark.parametrize("fill", ["mean", "add", "max", "min", "mul", 0.5, "tensor"], ids=str)
@pytest.mark.parametrize("add_loops", [True, False])
def test_input_self_loops_are_masked_and_the_returned_attention_is_gatv2convs(
    fill: Any, add_loops: bool
) -> None:
    """Input self loops are masked inside the layer (static shapes), and the attention it
    returns is GATv2Conv's: those loops removed, one added per node, same coefficients."""
    gen = torch.Generator().manual_seed(2)
    for edge_dim, heads in [(None, 1), (2, 3)]:
        ref, layer = make_pair(
            4, 3, heads=heads, edge_dim=edge_dim, add_self_loops=add_loops,
            fill_value=fill_arg(fill, edge_dim),
        )  # fmt: skip
        num_nodes = 9
        ei = random_graph(gen, num_nodes, 25)
        ei = torch.cat([ei, torch.tensor([[0, 3, 3, 5], [0, 3, 3, 5]])], dim=1)  # dup loop too
        ei = ei[:, torch.randperm(ei.size(1), generator=gen)]
        is_loop = ei[0] == ei[1]
        x = torch.randn(num_nodes, 4, generator=gen)
        ea = torch.randn(ei.size(1), edge_dim, generator=gen) if edge_dim else None
        want, (want_ei, want_alpha) = ref(x, ei, ea, return_attention_weights=True)
        got, (got_ei, got_alpha) = layer(x, ei, ea, return_attention_weights=True)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        assert torch.equal(got_ei, want_ei)
        torch.testing.assert_close(got_alpha, want_alpha, atol=1e-5, rtol=1e-5)
        if add_loops:
            kept = ei[:, ~is_loop]
            assert torch.equal(got_ei, torch.cat([kept, loops(num_nodes)], dim=1))


@pytest.mark.parametrize("fill", ["mean", "max", "mul", 0.5, "tensor"], ids=str)
@pytest.mark.parametrize("edge_dim", [None, 2])
def test_bipartite_matches_gatv2conv(fill: Any, edge_dim: int | None) -> None:
    gen = torch.Generator().manual_seed(3)
    cases: list[tuple[Any, int, int, dict[str, Any]]] = [
        ((3, 5), 7, 4, dict(residual=True)),
        ((3, 5), 5, 5, dict(residual=False, heads=2)),
        ((4, 4), 6, 3, dict(share_weights=True, concat=False, heads=2)),
        ((3, 5), 5, 5, dict(add_self_loops=False, residual=True)),
    ]
    if edge_dim is None or not isinstance(fill, str):
        # More targets than sources (GATv2Conv itself fails here for reduce fills + edge_attr).
        cases.append(((3, 5), 4, 6, dict(residual=True)))
    for in_channels, n_src, n_dst, extra in cases:
        ref, layer = make_pair(
            in_channels, 3, edge_dim=edge_dim, fill_value=fill_arg(fill, edge_dim), **extra
        )
        E = 20
        ei = torch.stack(
            [torch.randint(n_src, (E,), generator=gen), torch.randint(n_dst, (E,), generator=gen)]
        )
        xs = torch.randn(n_src, in_channels[0], generator=gen)
        xd = torch.randn(n_dst, in_channels[1], generator=gen)
        ea = torch.randn(E, edge_dim, generator=gen) if edge_dim else None
        want, (want_ei, want_alpha) = ref((xs, xd), ei, ea, return_attention_weights=True)
        got, (got_ei, got_alpha) = layer((xs, xd), ei, ea, return_attention_weights=True)
        assert layer.last_path == "sparse"
        assert got.shape == (n_dst, want.size(1))
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        if not bool((ei[0] == ei[1]).any()) or not extra.get("add_self_loops", True):
            assert torch.equal(got_ei, want_ei)
            torch.testing.assert_close(got_alpha, want_alpha, atol=1e-5, rtol=1e-5)


def test_bipartite_with_edge_weight_matches_reference() -> None:
    gen = torch.Generator().manual_seed(4)
    ref, layer = make_pair((3, 5), 4, heads=2, add_self_loops=False)
    xs, xd = torch.randn(6, 3, generator=gen), torch.randn(4, 5, generator=gen)
    ei = torch.stack(
        [torch.randint(6, (15,), generator=gen), torch.randint(4, (15,), generator=gen)]
    )
    w = torch.rand(15, generator=gen) + 0.1
    w[:4] = 0.0
    keep = w > 0
    _, (_, alpha) = ref((xs, xd), ei[:, keep], return_attention_weights=True)
    x_l = ref.lin_l(xs).view(-1, 2, 4)
    msg = x_l[ei[0, keep]] * (alpha * w[keep].view(-1, 1)).unsqueeze(-1)
    want = torch.zeros(4, 2, 4).index_add(0, ei[1, keep], msg).reshape(4, 8) + ref.bias
    torch.testing.assert_close(layer((xs, xd), ei, edge_weight=w), want, atol=1e-5, rtol=1e-5)


def test_bipartite_missing_target_features_raises() -> None:
    layer = SparseGATv2((3, 5), 4)
    with pytest.raises(ValueError, match=r"x\[1\]"):
        layer((torch.randn(4, 3), None), torch.tensor([[0], [0]]))


@pytest.mark.parametrize("graph", ["random", "fully_connected"])
def test_lazy_in_channels(graph: str) -> None:
    gen = torch.Generator().manual_seed(5)
    if graph == "random":
        num_nodes, ei = 8, random_graph(gen, 8, 20)
    else:
        num_nodes, ei = 9, complete_edges([4, 5], gen)
    x = torch.randn(num_nodes, 6, generator=gen)
    ea = torch.randn(ei.size(1), 2, generator=gen)
    ref = GATv2Conv(-1, 4, heads=2, edge_dim=2, residual=True)
    ref(x, ei, ea)  # materialise
    # Initialise a lazy layer by a forward call, then load; and load into an unmaterialised one.
    lazy = SparseGATv2(-1, 4, heads=2, edge_dim=2, residual=True, **DENSE_ANY_SIZE)
    assert lazy(x, ei, ea).shape == (num_nodes, 8)
    assert lazy.last_path == ("sparse" if graph == "random" else "dense")
    lazy.load_state_dict(ref.state_dict())
    fresh = SparseGATv2(-1, 4, heads=2, edge_dim=2, residual=True)
    fresh.load_state_dict(ref.state_dict())
    want = ref(x, ei, ea)
    torch.testing.assert_close(lazy(x, ei, ea), want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(fresh(x, ei, ea), want, atol=1e-5, rtol=1e-5)
    # Lazy bipartite.
    bip = SparseGATv2((-1, -1), 4)
    out = bip((x, x[:5]), ei[:, ei[1] < 5])
    assert out.shape == (5, 4) and bool(torch.isfinite(out).all())


@pytest.mark.parametrize("graph", ["random", "fully_connected"])
def test_one_dimensional_edge_attr(graph: str) -> None:
    gen = torch.Generator().manual_seed(6)
    ref, layer = make_pair(4, 3, heads=2, edge_dim=1, fill_value="mean")
    if graph == "random":
        num_nodes, ei = 9, random_graph(gen, 9, 20)
    else:
        num_nodes, ei = 7, complete_edges([3, 4], gen)
    x = torch.randn(num_nodes, 4, generator=gen)
    ea = torch.randn(ei.size(1), generator=gen)
    torch.testing.assert_close(layer(x, ei, ea), ref(x, ei, ea), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(layer(x, ei, ea), layer(x, ei, ea.view(-1, 1)))


@pytest.mark.parametrize("num_nodes", [0, 5])
def test_no_edges(num_nodes: int) -> None:
    ref, layer = make_pair(3, 4, heads=2, edge_dim=2, residual=True)
    x = torch.randn(num_nodes, 3)
    ei = torch.empty(2, 0, dtype=torch.long)
    ea, w = torch.randn(0, 2), torch.rand(0)
    want = ref(x, ei, ea)
    torch.testing.assert_close(layer(x, ei, ea), want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(layer(x, ei, ea, w), want, atol=1e-5, rtol=1e-5)
    assert layer.last_path == ("dense" if num_nodes else "sparse")  # singletons are complete


def test_dropout_eval_and_training() -> None:
    gen = torch.Generator().manual_seed(7)
    ref, layer = make_pair(4, 3, heads=2, dropout=0.5, edge_dim=2)
    num_nodes, ei = 10, random_graph(gen, 10, 30)
    x = torch.randn(num_nodes, 4, generator=gen)
    ea = torch.randn(ei.size(1), 2, generator=gen)
    torch.testing.assert_close(layer(x, ei, ea), ref(x, ei, ea), atol=1e-5, rtol=1e-5)
    # Training mode on the sparse path: dropout draws the same mask as GATv2Conv's.
    ref.train()
    layer.train()
    torch.manual_seed(11)
    want = ref(x, ei, ea)
    torch.manual_seed(11)
    got = layer(x, ei, ea)
    assert layer.last_path == "sparse"
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(got, layer(x, ei, ea))  # dropout is really active


@pytest.mark.parametrize("to_sparse", [to_torch_coo_tensor, to_torch_csr_tensor])
@pytest.mark.parametrize("add_loops", [True, False])
def test_torch_sparse_adjacency_matches_gatv2conv(to_sparse: Any, add_loops: bool) -> None:
    gen = torch.Generator().manual_seed(8)
    ref, layer = make_pair(4, 3, heads=2, add_self_loops=add_loops, residual=True)
    num_nodes = 8
    ei = random_graph(gen, num_nodes, 20, self_loops=True)
    x = torch.randn(num_nodes, 4, generator=gen)
    # Values other than 1 are ignored by GATv2Conv: they must be ignored here too.
    adj = to_sparse(ei.flip(0), torch.rand(ei.size(1), generator=gen) * 3, size=(num_nodes,) * 2)
    want, (want_adj, want_alpha) = ref(x, adj, return_attention_weights=True)
    got, (got_adj, got_alpha) = layer(x, adj, return_attention_weights=True)
    assert layer.last_path == "pyg"
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got_alpha, want_alpha, atol=1e-5, rtol=1e-5)
    assert got_adj.layout == want_adj.layout
    torch.testing.assert_close(got_adj.to_dense(), want_adj.to_dense(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(layer(x, adj), want, atol=1e-5, rtol=1e-5)


def test_fast_path_off_uses_sparse_path() -> None:
    ref, layer = make_pair(4, 3, heads=2)
    layer.fast_path = False
    x, ei = torch.randn(7, 4), complete_edges([3, 4])
    torch.testing.assert_close(layer(x, ei), ref(x, ei), atol=1e-5, rtol=1e-5)
    assert layer.last_path == "sparse"
    assert SparseGATv2(4, 3, fast_path=False).fast_path is False


# ----------------------------------------------------------------------------------------
# 2. Zero-weight guarantee and the softmax denominator
# ----------------------------------------------------------------------------------------
def zero_weight_case(
    gen: torch.Generator, kind: str, edge_dim: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """x, edge_index, edge_attr, node weights (some exactly 0) and w = nw[src] * nw[dst]."""
    if kind == "random":
        num_nodes = int(torch.randint(4, 16, (1,), generator=gen))
        ei = random_graph(
            gen, num_nodes, int(torch.randint(num_nodes, 4 * num_nodes, (1,), generator=gen))
        )
    else:
        sizes = torch.randint(1, 9, (int(torch.randint(1, 5, (1,), generator=gen)),), generator=gen)
        num_nodes, ei = int(sizes.sum()), complete_edges(sizes.tolist(), gen)
    x = torch.randn(num_nodes, 4, generator=gen)
    ea = torch.randn(ei.size(1), edge_dim, generator=gen)
    nw = torch.rand(num_nodes, generator=gen) + 0.05
    nw[torch.rand(num_nodes, generator=gen) < 0.4] = 0.0
    nw[0] = 0.0  # at least one removed node
    return x, ei, ea, nw, nw[ei[0]] * nw[ei[1]]


@pytest.mark.parametrize("fill", FILLS, ids=str)
@pytest.mark.parametrize("kind", ["fully_connected", "fully_connected_sparse", "random"])
def test_zero_weight_nodes_have_no_influence(fill: Any, kind: str) -> None:
    gen = torch.Generator().manual_seed(seed_of(fill, kind))
    for trial in range(8):
        heads, concat, add_loops, residual = (
            int(torch.randint(1, 4, (1,), generator=gen)),
            trial % 2 == 0,
            trial % 4 != 3,
            trial % 3 == 0,
        )
        edge_dim = 2
        layer = SparseGATv2(
            4, 3, heads=heads, concat=concat, edge_dim=edge_dim, add_self_loops=add_loops,
            fill_value=fill_arg(fill, edge_dim), residual=residual,
            fast_path=kind != "fully_connected_sparse", **DENSE_ANY_SIZE,
        ).eval()  # fmt: skip
        x, ei, ea, nw, w = zero_weight_case(gen, "random" if kind == "random" else "fc", edge_dim)
        removed = nw == 0
        touching = removed[ei[0]] | removed[ei[1]]
        assert bool((w[touching] == 0).all()) and bool((w[~touching] > 0).all())
        x2 = x.clone()
        x2[removed] = 1e3 * torch.randn(int(removed.sum()), 4, generator=gen)
        ea2 = ea.clone()
        ea2[touching] = 1e3 * torch.randn(int(touching.sum()), edge_dim, generator=gen)
        out = layer(x, ei, ea, w)
        path = layer.last_path
        out2 = layer(x2, ei, ea2, w)
        assert path == layer.last_path == ("dense" if kind == "fully_connected" else "sparse")
        assert bool(torch.isfinite(out2).all())
        torch.testing.assert_close(out2[~removed], out[~removed], atol=1e-6, rtol=0)
        # And no gradient flows from kept nodes' outputs into removed nodes' inputs.
        xg, eag = x2.clone().requires_grad_(), ea2.clone().requires_grad_()
        g_x, g_ea = torch.autograd.grad(layer(xg, ei, eag, w)[~removed].sum(), [xg, eag])
        assert bool((g_x[removed] == 0).all()) and bool((g_ea[touching] == 0).all())


@pytest.mark.parametrize("fill", [*REDUCE_FILLS, 0.5], ids=str)
@pytest.mark.parametrize("graph", ["random", "fully_connected"])
def test_binary_weights_equal_gatv2conv_on_the_subgraph(fill: Any, graph: str) -> None:
    """Weights in {0, 1}: the output equals GATv2Conv on the graph without the zero-weight
    edges, for every node (so those edges are out of the softmax denominator and the
    self-loop fill), and their attention is exactly 0."""
    gen = torch.Generator().manual_seed(9)
    for heads, add_loops in [(1, True), (3, True), (2, False)]:
        ref, layer = make_pair(
            4, 3, heads=heads, edge_dim=2, fill_value=fill, add_self_loops=add_loops
        )
        if graph == "random":
            num_nodes, ei = 11, random_graph(gen, 11, 40)
        else:
            num_nodes, ei = 13, complete_edges([6, 1, 4, 2], gen)
        E = ei.size(1)
        x = torch.randn(num_nodes, 4, generator=gen)
        ea = torch.randn(E, 2, generator=gen)
        w = (torch.rand(E, generator=gen) < 0.6).float()
        keep = w > 0
        got, (got_ei, got_alpha) = layer(x, ei, ea, w, return_attention_weights=True)
        assert layer.last_path == ("sparse" if graph == "random" else "dense")
        assert torch.equal(got_ei, torch.cat([ei, loops(num_nodes)], 1) if add_loops else ei)
        want, (_, want_alpha) = ref(x, ei[:, keep], ea[keep], return_attention_weights=True)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        assert bool((got_alpha[:E][~keep] == 0).all())
        kept_alpha = torch.cat([got_alpha[:E][keep], got_alpha[E:]])
        torch.testing.assert_close(kept_alpha, want_alpha, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("fill", ["mean", "max", 0.5], ids=str)
@pytest.mark.parametrize("graph", ["random", "fully_connected"])
def test_general_weights_equal_reweighted_subgraph_reference(fill: Any, graph: str) -> None:
    gen = torch.Generator().manual_seed(10)
    for heads, concat, add_loops, residual in [
        (1, True, True, False),
        (3, False, True, True),
        (2, True, False, True),
    ]:
        ref, layer = make_pair(
            4, 3, heads=heads, concat=concat, edge_dim=2, fill_value=fill,
            add_self_loops=add_loops, residual=residual,
        )  # fmt: skip
        if graph == "random":
            num_nodes, ei = 10, random_graph(gen, 10, 35)
        else:
            num_nodes, ei = 12, complete_edges([5, 3, 1, 3], gen)
        E = ei.size(1)
        x = torch.randn(num_nodes, 4, generator=gen)
        ea = torch.randn(E, 2, generator=gen)
        w = torch.rand(E, generator=gen) * 1.8 + 0.2
        w[torch.rand(E, generator=gen) < 0.3] = 0.0
        got, (_, got_alpha) = layer(x, ei, ea, w, return_attention_weights=True)
        assert layer.last_path == ("sparse" if graph == "random" else "dense")
        torch.testing.assert_close(got, weighted_reference(ref, x, ei, ea, w), atol=1e-5, rtol=1e-5)
        # The returned alpha is the effective coefficient w * softmax over kept edges.
        keep = w > 0
        _, (_, soft) = ref(x, ei[:, keep], ea[keep], return_attention_weights=True)
        eff = torch.zeros(E, heads)
        eff[keep] = soft[: int(keep.sum())] * w[keep].view(-1, 1)
        torch.testing.assert_close(got_alpha[:E], eff, atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------------------
# 3. Hand-computed tiny examples
# ----------------------------------------------------------------------------------------
def scratch_gatv2(layer: SparseGATv2, x: Tensor, ei: Tensor, ea: Tensor, w: Tensor) -> Tensor:
    """From-scratch formula (heads=1): x'_i = sum_{j in N+(i)} w_ji a_ij Theta_t x_j + bias,
    a = softmax over positive-weight incoming edges plus the self loop (weight 1), self-loop
    edge feature = mean of the positive-weight incoming edge features (0 if none)."""
    W_l, b_l = layer.lin_l.weight, layer.lin_l.bias
    W_r, b_r = layer.lin_r.weight, layer.lin_r.bias
    W_e = layer.lin_edge.weight
    att = layer.att.view(-1)
    out = []
    for i in range(x.size(0)):
        terms: list[tuple[float, Tensor, Tensor]] = []  # (weight, theta_t x_j, edge feature)
        incoming = [e for e in range(ei.size(1)) if int(ei[1, e]) == i and float(w[e]) > 0]
        for e in incoming:
            terms.append((float(w[e]), W_l @ x[ei[0, e]] + b_l, ea[e]))
        loop_feat = torch.stack([ea[e] for e in incoming]).mean(0) if incoming else ea[0] * 0
        terms.append((1.0, W_l @ x[i] + b_l, loop_feat))
        target = W_r @ x[i] + b_r
        logits = torch.stack(
            [att @ F.leaky_relu(target + src + W_e @ feat, 0.2) for _, src, feat in terms]
        )
        alpha = torch.softmax(logits, dim=0)
        out.append(sum(wt * a * src for (wt, src, _), a in zip(terms, alpha)) + layer.bias)
    return torch.stack(out)


@pytest.mark.parametrize("fast_path", [True, False])
def test_hand_computed_examples(fast_path: bool) -> None:
    layer = SparseGATv2(
        3, 2, heads=1, edge_dim=1, fill_value="mean", fast_path=fast_path, **DENSE_ANY_SIZE
    )
    layer = layer.double().eval()
    with torch.no_grad():
        layer.bias.copy_(torch.tensor([0.3, -0.2]))
    gen = torch.Generator().manual_seed(12)
    x = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    # Not fully connected: 0->1 (w .5), 2->1 (w 0), 1->0 (w 2), 0->2 (w 1), 2->0 (w .25).
    ei = torch.tensor([[0, 2, 1, 0, 2], [1, 1, 0, 2, 0]])
    ea = torch.randn(5, 1, generator=gen, dtype=torch.float64)
    w = torch.tensor([0.5, 0.0, 2.0, 1.0, 0.25], dtype=torch.float64)
    torch.testing.assert_close(layer(x, ei, ea, w), scratch_gatv2(layer, x, ei, ea, w))
    assert layer.last_path == "sparse"
    # Fully connected 3 nodes (dense path when allowed), two zero weights.
    ei = complete_edges([3])
    ea = torch.randn(6, 1, generator=gen, dtype=torch.float64)
    w = torch.tensor([0.0, 1.5, 0.7, 0.0, 1.0, 3.0], dtype=torch.float64)
    torch.testing.assert_close(layer(x, ei, ea, w), scratch_gatv2(layer, x, ei, ea, w))
    assert layer.last_path == ("dense" if fast_path else "sparse")
    # By hand for node 0 of a 2-node graph whose only incoming edge has weight 0: the self
    # loop (feature 0) takes all the attention, so x'_0 = Theta_t x_0 + bias.
    ei = torch.tensor([[0, 1], [1, 0]])
    out = layer(x[:2], ei, ea[:2], torch.tensor([1.0, 0.0], dtype=torch.float64))
    want0 = layer.lin_l.weight @ x[0] + layer.lin_l.bias + layer.bias
    torch.testing.assert_close(out[0], want0)


@pytest.mark.parametrize("graph", ["random", "fully_connected"])
def test_constant_weight_scales_messages(graph: str) -> None:
    """All weights c (no self loops): the softmax is unchanged, so out - bias scales by c."""
    gen = torch.Generator().manual_seed(13)
    ref, layer = make_pair(4, 3, heads=2, edge_dim=2, add_self_loops=False)
    num_nodes, ei = (
        (9, random_graph(gen, 9, 30)) if graph == "random" else (8, complete_edges([3, 5], gen))
    )
    x = torch.randn(num_nodes, 4, generator=gen)
    ea = torch.randn(ei.size(1), 2, generator=gen)
    base = ref(x, ei, ea) - ref.bias
    for c in [0.25, 1.0, 3.0]:
        got = layer(x, ei, ea, torch.full((ei.size(1),), c)) - layer.bias
        torch.testing.assert_close(got, c * base, atol=1e-5, rtol=1e-5)
    # With self loops (weight 1), a node's loop message is not scaled: out = c*msgs + loop.
    ref2, layer2 = make_pair(4, 3, heads=1, edge_dim=2)
    w = torch.full((ei.size(1),), 2.0)
    torch.testing.assert_close(
        layer2(x, ei, ea, w), weighted_reference(ref2, x, ei, ea, w), atol=1e-5, rtol=1e-5
    )


# ----------------------------------------------------------------------------------------
# 4. Gradients
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("fast_path", [True, False])
@pytest.mark.parametrize("concat", [True, False])
def test_edge_weight_gradients_finite_zero_at_zero_and_analytic(
    fast_path: bool, concat: bool
) -> None:
    gen = torch.Generator().manual_seed(14)
    layer = SparseGATv2(
        4, 3, heads=2, concat=concat, edge_dim=2, fast_path=fast_path, **DENSE_ANY_SIZE
    ).eval()
    num_nodes, ei = 11, complete_edges([4, 1, 6], gen)
    E = ei.size(1)
    x = torch.randn(num_nodes, 4, generator=gen)
    ea = torch.randn(E, 2, generator=gen)
    w = torch.rand(E, generator=gen) + 0.1
    w[torch.rand(E, generator=gen) < 0.3] = 0.0
    w.requires_grad_()
    out, (_, alpha) = layer(x, ei, ea, w, return_attention_weights=True)
    assert layer.last_path == ("dense" if fast_path else "sparse")
    upstream = torch.randn(out.shape, generator=gen)
    (g_w,) = torch.autograd.grad((out * upstream).sum(), [w])
    assert bool(torch.isfinite(g_w).all())
    zero = w.detach() == 0
    assert bool((g_w[zero] == 0).all())
    # d out_i / d w_ji = alpha_ij Theta_t x_j  (alpha before weighting = effective / w).
    H, C = 2, 3
    x_l = layer.lin_l(x).view(-1, H, C).detach()
    up = upstream.view(-1, H, C) if concat else upstream.view(-1, 1, C).expand(-1, H, C) / H
    soft = alpha[:E].detach() / w.detach().clamp_min(1e-30).view(-1, 1)
    want = (soft.unsqueeze(-1) * x_l[ei[0]] * up[ei[1]]).sum(dim=(1, 2))
    torch.testing.assert_close(g_w[~zero], want[~zero], atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("graph", ["random", "fully_connected"])
@pytest.mark.parametrize("fill", ["mean", "max"])
def test_gradcheck_float64(graph: str, fill: str) -> None:
    gen = torch.Generator().manual_seed(15)
    layer = SparseGATv2(3, 2, heads=2, edge_dim=2, fill_value=fill, residual=True, **DENSE_ANY_SIZE)
    layer = layer.double().eval()
    if graph == "random":
        num_nodes, ei = 6, random_graph(gen, 6, 10)
    else:
        num_nodes, ei = 5, complete_edges([3, 2], gen)
    E = ei.size(1)
    x = torch.randn(num_nodes, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    ea = torch.randn(E, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    w = (torch.rand(E, generator=gen, dtype=torch.float64) + 0.5).requires_grad_()
    layer(x, ei, ea, w)
    assert layer.last_path == ("sparse" if graph == "random" else "dense")
    assert torch.autograd.gradcheck(
        lambda a, b, c: layer(a, ei, b, c), (x, ea, w), eps=1e-6, atol=1e-5
    )


def _dense_vs_sparse(
    layer: SparseGATv2,
    x: Tensor,
    ei: Tensor,
    ea: Tensor | None,
    w: Tensor | None,
    gen: torch.Generator,
) -> None:
    upstream = torch.randn(
        x.size(0),
        layer.heads * layer.out_channels if layer.concat else layer.out_channels,
        generator=gen,
    )
    layer.fast_path = True
    out_d, g_d = grads(layer, x, ei, ea, w, upstream)
    assert layer.last_path == "dense"
    _, (_, alpha_d) = layer(x, ei, ea, w, return_attention_weights=True)
    layer.fast_path = False
    out_s, g_s = grads(layer, x, ei, ea, w, upstream)
    assert layer.last_path == "sparse"
    _, (_, alpha_s) = layer(x, ei, ea, w, return_attention_weights=True)
    torch.testing.assert_close(out_d, out_s, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(alpha_d, alpha_s, atol=1e-5, rtol=1e-5)
    assert_grads_close(g_d, g_s)


@pytest.mark.parametrize("fill", FILLS, ids=str)
def test_dense_gradients_equal_sparse_gradients(fill: Any) -> None:
    gen = torch.Generator().manual_seed(16)
    for idx, (heads, concat, add_loops) in enumerate(
        itertools.product([1, 3], [True, False], [True, False])
    ):
        bias, share, residual = BOOL_TRIPLES[idx]
        layer = SparseGATv2(
            4, 3, heads=heads, concat=concat, edge_dim=3, add_self_loops=add_loops,
            fill_value=fill_arg(fill, 3), bias=bias, share_weights=share, residual=residual,
            **DENSE_ANY_SIZE,
        ).eval()  # fmt: skip
        sizes = torch.randint(1, 8, (4,), generator=gen).tolist()
        ei = complete_edges(sizes, gen)
        x = torch.randn(sum(sizes), 4, generator=gen)
        ea = torch.randn(ei.size(1), 3, generator=gen)
        w = torch.rand(ei.size(1), generator=gen) + 0.1
        w[torch.rand(ei.size(1), generator=gen) < 0.3] = 0.0
        _dense_vs_sparse(layer, x, ei, ea, w if idx % 4 else None, gen)


# ----------------------------------------------------------------------------------------
# 5. Fast path = sparse path on mixed sizes
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("bucket_multiple", [1, 4])
@pytest.mark.parametrize("dropout", [0.0, 0.4])
def test_fast_path_equals_sparse_on_mixed_sizes(bucket_multiple: int, dropout: float) -> None:
    gen = torch.Generator().manual_seed(17 + bucket_multiple)
    for trial, (fill, edge_dim) in enumerate([("mean", 1), ("max", 3), (0.5, None), ("mul", 2)]):
        layer = SparseGATv2(
            5, 4, heads=2, concat=trial % 2 == 0, edge_dim=edge_dim, fill_value=fill,
            dropout=dropout, bucket_multiple=bucket_multiple, residual=trial == 1,
            **DENSE_ANY_SIZE,
        ).eval()  # fmt: skip
        sizes = [*torch.randint(1, 21, (7,), generator=gen).tolist(), 1, 20]
        sizes = [sizes[i] for i in torch.randperm(len(sizes), generator=gen).tolist()]
        ei = complete_edges(sizes, gen)
        layout = fully_connected_layout(ei, sum(sizes), bucket_multiple)
        assert layout is not None and layout.graph_size.tolist() == sizes
        if bucket_multiple == 1:
            assert layout.padding_fraction == 0.0
        x = torch.randn(sum(sizes), 5, generator=gen)
        ea = torch.randn(ei.size(1), edge_dim, generator=gen) if edge_dim else None
        w = torch.rand(ei.size(1), generator=gen) + 0.05
        w[torch.rand(ei.size(1), generator=gen) < 0.2] = 0.0
        _dense_vs_sparse(layer, x, ei, ea, w if trial != 2 else None, gen)


# ----------------------------------------------------------------------------------------
# 8. torch.compile
# ----------------------------------------------------------------------------------------
def _compile_case() -> tuple[SparseGATv2, Tensor, Tensor, Tensor, Tensor]:
    gen = torch.Generator().manual_seed(18)
    layer = SparseGATv2(4, 3, heads=2, edge_dim=2, residual=True, **DENSE_ANY_SIZE).eval()
    ei = complete_edges([3, 5, 1], gen)
    x = torch.randn(9, 4, generator=gen)
    ea = torch.randn(ei.size(1), 2, generator=gen)
    w = torch.rand(ei.size(1), generator=gen)
    w[:5] = 0.0
    return layer, x, ei, ea, w


def test_dynamo_explain_has_no_graph_breaks() -> None:
    torch._dynamo.reset()
    layer, x, ei, ea, w = _compile_case()
    explanation = torch._dynamo.explain(layer)(x, ei, ea, w)
    assert explanation.graph_break_count == 0, explanation.break_reasons
    assert explanation.graph_count == 1
    torch._dynamo.reset()


def test_compile_fullgraph_eager_backend_matches_eager() -> None:
    torch._dynamo.reset()
    layer, x, ei, ea, w = _compile_case()
    eager = layer(x, ei, ea, w)
    assert layer.last_path == "dense"
    compiled = torch.compile(layer, fullgraph=True, backend="eager")
    got = compiled(x, ei, ea, w)
    assert layer.last_path == "message_passing"  # no host syncs while tracing
    torch.testing.assert_close(got, eager, atol=1e-5, rtol=1e-5)
    _, (got_ei, got_alpha) = compiled(x, ei, ea, w, return_attention_weights=True)
    _, (want_ei, want_alpha) = layer(x, ei, ea, w, return_attention_weights=True)
    assert torch.equal(got_ei, want_ei)
    torch.testing.assert_close(got_alpha, want_alpha, atol=1e-5, rtol=1e-5)
    xg = x.clone().requires_grad_()
    (g_compiled,) = torch.autograd.grad(compiled(xg, ei, ea, w).sum(), [xg])
    (g_eager,) = torch.autograd.grad(layer(xg, ei, ea, w).sum(), [xg])
    torch.testing.assert_close(g_compiled, g_eager, atol=1e-5, rtol=1e-5)
    torch._dynamo.reset()


@pytest.mark.slow
def test_compile_inductor_matches_eager() -> None:
    torch._dynamo.reset()
    layer, x, ei, ea, w = _compile_case()
    compiled = torch.compile(layer, fullgraph=True)
    xg = x.clone().requires_grad_()
    got = compiled(xg, ei, ea, w)
    (g_compiled,) = torch.autograd.grad(got.sum(), [xg])
    x2 = x.clone().requires_grad_()
    want = layer(x2, ei, ea, w)
    (g_eager,) = torch.autograd.grad(want.sum(), [x2])
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(g_compiled, g_eager, atol=1e-5, rtol=1e-5)
    torch._dynamo.reset()


# ----------------------------------------------------------------------------------------
# 9. AttentionExplainer
# ----------------------------------------------------------------------------------------
def test_attention_explainer() -> None:
    from torch_geometric.explain import Explainer
    from torch_geometric.explain.algorithm import AttentionExplainer

    class Net(torch.nn.Module):
        def __init__(self, conv: Callable[..., torch.nn.Module]) -> None:
            super().__init__()
            self.conv1 = conv(4, 8, heads=2)
            self.conv2 = conv(16, 3, heads=1)

        def forward(self, x: Tensor, edge_index: Tensor) -> Tensor:
            return self.conv2(self.conv1(x, edge_index).relu(), edge_index)

    ei = complete_edges([5, 4])
    x = torch.randn(9, 4)
    masks = {}
    paths: list[str] = []
    reference = Net(GATv2Conv).eval()
    for conv in (GATv2Conv, SparseGATv2):
        model = reference
        if conv is SparseGATv2:
            model = Net(functools.partial(SparseGATv2, **DENSE_ANY_SIZE)).eval()
            model.load_state_dict(reference.state_dict())
            model.conv1.register_forward_hook(lambda m, i, o: paths.append(m.last_path))
        explainer = Explainer(
            model,
            AttentionExplainer(),
            explanation_type="model",
            edge_mask_type="object",
            model_config=dict(
                mode="multiclass_classification", task_level="node", return_type="raw"
            ),
        )
        explanation = explainer(x, ei, index=2)
        masks[conv.__name__] = explanation.edge_mask
    assert "message_passing" in paths  # hooks registered: PyG propagate with its alpha
    mask = masks["SparseGATv2"]
    assert mask.shape == (ei.size(1),)
    assert bool(torch.isfinite(mask).all()) and bool((mask >= 0).all()) and bool((mask > 0).any())
    torch.testing.assert_close(mask, masks["GATv2Conv"], atol=1e-6, rtol=1e-5)
    # Without hooks the same model is back on the dense path.
    paths.clear()
    model(x, ei)
    assert paths == ["dense"]


# ----------------------------------------------------------------------------------------
# 10. Errors, 11. repr
# ----------------------------------------------------------------------------------------
def test_input_errors() -> None:
    layer = SparseGATv2(4, 3, edge_dim=2)
    no_edge = SparseGATv2(4, 3)
    x, ei = torch.randn(5, 4), complete_edges([5])
    E = ei.size(1)
    ea, w = torch.randn(E, 2), torch.rand(E)
    cases: list[tuple[str, Any]] = [
        (r"`edge_weight` must have shape \[E=20\]", lambda: layer(x, ei, ea, torch.rand(E - 1))),
        (r"`edge_weight` must have shape", lambda: layer(x, ei, ea, torch.rand(E, 1))),
        (r"`edge_weight` must be >= 0", lambda: layer(x, ei, ea, w - 2.0)),
        (
            r"`edge_weight` contains .* non-finite",
            lambda: layer(x, ei, ea, w.index_fill(0, torch.tensor([3]), float("nan"))),
        ),
        (
            r"`edge_weight` contains .* non-finite",
            lambda: layer(x, ei, ea, w.index_fill(0, torch.tensor([3]), float("inf"))),
        ),
        (
            r"`edge_weight` must be floating point",
            lambda: layer(x, ei, ea, torch.ones(E, dtype=torch.long)),
        ),
        (
            r"`edge_weight` must be floating point",
            lambda: layer(x, ei, ea, torch.ones(E, dtype=torch.bool)),
        ),
        (r"`edge_attr` must have shape \[E=20, D\]", lambda: layer(x, ei, ea[:-1])),
        (r"`edge_attr` must have shape", lambda: layer(x, ei, ea.view(E, 2, 1))),
        (
            r"`edge_attr` contains .* non-finite",
            lambda: layer(x, ei, ea.index_fill(0, torch.tensor([0]), float("nan"))),
        ),
        (r"`edge_attr` was given but the layer has `edge_dim=None`", lambda: no_edge(x, ei, ea)),
        (
            r"`x` contains .* non-finite",
            lambda: layer(x.index_fill(0, torch.tensor([1]), float("nan")), ei),
        ),
        (r"`x` must be 2-D", lambda: layer(x[0], ei)),
        (r"`edge_index` must have shape \[2, E\]", lambda: layer(x, ei[:1])),
        (r"`edge_index` must have shape \[2, E\]", lambda: layer(x, torch.cat([ei, ei[:1]]))),
        (r"`edge_index` must have shape \[2, E\]", lambda: layer(x, ei.flatten())),
        (r"`edge_index` must be a long tensor", lambda: layer(x, ei.int())),
        (r"`edge_index` must be a long tensor", lambda: layer(x, ei.float())),
        (
            r"`edge_index` refers to nodes outside",
            lambda: layer(x, ei.index_fill(1, torch.tensor([0]), 5)),
        ),
        (
            r"`edge_index` refers to nodes outside",
            lambda: layer(x, ei.index_fill(1, torch.tensor([0]), -1)),
        ),
        (r"`edge_index` refers to nodes outside", lambda: SparseGATv2((4, 4), 3)((x, x[:2]), ei)),
    ]
    for pattern, call in cases:
        with pytest.raises(ValueError, match=pattern):
            call()


def test_sparse_adjacency_with_edge_weight_raises() -> None:
    layer = SparseGATv2(4, 3)
    x, ei = torch.randn(5, 4), complete_edges([5])
    w = torch.rand(ei.size(1))
    for adj in (to_torch_coo_tensor(ei, size=(5, 5)), to_torch_csr_tensor(ei, size=(5, 5))):
        with pytest.raises(ValueError, match="`edge_weight` needs `edge_index` as a"):
            layer(x, adj, edge_weight=w)


def test_sparse_tensor_adjacency() -> None:
    torch_sparse = pytest.importorskip("torch_sparse")
    ref, layer = make_pair(4, 3, heads=2)
    x, ei = torch.randn(5, 4), complete_edges([5])
    adj = torch_sparse.SparseTensor.from_edge_index(ei.flip(0), sparse_sizes=(5, 5))
    torch.testing.assert_close(layer(x, adj), ref(x, adj), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="`edge_weight` needs"):
        layer(x, adj, edge_weight=torch.rand(ei.size(1)))


def test_constructor_errors() -> None:
    with pytest.raises(ValueError, match="`fill_value` must be"):
        SparseGATv2(4, 3, fill_value="median")
    with pytest.raises(ValueError, match="`bucket_multiple` must be >= 1"):
        SparseGATv2(4, 3, bucket_multiple=0)
    with pytest.raises(ValueError, match="`bucket_multiple` must be >= 1"):
        SparseGATv2(4, 3, bucket_multiple=-2)


def test_repr() -> None:
    text = repr(SparseGATv2(16, 8, heads=4, edge_dim=1, residual=True))
    assert text.startswith("SparseGATv2(16, 8,")
    assert "heads=4" in text and "edge_dim=1" in text and "residual=True" in text
    assert repr(SparseGATv2((3, 5), 2)).startswith("SparseGATv2((3, 5), 2,")
    assert "fast_path=False" in repr(SparseGATv2(3, 2, fast_path=False))


@pytest.fixture()
def detections(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The node counts of every fully connected layout detection, from an empty cache."""
    import sir_pyg.nn.sparse_gatv2 as module

    calls: list[int] = []

    def counting(edge_index: Tensor, num_nodes: int, bucket_multiple: int = 4) -> Any:
        calls.append(num_nodes)
        return fully_connected_layout(edge_index, num_nodes, bucket_multiple)

    monkeypatch.setattr(module, "fully_connected_layout", counting)
    monkeypatch.setattr(module, "_LAST_LAYOUT", [None])
    return calls


def test_layout_detected_once_per_edge_index_content_and_again_after_a_change(
    detections: list[int],
) -> None:
    calls = detections
    torch.manual_seed(0)
    layers = [SparseGATv2(8, 8, heads=2, **DENSE_ANY_SIZE) for _ in range(2)]
    x = torch.randn(6, 8)
    src, dst = torch.meshgrid(torch.arange(6), torch.arange(6), indexing="ij")
    edge_index = torch.stack([src[src != dst], dst[src != dst]])
    want = [layer(x, edge_index.clone()) for layer in layers]  # equal content: one detection
    assert len(calls) == 1
    calls.clear()
    got = [layer(x, edge_index) for layer in layers]  # the same content again: none
    assert calls == [] and all(layer.last_path == "dense" for layer in layers)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)
    layers[0](torch.randn(7, 8), edge_index)  # another node count: detected again
    assert calls == [7] and layers[0].last_path == "dense"  # node 6 is a singleton
    # an in-place change (here: one edge turned into a self loop) is detected again
    edge_index[1, 0] = edge_index[0, 0]
    layers[0](x, edge_index)
    assert calls == [7, 6] and layers[0].last_path == "sparse"


# ----------------------------------------------------------------------------------------
# 12. Which path: the dense path only where it is the cheaper one
# ----------------------------------------------------------------------------------------
def test_default_rule_constants_are_the_constructor_defaults() -> None:
    import sir_pyg.nn.sparse_gatv2 as module

    layer = SparseGATv2(4, 3)
    assert layer.dense_min_elements == module.DENSE_MIN_ELEMENTS == 1 << 19
    assert layer.dense_max_padding == module.DENSE_MAX_PADDING == 1.25
    assert layer.dense_max_nodes is module.DENSE_MAX_NODES is None


def test_rule_by_work_padding_and_size_and_every_choice_equals_the_sparse_path() -> None:
    gen = torch.Generator().manual_seed(30)
    # heads * out_channels = 8 elements per pair (edge or self loop)
    cases: list[tuple[list[int], dict[str, Any], str]] = [
        ([8] * 4, {"dense_min_elements": 4 * 64 * 8}, "dense"),  # exactly the minimum
        ([8] * 4, {"dense_min_elements": 4 * 64 * 8 + 1}, "sparse"),  # one element short
        ([8] * 4, {"dense_min_elements": 0, "dense_max_nodes": 8}, "dense"),
        ([8, 9], {"dense_min_elements": 0, "dense_max_nodes": 8}, "sparse"),  # one graph above
        ([8, 8, 9], {"dense_min_elements": 0, "dense_max_padding": None}, "dense"),
        ([5] * 3, {"dense_min_elements": 0}, "sparse"),  # 5 -> 8: 64 / 25 = 2.56 > 1.25
        ([5] * 3, {"dense_min_elements": 0, "dense_max_padding": 2.6}, "dense"),
        ([5] * 3, {"dense_min_elements": 0, "bucket_multiple": 1}, "dense"),  # no padding
        ([12, 11], {"dense_min_elements": 0}, "dense"),  # 288 / 265 = 1.09
        ([7] * 2, {"dense_min_elements": 0}, "sparse"),  # 64 / 49 = 1.31
        ([8] * 4, {}, "sparse"),  # the defaults: 256 pairs * 8 elements, far below a chunk
    ]
    for sizes, kwargs, path in cases:
        layer = SparseGATv2(4, 4, heads=2, edge_dim=1, **kwargs).eval()
        ei = complete_edges(sizes, gen)
        x = torch.randn(sum(sizes), 4, generator=gen)
        ea = torch.rand(ei.size(1), 1, generator=gen)
        w = torch.rand(ei.size(1), generator=gen)
        got = layer(x, ei, ea, w)
        assert layer.last_path == path, (sizes, kwargs)
        layer.fast_path = False
        torch.testing.assert_close(got, layer(x, ei, ea, w), atol=1e-5, rtol=1e-5)


def test_rule_without_self_loops_counts_edges_only() -> None:
    ei = complete_edges([8] * 4)  # 224 edges, 256 pairs with self loops
    x = torch.randn(32, 4)
    for loops, path in ((True, "dense"), (False, "sparse")):
        layer = SparseGATv2(4, 4, heads=2, add_self_loops=loops, dense_min_elements=256 * 8)
        layer(x, ei)
        assert layer.last_path == path, loops


def test_default_rule_on_the_encoders_width() -> None:
    """The SIR encoder's layers (4 heads x 128 channels): one small scene graph goes
    sparse; a training batch of 8-node graphs, or one large graph, goes dense; a batch of
    5-node graphs (padded to 8) goes sparse."""
    layer = SparseGATv2(128, 128, heads=4, concat=False, edge_dim=1).eval()
    for sizes, path in (
        ([10], "sparse"),
        ([8] * 64, "dense"),
        ([64], "dense"),
        ([5] * 64, "sparse"),
    ):
        ei = complete_edges(sizes)
        with torch.no_grad():
            layer(torch.randn(sum(sizes), 128), ei, torch.rand(ei.size(1), 1))
        assert layer.last_path == path, sizes


def test_batches_refused_by_size_skip_the_detection(detections: list[int]) -> None:
    calls = detections
    ei, x = complete_edges([8]), torch.randn(8, 4)
    SparseGATv2(4, 1, dense_min_elements=65)(x, ei)  # 64 pairs * 1 element
    SparseGATv2(4, 1, dense_min_elements=0, dense_max_nodes=7)(x, ei)  # 7 edges per node
    assert calls == []
    layer = SparseGATv2(4, 1, dense_min_elements=64, dense_max_nodes=8)
    layer(x, ei)
    assert calls == [8] and layer.last_path == "dense"


def test_rule_constructor_errors() -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({"dense_min_elements": -1}, "`dense_min_elements` must be >= 0, got -1"),
        ({"dense_max_padding": 0.5}, "`dense_max_padding` must be None or >= 1, got 0.5"),
        ({"dense_max_padding": float("nan")}, "`dense_max_padding` must be None or >= 1, got nan"),
        ({"dense_max_nodes": 0}, "`dense_max_nodes` must be None or >= 1, got 0"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=re.escape(message)):
            SparseGATv2(4, 3, **kwargs)


def test_large_graph_dense_path_equals_sparse_path() -> None:
    """A graph whose dense pre-activation exceeds one chunk (row chunks in
    dense_gatv2_logits) gives the sparse path's values and gradients."""
    gen = torch.Generator().manual_seed(31)
    layer = SparseGATv2(6, 16, heads=4, edge_dim=1, **DENSE_ANY_SIZE).eval()
    ei = complete_edges([100, 3], gen)  # 100 * 100 * 64 > 2**19 elements
    x = torch.randn(103, 6, generator=gen)
    ea = torch.rand(ei.size(1), 1, generator=gen)
    w = torch.rand(ei.size(1), generator=gen)
    w[torch.rand(ei.size(1), generator=gen) < 0.3] = 0.0
    _dense_vs_sparse(layer, x, ei, ea, w, gen)


# ----------------------------------------------------------------------------------------
# 13. The layout cache is never stale
# ----------------------------------------------------------------------------------------
def fc_edge_index(n: int) -> Tensor:
    src, dst = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    off = src != dst
    return torch.stack([src[off], dst[off]])


def test_layout_cache_sees_a_write_through_shared_numpy_memory() -> None:
    """Issue 21, finding 5: a write through a numpy buffer bumps neither pointer nor version
    counter; the second call must see the new edges (a self loop: not fully connected)."""
    torch.manual_seed(0)
    conv = SparseGATv2(8, 8, heads=2, **DENSE_ANY_SIZE).eval()
    x = torch.randn(5, 8)
    arr = fc_edge_index(5).numpy().copy()
    e = torch.from_numpy(arr)
    conv(x, e)
    assert conv.last_path == "dense"
    version, pointer = e._version, e.data_ptr()
    arr[1, 0] = arr[0, 0]
    assert (e._version, e.data_ptr()) == (version, pointer)  # invisible to torch
    got = conv(x, e)
    assert conv.last_path == "sparse"
    fresh = SparseGATv2(8, 8, heads=2, fast_path=False).eval()
    fresh.load_state_dict(conv.state_dict())
    torch.testing.assert_close(got, fresh(x, torch.from_numpy(arr.copy())), atol=0, rtol=0)


def test_layout_cache_sees_an_edge_permutation_through_numpy() -> None:
    """Still fully connected after the write, but the edges are in another order: a stale
    layout would put each edge's weight and features on the wrong pair."""
    gen = torch.Generator().manual_seed(32)
    conv = SparseGATv2(4, 3, heads=2, edge_dim=1, **DENSE_ANY_SIZE).eval()
    x = torch.randn(5, 4, generator=gen)
    arr = fc_edge_index(5).numpy().copy()
    e = torch.from_numpy(arr)
    ea = torch.rand(20, 1, generator=gen)
    w = torch.rand(20, generator=gen)
    conv(x, e, ea, w)
    arr[:] = arr[:, torch.randperm(20, generator=gen).numpy()]
    got, (_, alpha) = conv(x, e, ea, w, return_attention_weights=True)
    assert conv.last_path == "dense"
    conv.fast_path = False
    want, (_, want_alpha) = conv(x, torch.from_numpy(arr.copy()), ea, w, True)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(alpha, want_alpha, atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------------------
# 14. Wrong dtype, device or meta tensors: the same error on every path
# ----------------------------------------------------------------------------------------
PATHS = ["dense", "sparse", "message_passing"]


def path_case(path: str) -> tuple[SparseGATv2, Tensor, Tensor, Tensor, Tensor]:
    """A layer and good inputs `(x, edge_index, edge_attr, edge_weight)` that take `path`."""
    gen = torch.Generator().manual_seed(33)
    layer = SparseGATv2(4, 3, heads=2, edge_dim=2, fast_path=path != "sparse", **DENSE_ANY_SIZE)
    if path == "message_passing":
        layer.register_message_forward_hook(lambda module, inputs, output: output)
    ei = complete_edges([3, 4], gen)
    x = torch.randn(7, 4, generator=gen)
    ea = torch.randn(ei.size(1), 2, generator=gen)
    w = torch.rand(ei.size(1), generator=gen)
    layer(x, ei, ea, w)
    assert layer.last_path == path
    return layer, x, ei, ea, w


def _expect(message: str, call: Callable[[], Any], error: type[Exception] = ValueError) -> None:
    with pytest.raises(error) as info:
        call()
    assert str(info.value) == message


@pytest.mark.parametrize("path", PATHS)
def test_wrong_dtypes_are_refused_by_name_on_every_path(path: str) -> None:
    layer, x, ei, ea, w = path_case(path)
    why = "(the dtype of the layer's parameters)"
    want = f"expected torch.float32 {why}"
    for t in (torch.float64, torch.float16, torch.bfloat16):
        _expect(f"`x` has dtype {t}, {want}", lambda t=t: layer(x.to(t), ei, ea, w))
        _expect(f"`edge_attr` has dtype {t}, {want}", lambda t=t: layer(x, ei, ea.to(t), w))
        _expect(f"`edge_weight` has dtype {t}, {want}", lambda t=t: layer(x, ei, ea, w.to(t)))
    _expect(
        f"`edge_attr` has dtype torch.int64, expected torch.float32 {why}",
        lambda: layer(x, ei, ea.long(), w),
    )
    _expect(
        "`edge_index` must be a long tensor, got torch.int32", lambda: layer(x, ei.int(), ea, w)
    )
    _expect(
        "`edge_weight` must be floating point, got torch.int64", lambda: layer(x, ei, ea, w.long())
    )
    # A float64 layer takes float64 inputs, and refuses float32 ones just the same.
    double = layer.double()
    double(x.double(), ei, ea.double(), w.double())
    assert double.last_path == path
    _expect(
        "`edge_weight` has dtype torch.float32, expected torch.float64 " + why,
        lambda: double(x.double(), ei, ea.double(), w),
    )


@pytest.mark.parametrize("path", PATHS)
def test_meta_tensors_are_refused_by_name_on_every_path(path: str) -> None:
    layer, x, ei, ea, w = path_case(path)
    tail = "no data); its values are read, so it must be on a real device (cpu, cuda, ...)"
    meta = {
        "x": lambda: layer(x.to("meta"), ei, ea, w),
        "edge_index": lambda: layer(x, ei.to("meta"), ea, w),
        "edge_attr": lambda: layer(x, ei, ea.to("meta"), w),
        "edge_weight": lambda: layer(x, ei, ea, w.to("meta")),
    }
    shapes = {"x": x.shape, "edge_index": ei.shape, "edge_attr": ea.shape, "edge_weight": w.shape}
    for name, call in meta.items():
        _expect(f"`{name}` is a meta tensor (shape {list(shapes[name])}, {tail}", call)
    # A layer on the meta device: its real inputs are on the wrong device.
    on_meta = layer.to("meta")
    _expect(
        "`x` is on device cpu, expected meta (the device of the layer's parameters)",
        lambda: on_meta(x, ei, ea, w),
    )


@pytest.mark.parametrize("path", PATHS)
def test_non_tensors_are_refused_by_name_on_every_path(path: str) -> None:
    layer, x, ei, ea, w = path_case(path)
    _expect("`x` must be a torch.Tensor, got ndarray", lambda: layer(x.numpy(), ei), TypeError)
    _expect(
        "`edge_weight` must be a torch.Tensor, got list",
        lambda: layer(x, ei, ea, w.tolist()),
        TypeError,
    )
    _expect(
        "`edge_attr` must be a torch.Tensor, got list", lambda: layer(x, ei, ea.tolist()), TypeError
    )


def test_bipartite_and_adjacency_inputs_name_their_part() -> None:
    bip = SparseGATv2((4, 5), 3)
    x_src, x_dst, ei = torch.randn(6, 4), torch.randn(3, 5), torch.tensor([[0, 5], [1, 2]])
    bip((x_src, x_dst), ei)
    why = "expected torch.float32 (the dtype of the layer's parameters)"
    _expect(f"`x[0]` has dtype torch.float64, {why}", lambda: bip((x_src.double(), x_dst), ei))
    _expect(f"`x[1]` has dtype torch.float16, {why}", lambda: bip((x_src, x_dst.half()), ei))
    layer = SparseGATv2(4, 3)
    adj = to_torch_coo_tensor(complete_edges([5]), size=(5, 5))
    _expect(f"`x` has dtype torch.float64, {why}", lambda: layer(torch.randn(5, 4).double(), adj))


def test_autocast_dtype_is_accepted() -> None:
    """Under autocast the layer gets the previous op's lower-precision output."""
    layer, x, ei, ea, w = path_case("dense")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        h = torch.nn.functional.linear(x, torch.eye(4))
        assert h.dtype == torch.bfloat16
        out = layer(h, ei, ea, w)
    assert layer.last_path == "dense" and bool(torch.isfinite(out).all())
    _expect(
        "`x` has dtype torch.bfloat16, expected torch.float32 (the dtype of the layer's "
        "parameters)",
        lambda: layer(h, ei, ea, w),
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a second device (CUDA)")
@pytest.mark.parametrize("path", PATHS)
def test_wrong_devices_are_refused_by_name_on_every_path(path: str) -> None:
    layer, x, ei, ea, w = path_case(path)
    gpu = torch.device("cuda", torch.cuda.current_device())
    why = "expected cpu (the device of the layer's parameters)"
    _expect(f"`x` is on device {gpu}, {why}", lambda: layer(x.to(gpu), ei, ea, w))
    _expect(f"`edge_index` is on device {gpu}, {why}", lambda: layer(x, ei.to(gpu), ea, w))
    _expect(f"`edge_attr` is on device {gpu}, {why}", lambda: layer(x, ei, ea.to(gpu), w))
    _expect(f"`edge_weight` is on device {gpu}, {why}", lambda: layer(x, ei, ea, w.to(gpu)))
    on_gpu = layer.to(gpu)
    gpu_why = f"expected {gpu} (the device of the layer's parameters)"
    _expect(
        f"`edge_weight` is on device cpu, {gpu_why}",
        lambda: on_gpu(x.to(gpu), ei.to(gpu), ea.to(gpu), w),
    )


@pytest.mark.parametrize("edge_dim", [None, 3])
def test_sparse_path_trains_under_bfloat16_autocast(edge_dim: int | None) -> None:
    """Lightning's ``bf16-mixed``: bfloat16 projections, float32 attention parameters; the
    fused backward accumulates each gradient in its own dtype."""
    torch.manual_seed(0)
    layer = SparseGATv2(8, 4, heads=2, edge_dim=edge_dim)
    x = torch.randn(12, 8)
    edge_index = torch.randint(0, 12, (2, 40))
    attr = None if edge_dim is None else torch.randn(40, edge_dim)
    weight = torch.rand(40)
    want = layer(x, edge_index, edge_weight=weight, edge_attr=attr)
    want.square().sum().backward()
    ref = {n: p.grad.clone() for n, p in layer.named_parameters()}
    layer.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = layer(x, edge_index, edge_weight=weight, edge_attr=attr)
    assert layer.last_path == "sparse"
    out.float().square().sum().backward()
    torch.testing.assert_close(out.float(), want, atol=0.1, rtol=0.05)
    for name, p in layer.named_parameters():
        assert p.grad is not None and p.grad.dtype == p.dtype, name
        scale = ref[name].abs().max().clamp_min(1e-3)
        assert (p.grad - ref[name]).abs().max() <= 0.1 * scale + 1e-2, name
