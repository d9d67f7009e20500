"""SparseGATv2 at parity with PyG's GATv2Conv, tested against GATv2Conv itself.

In the style of PyG's ``test/nn/conv/test_gatv2_conv.py`` (shapes, ``repr``, sparse
adjacencies, ``return_attention_weights``, bipartite input, edge features), then: the
returned attention on every input kind and path, lazy sizes on every path and inside
``to_hetero`` models and PyG's explainers, and guards on the PyG internals the package uses
(a PyG release that changes them fails here, loudly). ``torch.jit.script`` is not tested:
SparseGATv2 is not scriptable (its fused kernels and checks are Python).
"""

from __future__ import annotations

import inspect
import itertools
import re
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import torch
from conftest import complete_edges
from torch import Tensor
from torch_geometric.data import Batch, Data
from torch_geometric.nn import GATv2Conv, MessagePassing, to_hetero
from torch_geometric.utils import to_torch_coo_tensor, to_torch_csc_tensor, to_torch_csr_tensor

from sir_pyg.nn import SparseGATv2
from sir_pyg.nn.sparse_gatv2 import PYG_HOOK_DICTS

#: The dense path on every fully connected input, however small.
DENSE_ANY_SIZE: dict[str, Any] = {"dense_min_elements": 0, "dense_max_padding": None}
PATHS = ["dense", "sparse", "message_passing"]
ALPHA_ATOL = 1e-6


@pytest.fixture(autouse=True)
def _seed() -> Iterator[None]:
    torch.manual_seed(0)
    yield


# ----------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------
def random_edges(gen: torch.Generator, num_src: int, num_dst: int, num_edges: int) -> Tensor:
    """Random edges with duplicates and (for square inputs) self loops, never complete."""
    ei = torch.stack(
        [
            torch.randint(num_src, (num_edges,), generator=gen),
            torch.randint(num_dst, (num_edges,), generator=gen),
        ]
    )
    if num_src == num_dst:
        ei = torch.cat([ei, torch.tensor([[0, 2, 2], [0, 2, 2]]), ei[:, :2]], dim=1)
    return ei


def pair(in_channels: Any, out_channels: int, **kwargs: Any) -> tuple[GATv2Conv, SparseGATv2]:
    """A GATv2Conv with non-trivial parameters and a SparseGATv2 with its state_dict."""
    ref = GATv2Conv(in_channels, out_channels, **kwargs)
    with torch.no_grad():
        for p in ref.parameters():
            p.add_(0.3 * torch.randn_like(p))
    layer = SparseGATv2(in_channels, out_channels, **{**DENSE_ANY_SIZE, **kwargs})
    layer.load_state_dict(ref.state_dict())
    return ref.eval(), layer.eval()


def on_path(layer: SparseGATv2, path: str) -> Callable[[], None]:
    """Steer ``layer`` to ``path`` (the dense one needs a fully connected input); returns
    the undo. ``message_passing``: a registered (no-op) message hook, as explainers do."""
    layer.fast_path = path == "dense"
    if path != "message_passing":
        return lambda: None
    handle = layer.register_message_forward_hook(lambda module, inputs, output: None)
    return handle.remove


def assert_same_attention(got: Any, want: Any) -> None:
    """Equal edge lists (exactly) and equal coefficients (to ``ALPHA_ATOL``)."""
    got_ei, got_alpha = got
    want_ei, want_alpha = want
    assert got_ei.layout == want_ei.layout
    if got_ei.layout == torch.strided:
        assert torch.equal(got_ei, want_ei), (got_ei, want_ei)
    else:  # sparse adjacency of the coefficients: same indices, same values
        g, w = got_ei.to_sparse_coo().coalesce(), want_ei.to_sparse_coo().coalesce()
        assert torch.equal(g.indices(), w.indices())
        torch.testing.assert_close(g.values(), w.values(), atol=ALPHA_ATOL, rtol=0)
    assert got_alpha.shape == want_alpha.shape
    torch.testing.assert_close(got_alpha, want_alpha, atol=ALPHA_ATOL, rtol=0)


# ----------------------------------------------------------------------------------------
# 1. PyG's test_gatv2_conv, against GATv2Conv
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("residual", [False, True])
def test_gatv2_conv(residual: bool) -> None:
    x1 = torch.randn(4, 8)
    x2 = torch.randn(2, 8)
    edge_index = torch.tensor([[0, 1, 2, 3], [0, 0, 1, 1]])  # (0, 0) is a self loop
    adj1 = to_torch_csc_tensor(edge_index, size=(4, 4))

    ref, conv = pair(8, 32, heads=2, residual=residual)
    assert str(ref) == "GATv2Conv(8, 32, heads=2)"
    # PyG's convention; settings other than the defaults follow (see section 6).
    assert str(conv) == "SparseGATv2(8, 32, heads=2" + (", residual=True)" if residual else ")")
    out = conv(x1, edge_index)
    assert out.size() == (4, 64)
    torch.testing.assert_close(out, ref(x1, edge_index), atol=1e-6, rtol=0)
    torch.testing.assert_close(conv(x1, adj1.t()), out, atol=1e-6, rtol=0)

    # Attention: input loop removed, one loop per node (3 + 4 edges), as GATv2Conv.
    result = conv(x1, edge_index, return_attention_weights=True)
    torch.testing.assert_close(result[0], out)
    assert result[1][0].size() == (2, 7)
    assert result[1][1].size() == (7, 2)
    assert result[1][1].min() >= 0 and result[1][1].max() <= 1
    assert_same_attention(result[1], ref(x1, edge_index, return_attention_weights=True)[1])

    result = conv(x1, adj1.t(), return_attention_weights=True)
    torch.testing.assert_close(result[0], out, atol=1e-6, rtol=0)
    assert result[1][0].size() == (4, 4, 2) and result[1][0]._nnz() == 7
    assert_same_attention(result[1], ref(x1, adj1.t(), return_attention_weights=True)[1])

    # Bipartite message passing.
    adj1 = to_torch_csc_tensor(edge_index, size=(4, 2))
    out = conv((x1, x2), edge_index)
    assert out.size() == (2, 64)
    torch.testing.assert_close(out, ref((x1, x2), edge_index), atol=1e-6, rtol=0)
    torch.testing.assert_close(conv((x1, x2), adj1.t()), out, atol=1e-6, rtol=0)
    assert_same_attention(
        conv((x1, x2), edge_index, return_attention_weights=True)[1],
        ref((x1, x2), edge_index, return_attention_weights=True)[1],
    )


def test_gatv2_conv_sparse_tensor() -> None:
    torch_sparse = pytest.importorskip("torch_sparse")
    x1 = torch.randn(4, 8)
    edge_index = torch.tensor([[0, 1, 2, 3], [0, 0, 1, 1]])
    ref, conv = pair(8, 32, heads=2)
    adj = torch_sparse.SparseTensor.from_edge_index(edge_index, sparse_sizes=(4, 4))
    out = conv(x1, adj.t())
    torch.testing.assert_close(out, ref(x1, adj.t()), atol=1e-6, rtol=0)
    got = conv(x1, adj.t(), return_attention_weights=True)[1]
    want = ref(x1, adj.t(), return_attention_weights=True)[1]
    assert torch.equal(got.storage.row(), want.storage.row())
    assert torch.equal(got.storage.col(), want.storage.col())
    torch.testing.assert_close(got.storage.value(), want.storage.value(), atol=ALPHA_ATOL, rtol=0)


@pytest.mark.parametrize("fill", [0.5, "mean", "tensor"])
def test_gatv2_conv_with_edge_attr(fill: Any) -> None:
    x = torch.randn(4, 8)
    edge_index = torch.tensor([[0, 1, 2, 3], [1, 0, 1, 1]])
    edge_weight = torch.randn(edge_index.size(1))
    edge_attr = torch.randn(edge_index.size(1), 4)
    for dim, attr in [(1, edge_weight), (4, edge_attr)]:
        fill_value = torch.randn(dim) if fill == "tensor" else fill
        ref, conv = pair(8, 32, heads=2, edge_dim=dim, fill_value=fill_value)
        out = conv(x, edge_index, attr)
        assert out.size() == (4, 64)
        torch.testing.assert_close(out, ref(x, edge_index, attr), atol=1e-6, rtol=0)
        assert_same_attention(
            conv(x, edge_index, attr, return_attention_weights=True)[1],
            ref(x, edge_index, attr, return_attention_weights=True)[1],
        )


# ----------------------------------------------------------------------------------------
# 2. return_attention_weights: GATv2Conv's edge list and coefficients
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("edge_dim", [None, 3])
@pytest.mark.parametrize("add_loops", [True, False])
@pytest.mark.parametrize("concat", [True, False])
def test_attention_equals_gatv2conv_on_edge_index(
    path: str, edge_dim: int | None, add_loops: bool, concat: bool
) -> None:
    gen = torch.Generator().manual_seed(1)
    ref, layer = pair(
        5, 4, heads=3, concat=concat, edge_dim=edge_dim, add_self_loops=add_loops, residual=True
    )
    if path == "dense":
        num_nodes, ei = 9, complete_edges([4, 5])  # a complete graph has no self loops
    else:
        num_nodes, ei = 9, random_edges(gen, 9, 9, 30)
        assert bool((ei[0] == ei[1]).any())
    x = torch.randn(num_nodes, 5, generator=gen)
    ea = torch.randn(ei.size(1), edge_dim, generator=gen) if edge_dim else None
    undo = on_path(layer, path)
    got = layer(x, ei, ea, return_attention_weights=True)
    assert layer.last_path == path
    undo()
    want = ref(x, ei, ea, return_attention_weights=True)
    torch.testing.assert_close(got[0], want[0], atol=1e-5, rtol=1e-5)
    assert_same_attention(got[1], want[1])


@pytest.mark.parametrize("path", ["sparse", "message_passing"])
@pytest.mark.parametrize("edge_dim", [None, 2])
@pytest.mark.parametrize("add_loops", [True, False])
@pytest.mark.parametrize("sizes", [(6, 4), (4, 6), (5, 5)], ids=str)
def test_attention_equals_gatv2conv_bipartite(
    path: str, edge_dim: int | None, add_loops: bool, sizes: tuple[int, int]
) -> None:
    if edge_dim and add_loops and sizes[1] > sizes[0]:
        pytest.skip("GATv2Conv itself fails here ('mean' loop features of too few nodes)")
    gen = torch.Generator().manual_seed(2)
    n_src, n_dst = sizes
    ref, layer = pair((3, 5), 4, heads=2, edge_dim=edge_dim, add_self_loops=add_loops)
    ei = random_edges(gen, n_src, n_dst, 20)
    ei = torch.cat([ei, torch.tensor([[1, 3], [1, 3]])], dim=1)  # "self loops" i -> i
    xs, xd = torch.randn(n_src, 3, generator=gen), torch.randn(n_dst, 5, generator=gen)
    ea = torch.randn(ei.size(1), edge_dim, generator=gen) if edge_dim else None
    undo = on_path(layer, path)
    got = layer((xs, xd), ei, ea, return_attention_weights=True)
    assert layer.last_path == path
    undo()
    want = ref((xs, xd), ei, ea, return_attention_weights=True)
    torch.testing.assert_close(got[0], want[0], atol=1e-5, rtol=1e-5)
    assert_same_attention(got[1], want[1])


@pytest.mark.parametrize(
    "to_sparse", [to_torch_coo_tensor, to_torch_csr_tensor], ids=["coo", "csr"]
)
@pytest.mark.parametrize("edge_dim", [None, 2])
@pytest.mark.parametrize("add_loops", [True, False])
@pytest.mark.parametrize("concat", [True, False])
@pytest.mark.parametrize("bipartite", [False, True])
def test_attention_equals_gatv2conv_on_torch_sparse_adjacency(
    to_sparse: Any, edge_dim: int | None, add_loops: bool, concat: bool, bipartite: bool
) -> None:
    gen = torch.Generator().manual_seed(3)
    n_src, n_dst = (7, 5) if bipartite else (7, 7)
    in_channels: Any = (4, 3) if bipartite else 4
    ref, layer = pair(
        in_channels, 3, heads=2, concat=concat, edge_dim=edge_dim, add_self_loops=add_loops
    )
    ei = random_edges(gen, n_src, n_dst, 20)
    ei = torch.cat([ei, torch.tensor([[1, 3], [1, 3]])], dim=1)
    # adj[dst, src]; edge features in the adjacency's (coalesced) order.
    adj = to_sparse(ei.flip(0), torch.rand(ei.size(1), generator=gen), size=(n_dst, n_src))
    nnz = adj._nnz()
    ea = torch.randn(nnz, edge_dim, generator=gen) if edge_dim else None
    x: Any = torch.randn(n_src, 4, generator=gen)
    if bipartite:
        x = (x, torch.randn(n_dst, 3, generator=gen))
    if edge_dim and add_loops:  # PyG's add_self_loops refuses edge_attr for an adjacency
        for conv in (ref, layer):
            with pytest.raises(AssertionError):
                conv(x, adj, ea)
        return
    got = layer(x, adj, ea, return_attention_weights=True)
    assert layer.last_path == "pyg"
    want = ref(x, adj, ea, return_attention_weights=True)
    torch.testing.assert_close(got[0], want[0], atol=1e-5, rtol=1e-5)
    assert_same_attention(got[1], want[1])


@pytest.mark.parametrize("add_loops", [True, False])
def test_attention_equals_gatv2conv_on_sparse_tensor(add_loops: bool) -> None:
    torch_sparse = pytest.importorskip("torch_sparse")
    gen = torch.Generator().manual_seed(4)
    ref, layer = pair(4, 3, heads=2, add_self_loops=add_loops)
    ei = random_edges(gen, 7, 7, 20)
    adj = torch_sparse.SparseTensor.from_edge_index(ei.flip(0), sparse_sizes=(7, 7))
    x = torch.randn(7, 4, generator=gen)
    got = layer(x, adj, return_attention_weights=True)
    want = ref(x, adj, return_attention_weights=True)
    torch.testing.assert_close(got[0], want[0], atol=1e-5, rtol=1e-5)
    g, w = got[1], want[1]
    assert torch.equal(g.storage.row(), w.storage.row())
    assert torch.equal(g.storage.col(), w.storage.col())
    torch.testing.assert_close(g.storage.value(), w.storage.value(), atol=ALPHA_ATOL, rtol=0)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("add_loops", [True, False])
def test_attention_with_edge_weight(path: str, add_loops: bool) -> None:
    """With edge_weight: GATv2Conv's edge list for the whole input (zero-weight edges stay),
    coefficients w * (softmax over positive-weight edges and the self loop): 0 on
    zero-weight edges and, for weights in {0, 1}, GATv2Conv's on the positive subgraph."""
    gen = torch.Generator().manual_seed(5)
    ref, layer = pair(4, 3, heads=2, edge_dim=2, add_self_loops=add_loops)
    if path == "dense":
        num_nodes, ei = 9, complete_edges([4, 5])
    else:
        num_nodes, ei = 9, random_edges(gen, 9, 9, 30)
    E = ei.size(1)
    x = torch.randn(num_nodes, 4, generator=gen)
    ea = torch.randn(E, 2, generator=gen)
    w = (torch.rand(E, generator=gen) < 0.6).float()
    undo = on_path(layer, path)
    _, (got_ei, got_alpha) = layer(x, ei, ea, w, return_attention_weights=True)
    assert layer.last_path == path
    # Scaled weights scale the coefficients (and only them).
    scale = torch.rand(E, generator=gen) + 0.5
    _, (scaled_ei, scaled_alpha) = layer(x, ei, ea, w * scale, return_attention_weights=True)
    undo()
    want_ei, _ = ref(x, ei, ea, return_attention_weights=True)[1]
    assert torch.equal(got_ei, want_ei) and torch.equal(scaled_ei, want_ei)
    # Which returned entries are input edges, and of these which have weight 1.
    is_input = torch.ones(got_ei.size(1), dtype=torch.bool)
    entry_w = torch.ones(got_ei.size(1))
    kept_in = (ei[0] != ei[1]) if add_loops else torch.ones(E, dtype=torch.bool)
    num_in = int(kept_in.sum())
    is_input[num_in:] = False
    entry_w[:num_in] = w[kept_in]
    entry_scale = torch.ones(got_ei.size(1))
    entry_scale[:num_in] = scale[kept_in]
    assert bool((got_alpha[is_input & (entry_w == 0)] == 0).all())
    torch.testing.assert_close(
        scaled_alpha, got_alpha * entry_scale.view(-1, 1), atol=ALPHA_ATOL, rtol=0
    )
    keep = w > 0
    _, (sub_ei, sub_alpha) = ref(x, ei[:, keep], ea[keep], return_attention_weights=True)
    positive = ~is_input | (entry_w > 0)
    assert torch.equal(got_ei[:, positive], sub_ei)
    torch.testing.assert_close(got_alpha[positive], sub_alpha, atol=ALPHA_ATOL, rtol=0)


def test_compiled_attention_keeps_the_static_edge_list() -> None:
    """While torch.compile traces, input self loops stay in place with coefficient 0 (no
    data-dependent shape, no graph break); without them it is GATv2Conv's list."""
    torch._dynamo.reset()
    ref, layer = pair(4, 3, heads=2)
    ei = torch.tensor([[0, 1, 2, 3, 2], [1, 2, 3, 0, 2]])
    x = torch.randn(4, 4)
    compiled = torch.compile(layer, fullgraph=True, backend="eager")
    _, (got_ei, got_alpha) = compiled(x, ei, return_attention_weights=True)
    assert torch.equal(got_ei, torch.cat([ei, torch.arange(4).repeat(2, 1)], dim=1))
    assert bool((got_alpha[4] == 0).all())
    want_ei, want_alpha = ref(x, ei, return_attention_weights=True)[1]
    keep = torch.tensor([True] * 4 + [False] + [True] * 4)
    assert torch.equal(got_ei[:, keep], want_ei)
    torch.testing.assert_close(got_alpha[keep], want_alpha, atol=ALPHA_ATOL, rtol=0)
    torch._dynamo.reset()


# ----------------------------------------------------------------------------------------
# 3. Lazy sizes on every path
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", PATHS)
def test_lazy_sizes_on_every_path(path: str) -> None:
    gen = torch.Generator().manual_seed(6)
    if path == "dense":
        num_nodes, ei = 9, complete_edges([4, 5])
    else:
        num_nodes, ei = 9, random_edges(gen, 9, 9, 25)
    x = torch.randn(num_nodes, 6, generator=gen)
    ea = torch.randn(ei.size(1), 3, generator=gen)
    kwargs: dict[str, Any] = dict(heads=2, edge_dim=-1, residual=True)
    ref = GATv2Conv(-1, 4, **kwargs).eval()
    want = ref(x, ei, ea)  # materialises
    # Materialised by its own first call on `path`, then loaded.
    lazy = SparseGATv2(-1, 4, **kwargs, **DENSE_ANY_SIZE).eval()
    assert str(lazy) == "SparseGATv2(-1, 4, heads=2, edge_dim=-1, residual=True)"
    undo = on_path(lazy, path)
    out = lazy(x, ei, ea)
    assert lazy.last_path == path and out.shape == (num_nodes, 8)
    assert {k: v.shape for k, v in lazy.state_dict().items()} == {
        k: v.shape for k, v in ref.state_dict().items()
    }
    lazy.load_state_dict(ref.state_dict())
    torch.testing.assert_close(lazy(x, ei, ea), want, atol=1e-5, rtol=1e-5)
    assert_same_attention(
        lazy(x, ei, ea, return_attention_weights=True)[1],
        ref(x, ei, ea, return_attention_weights=True)[1],
    )
    undo()
    # Loaded before any call (PyG's lazy load hook), then run on `path`.
    fresh = SparseGATv2(-1, 4, **kwargs, **DENSE_ANY_SIZE).eval()
    fresh.load_state_dict(ref.state_dict())
    undo = on_path(fresh, path)
    torch.testing.assert_close(fresh(x, ei, ea), want, atol=1e-5, rtol=1e-5)
    assert fresh.last_path == path
    undo()


@pytest.mark.parametrize("path", ["sparse", "message_passing"])
def test_lazy_bipartite_sizes(path: str) -> None:
    gen = torch.Generator().manual_seed(7)
    ei = random_edges(gen, 6, 4, 15)
    xs, xd = torch.randn(6, 3, generator=gen), torch.randn(4, 5, generator=gen)
    ea = torch.randn(ei.size(1), 2, generator=gen)
    ref = GATv2Conv((-1, -1), 4, heads=2, edge_dim=-1, add_self_loops=False).eval()
    want = ref((xs, xd), ei, ea)
    lazy = SparseGATv2((-1, -1), 4, heads=2, edge_dim=-1, add_self_loops=False).eval()
    undo = on_path(lazy, path)
    assert lazy((xs, xd), ei, ea).shape == (4, 8) and lazy.last_path == path
    lazy.load_state_dict(ref.state_dict())
    torch.testing.assert_close(lazy((xs, xd), ei, ea), want, atol=1e-5, rtol=1e-5)
    undo()


def test_lazy_edge_dim_on_torch_sparse_adjacency() -> None:
    x = torch.randn(5, 4)
    ei = complete_edges([5])
    adj = to_torch_csr_tensor(ei.flip(0), size=(5, 5))
    ea = torch.randn(adj._nnz(), 3)
    ref = GATv2Conv(-1, 4, edge_dim=-1, add_self_loops=False).eval()
    want = ref(x, adj, ea)
    lazy = SparseGATv2(-1, 4, edge_dim=-1, add_self_loops=False).eval()
    lazy(x, adj, ea)
    lazy.load_state_dict(ref.state_dict())
    torch.testing.assert_close(lazy(x, adj, ea), want, atol=1e-5, rtol=1e-5)


# ----------------------------------------------------------------------------------------
# 4. to_hetero
# ----------------------------------------------------------------------------------------
class HeteroNet(torch.nn.Module):
    def __init__(self, conv: Callable[..., MessagePassing], edge_dim: int | None) -> None:
        super().__init__()
        self.conv1 = conv((-1, -1), 8, heads=2, add_self_loops=False, edge_dim=edge_dim)
        self.conv2 = conv((-1, -1), 4, add_self_loops=False, edge_dim=edge_dim)

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor | None = None) -> Tensor:
        return self.conv2(self.conv1(x, edge_index, edge_attr).relu(), edge_index, edge_attr)


def hetero_graph(gen: torch.Generator) -> tuple[dict[str, Tensor], dict[Any, Tensor]]:
    x = {"paper": torch.randn(7, 5, generator=gen), "author": torch.randn(4, 3, generator=gen)}
    ei = {
        ("paper", "cites", "paper"): random_edges(gen, 7, 7, 15),
        ("author", "writes", "paper"): random_edges(gen, 4, 7, 10),
        ("paper", "rev_writes", "author"): random_edges(gen, 7, 4, 10),
    }
    return x, ei


@pytest.mark.parametrize("edge_dim", [None, -1])
def test_to_hetero_equals_gatv2conv(edge_dim: int | None) -> None:
    gen = torch.Generator().manual_seed(8)
    x, ei = hetero_graph(gen)
    ea: Any = None
    if edge_dim is not None:
        ea = {k: torch.randn(v.size(1), 2, generator=gen) for k, v in ei.items()}
    metadata = (list(x), list(ei))
    ref = to_hetero(HeteroNet(GATv2Conv, edge_dim), metadata, aggr="sum").eval()
    ours = to_hetero(HeteroNet(SparseGATv2, edge_dim), metadata, aggr="sum").eval()
    want = ref(x, ei, ea)  # materialises every copy
    got = ours(x, ei, ea)  # ... and here every copy of SparseGATv2
    assert {k: v.shape for k, v in got.items()} == {k: v.shape for k, v in want.items()}
    ours.load_state_dict(ref.state_dict())
    got = ours(x, ei, ea)
    for key in want:
        torch.testing.assert_close(got[key], want[key], atol=1e-5, rtol=1e-5)
    convs = [m for m in ours.modules() if isinstance(m, SparseGATv2)]
    assert len(convs) == 6 and {m.last_path for m in convs} == {"sparse"}


# ----------------------------------------------------------------------------------------
# 5. PyG's explainers
# ----------------------------------------------------------------------------------------
class Net(torch.nn.Module):
    def __init__(self, conv: Callable[..., MessagePassing]) -> None:
        super().__init__()
        self.conv1 = conv(-1, 8, heads=2, edge_dim=-1)
        self.conv2 = conv(-1, 3, edge_dim=-1)

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor) -> Tensor:
        return self.conv2(self.conv1(x, edge_index, edge_attr).relu(), edge_index, edge_attr)


def explain_case() -> tuple[Tensor, Tensor, Tensor, Net, Net]:
    gen = torch.Generator().manual_seed(9)
    ei = random_edges(gen, 10, 10, 30)  # with input self loops
    x = torch.randn(10, 4, generator=gen)
    ea = torch.randn(ei.size(1), 2, generator=gen)
    ref = Net(GATv2Conv).eval()
    ref(x, ei, ea)
    ours = Net(SparseGATv2).eval()
    ours.load_state_dict(ref.state_dict())  # into lazy, unmaterialised layers
    return x, ei, ea, ref, ours


def make_explainer(model: torch.nn.Module, algorithm: Any) -> Any:
    from torch_geometric.explain import Explainer

    return Explainer(
        model,
        algorithm,
        explanation_type="model",
        edge_mask_type="object",
        node_mask_type="attributes" if algorithm.__class__.__name__ == "GNNExplainer" else None,
        model_config=dict(mode="multiclass_classification", task_level="node", return_type="raw"),
    )


def test_attention_explainer_equals_gatv2conv() -> None:
    from torch_geometric.explain.algorithm import AttentionExplainer

    x, ei, ea, ref, ours = explain_case()
    paths: list[str] = []
    ours.conv1.register_forward_hook(lambda m, i, o: paths.append(m.last_path))
    want = make_explainer(ref, AttentionExplainer())(x, ei, index=2, edge_attr=ea)
    got = make_explainer(ours, AttentionExplainer())(x, ei, index=2, edge_attr=ea)
    assert "message_passing" in paths
    assert got.edge_mask.shape == (ei.size(1),)
    # GATv2Conv's coefficients are not aligned with the input edges once input self loops
    # are removed (AttentionExplainer takes the first E): ours are. Compare edge by edge.
    is_loop = ei[0] == ei[1]
    assert bool((got.edge_mask[is_loop] == 0).all())
    _, (want_ei, _) = ref.conv1(x, ei, ea, return_attention_weights=True)
    assert torch.equal(want_ei[:, : int((~is_loop).sum())], ei[:, ~is_loop])
    alphas = []
    for model in (ref, ours):
        h = model.conv1(x, ei, ea)
        a1 = model.conv1(x, ei, ea, return_attention_weights=True)[1][1]
        a2 = model.conv2(h.relu(), ei, ea, return_attention_weights=True)[1][1]
        alphas.append(torch.stack([a1.max(dim=-1).values, a2[:, 0]], -1).max(-1).values)
    torch.testing.assert_close(alphas[1], alphas[0], atol=ALPHA_ATOL, rtol=0)
    num = int((~is_loop).sum())
    hard = got.edge_mask[~is_loop] > 0  # inside the 2-hop neighbourhood of node 2
    torch.testing.assert_close(
        got.edge_mask[~is_loop][hard], alphas[0][:num][hard], atol=ALPHA_ATOL, rtol=0
    )
    assert want.edge_mask.shape == got.edge_mask.shape


@pytest.mark.parametrize("self_loops", [True, False])
def test_gnn_explainer_equals_gatv2conv(self_loops: bool) -> None:
    from torch_geometric.explain.algorithm import GNNExplainer

    x, ei, ea, ref, ours = explain_case()
    if not self_loops:
        keep = ei[0] != ei[1]
        ei, ea = ei[:, keep], ea[keep]
    paths: list[str] = []
    ours.conv1.register_forward_hook(lambda m, i, o: paths.append(m.last_path))
    explanations = []
    for model in (ref, ours):
        torch.manual_seed(12)
        explainer = make_explainer(model, GNNExplainer(epochs=5))
        explanations.append(explainer(x, ei, index=2, edge_attr=ea))
    assert "message_passing" in paths  # explain mode
    want, got = explanations
    torch.testing.assert_close(got.edge_mask, want.edge_mask, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(got.node_mask, want.node_mask, atol=1e-5, rtol=1e-4)
    if self_loops:  # input self loops carry no message: no gradient, masked out
        assert bool((got.edge_mask[ei[0] == ei[1]] == 0).all())
    # Explain mode is cleared again afterwards: back on the fused path.
    paths.clear()
    ours(x, ei, ea)
    assert paths == ["sparse"]


def test_explainers_materialise_a_lazy_model() -> None:
    from torch_geometric.explain.algorithm import AttentionExplainer, GNNExplainer

    x, ei, ea, _, _ = explain_case()
    for algorithm in (GNNExplainer(epochs=3), AttentionExplainer()):
        model = Net(SparseGATv2).eval()
        explanation = make_explainer(model, algorithm)(x, ei, index=2, edge_attr=ea)
        mask = explanation.edge_mask
        assert mask.shape == (ei.size(1),) and bool(torch.isfinite(mask).all())
        assert model.conv1.lin_edge is not None
        assert model.conv1.lin_edge.weight.shape == (16, 2)


# ----------------------------------------------------------------------------------------
# 6. repr
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("in_channels", [8, -1, (3, 5), (-1, -1)], ids=str)
@pytest.mark.parametrize("heads", [1, 2])
def test_repr_follows_gatv2conv(in_channels: Any, heads: int) -> None:
    settings: list[dict[str, Any]] = [
        {},
        dict(dropout=0.1, negative_slope=0.1, bias=False, fill_value=0.5),
    ]
    for kwargs in settings:
        want = repr(GATv2Conv(in_channels, 32, heads=heads, **kwargs))
        got = repr(SparseGATv2(in_channels, 32, heads=heads, **kwargs))
        assert got == want.replace("GATv2Conv", "SparseGATv2")


def test_repr_names_settings_that_differ_from_the_defaults() -> None:
    layer = SparseGATv2(8, 32, heads=2, concat=False, edge_dim=3, residual=True, fast_path=False)
    assert repr(layer) == (
        "SparseGATv2(8, 32, heads=2, concat=False, edge_dim=3, residual=True, fast_path=False)"
    )
    assert repr(SparseGATv2(8, 32, add_self_loops=False, share_weights=True)) == (
        "SparseGATv2(8, 32, heads=1, add_self_loops=False, share_weights=True)"
    )


# ----------------------------------------------------------------------------------------
# 7. Guards on PyG internals used by the package
# ----------------------------------------------------------------------------------------
def test_guard_message_passing_hook_registries() -> None:
    """SparseGATv2 reads MessagePassing's hook dicts to route hooked calls through PyG's
    propagate: the list must be PyG's, and each dict must be filled by its public
    ``register_*`` method."""
    conv = GATv2Conv(4, 3)
    pyg = {k for k in vars(conv) if re.fullmatch(r"_\w+_forward(_pre)?_hooks", k)}
    assert pyg == set(PYG_HOOK_DICTS), f"PyG's hook registries changed: {sorted(pyg)}"
    gen = torch.Generator().manual_seed(10)
    ei, x = random_edges(gen, 6, 6, 12), torch.randn(6, 4)
    layer = SparseGATv2(4, 3)
    for name in PYG_HOOK_DICTS:
        register = getattr(layer, "register" + name[:-1])  # _x_hooks -> register_x_hook
        handle = register(lambda *args: None)
        assert len(getattr(layer, name)) == 1, name
        layer(x, ei)
        assert layer.last_path == "message_passing", name
        handle.remove()
        layer(x, ei)
        assert layer.last_path == "sparse", name


def test_guard_explain_message_signature_and_state() -> None:
    """SparseGATv2.explain_message overrides PyG's and reads its explain state."""
    pyg = inspect.signature(MessagePassing.explain_message).parameters
    ours = inspect.signature(SparseGATv2.explain_message).parameters
    assert list(pyg) == list(ours) == ["self", "inputs", "dim_size"]
    conv = SparseGATv2(4, 3)
    for name in ("_edge_mask", "_loop_mask", "_apply_sigmoid", "explain", "node_dim"):
        assert hasattr(conv, name), f"PyG's MessagePassing has no `{name}` any more"


def test_guard_lazy_linear_helpers() -> None:
    from torch_geometric.nn.dense.linear import Linear, is_uninitialized_parameter

    lin = Linear(-1, 4)
    assert is_uninitialized_parameter(lin.weight)
    lin(torch.randn(0, 3))  # SparseGATv2 materialises lin_edge with an empty batch
    assert not is_uninitialized_parameter(lin.weight) and lin.weight.shape == (4, 3)


def test_guard_set_fields_internals() -> None:
    """``sir_pyg.data.scene_graph.set_fields`` writes ``data._store._mapping`` directly and
    detects PyG's attribute cache by the name ``_cached_attr``: both must still be PyG's.
    (Its results are compared with item assignment in tests/data/test_scene_graph.py.)"""
    data = Data(x=torch.randn(3, 2))
    store = data._store
    assert isinstance(store._mapping, dict) and "x" in store._mapping
    assert "_cached_attr" not in store.__dict__
    data.is_node_attr("x")  # fills the cache
    assert "_cached_attr" in store.__dict__, "PyG renamed its storage attribute cache"
    data["x"] = torch.randn(3, 5)  # item assignment updates the cache ...
    assert data.is_node_attr("x")


def test_guard_collate_one_state() -> None:
    """``sir_pyg.policies.agent.collate_one`` sets ``_num_graphs``, ``_slice_dict`` and
    ``_inc_dict`` by hand: a PyG release adding other collate state, or storing these
    elsewhere, fails here. (Values are compared in tests/policies/test_collate.py.)"""
    from sir_pyg.policies.agent import collate_one

    data = Data(
        x=torch.randn(4, 3),
        edge_index=torch.tensor([[0, 1, 2], [1, 2, 3]]),
        names=["a", "b", "c", "d"],
        goal=torch.randn(1, 2),
    )
    got, want = collate_one(data), Batch.from_data_list([data])
    assert type(got) is type(want)
    assert set(vars(got)) == set(vars(want))
    assert set(vars(got._store)) == set(vars(want._store))
    # Every public Batch operation reads them alike.
    for a, b in [(got.get_example(0), want.get_example(0)), (got[0], want[0])]:
        assert a.keys() == b.keys()
        for key in b.keys():  # noqa: SIM118 (a Data iterates its items)
            if isinstance(b[key], Tensor):
                assert torch.equal(a[key], b[key]), key
            else:
                assert a[key] == b[key], key
    assert len(got.to_data_list()) == got.num_graphs == 1
    again = Batch.from_data_list([*got.to_data_list(), data])
    assert torch.equal(again.edge_index, Batch.from_data_list([data, data]).edge_index)
    assert torch.equal(got.index_select([0])[0].x, want.index_select([0])[0].x)


def test_gatv2conv_signature_and_forward_unchanged() -> None:
    """SparseGATv2 re-implements GATv2Conv.forward (self loops, sparse adjacencies): a PyG
    release that changes GATv2Conv's constructor or forward signature fails here."""
    ours = inspect.signature(SparseGATv2.__init__).parameters
    for name, param in inspect.signature(GATv2Conv.__init__).parameters.items():
        assert name in ours, name
        if param.default is not inspect.Parameter.empty:
            assert ours[name].default == param.default, name
    pyg_forward = list(inspect.signature(GATv2Conv.forward).parameters)
    assert pyg_forward == ["self", "x", "edge_index", "edge_attr", "return_attention_weights"]
    for args in itertools.product([1, 2], [True, False]):
        heads, concat = args
        assert list(GATv2Conv(4, 3, heads=heads, concat=concat).state_dict()) == list(
            SparseGATv2(4, 3, heads=heads, concat=concat).state_dict()
        )
