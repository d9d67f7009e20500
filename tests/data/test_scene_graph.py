"""Tests for sir_pyg.data.scene_graph: the schema, its validator and the complete edge set."""

from __future__ import annotations

import re

import pytest
import torch
from torch_geometric.data import Batch, Data

from sir_pyg import constants as c
from sir_pyg.data.scene_graph import (
    BOX_FEATURES,
    MODALITY_ORDER,
    SceneGraphError,
    fully_connected_edge_index,
    set_fields,
    validate_scene_graph,
)

N = 4


def graph(n: int = N, **overrides) -> Data:
    """A valid scene graph with ``n`` nodes; ``overrides`` replace (or, with None, drop) fields."""
    gen = torch.Generator().manual_seed(n)
    ei = fully_connected_edge_index(n)
    fields = {
        c.X: torch.randn(n, 5, generator=gen),
        c.EDGE_INDEX: ei,
        c.EDGE_ATTR: torch.rand(ei.size(1), 2, generator=gen),
        c.LABEL: torch.arange(n),
        c.NAMES: [f"obj_{i}" for i in range(n)],
        c.RELEVANT: torch.arange(n) < 2,
        c.K: torch.tensor([min(2, n)]),
        c.POS: torch.randn(n, 3, generator=gen),
        c.GOAL: torch.randn(1, 8, generator=gen),
        c.ACTION: torch.randn(1, 10, 7, generator=gen),
    }
    fields.update(overrides)
    data = Data()
    for key, value in fields.items():
        if value is not None:
            data[key] = value
    return data


def expect(data: Data, message: str) -> None:
    with pytest.raises(SceneGraphError, match=re.escape(message)):
        validate_scene_graph(data)


# --- the complete edge set ------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 7])
def test_fully_connected_edge_index(n):
    ei = fully_connected_edge_index(n)
    assert ei.dtype == torch.long and ei.shape == (2, n * (n - 1))
    assert not bool((ei[0] == ei[1]).any())
    pairs = {tuple(p) for p in ei.t().tolist()}
    assert pairs == {(i, j) for i in range(n) for j in range(n) if i != j}
    # row-major: sorted by source, then target
    keys = ei[0] * n + ei[1]
    assert torch.equal(keys, keys.sort().values)


def test_fully_connected_edge_index_is_a_fresh_copy():
    a = fully_connected_edge_index(3)
    a.fill_(0)
    b = fully_connected_edge_index(3)
    assert torch.equal(b, torch.tensor([[0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]]))


def test_schema_constants():
    assert MODALITY_ORDER == ("label", "box", "crop", "points")
    assert BOX_FEATURES == 10


# --- valid graphs ---------------------------------------------------------------------------


def test_valid_graph_passes_unchanged():
    data = graph()
    before = {key: (v.clone() if torch.is_tensor(v) else list(v)) for key, v in data.items()}
    assert validate_scene_graph(data) is data
    for key, value in data.items():
        if torch.is_tensor(value):
            assert torch.equal(value, before[key])
        else:
            assert value == before[key]


def test_minimal_and_single_node_graphs_pass():
    validate_scene_graph(graph(pos=None, goal=None, action=None))
    one = graph(1, edge_attr=torch.zeros(0, 1), k=torch.tensor([1]))
    assert one.edge_index.shape == (2, 0)
    validate_scene_graph(one)


def test_batch_of_valid_graphs_collates_as_documented():
    g1, g2 = graph(3), graph(4)
    for g in (g1, g2):
        validate_scene_graph(g)
    batch = Batch.from_data_list([g1, g2])
    assert batch.x.shape == (7, 5)
    assert batch.goal.shape == (2, 8) and batch.action.shape == (2, 10, 7)
    assert torch.equal(batch.k, torch.tensor([2, 2]))
    assert batch.names == [g1.names, g2.names]
    assert torch.equal(batch.edge_index[:, g1.num_edges :], g2.edge_index + 3)
    assert torch.equal(batch.label, torch.cat([g1.label, g2.label]))  # not offset


# --- one error per field --------------------------------------------------------------------


def test_not_a_data():
    with pytest.raises(SceneGraphError, match="expected a torch_geometric Data, got dict"):
        validate_scene_graph({"x": torch.zeros(1, 1)})


def test_where_prefix():
    with pytest.raises(SceneGraphError, match=r"^camera 'left': `x` must be"):
        validate_scene_graph(graph(x=torch.zeros(N, 5, dtype=torch.float64)), "camera 'left'")


@pytest.mark.parametrize(
    "x",
    [torch.zeros(N, 5, dtype=torch.float64), torch.zeros(N * 5), torch.zeros(N, 5).half(), None],
)
def test_bad_x(x):
    expect(graph(x=x), "`x` must be a float32 [N, F] tensor")


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_x(value):
    x = torch.zeros(N, 5)
    x[2, 1] = value
    expect(graph(x=x), "`x` has NaN or inf values")


def test_no_node():
    expect(graph(x=torch.zeros(0, 5)), "the scene graph has no node")


@pytest.mark.parametrize(
    "ei",
    [fully_connected_edge_index(N).float(), fully_connected_edge_index(N)[:1], None],
)
def test_bad_edge_index_type(ei):
    expect(graph(edge_index=ei), "`edge_index` must be a long [2, E] tensor")


def _self_loop() -> torch.Tensor:
    ei = fully_connected_edge_index(N)
    ei[1, 0] = ei[0, 0]
    return ei


def _duplicate() -> torch.Tensor:
    ei = fully_connected_edge_index(N)
    ei[:, 1] = ei[:, 0]
    return ei


@pytest.mark.parametrize(
    "ei",
    [
        fully_connected_edge_index(N)[:, 1:],  # a missing edge
        _self_loop(),
        _duplicate(),
        torch.cat([fully_connected_edge_index(2), fully_connected_edge_index(2) + 2], 1),
        fully_connected_edge_index(N) + 1,  # out of range
    ],
)
def test_edge_index_not_fully_connected(ei):
    expect(
        graph(edge_index=ei, edge_attr=torch.ones(ei.size(1), 1)),
        f"`edge_index` must be fully connected without self loops over {N} nodes",
    )


def test_edge_index_any_edge_order_is_fully_connected():
    ei = fully_connected_edge_index(N)
    perm = torch.randperm(ei.size(1), generator=torch.Generator().manual_seed(0))
    validate_scene_graph(graph(edge_index=ei[:, perm]))


def test_edge_attr_rows():
    expect(graph(edge_attr=torch.ones(N * (N - 1) - 1, 1)), "`edge_attr` has 11 rows for 12 edges")


@pytest.mark.parametrize(
    "ea", [torch.ones(N * (N - 1), 1, dtype=torch.float64), torch.ones(N * (N - 1)), None]
)
def test_bad_edge_attr(ea):
    expect(graph(edge_attr=ea), "`edge_attr` must be a float32 [E, D] tensor")


def test_non_finite_edge_attr():
    ea = torch.ones(N * (N - 1), 1)
    ea[3] = float("nan")
    expect(graph(edge_attr=ea), "`edge_attr` has NaN or inf values")


@pytest.mark.parametrize(
    "label", [torch.arange(N + 1), torch.arange(N).float(), torch.arange(N).view(N, 1), None]
)
def test_bad_label(label):
    expect(graph(label=label), f"`label` must be a long [{N}] tensor")


@pytest.mark.parametrize("names", [["a", "b", "c"], None, "abcd"])
def test_bad_names_length_or_type(names):
    expect(graph(names=names), f"`names` must be a list of {N} instance names")


def test_duplicate_names():
    expect(graph(names=["cube", "robot", "cube", "bowl"]), "`names` has duplicates")


@pytest.mark.parametrize(
    "rel",
    [torch.ones(N, dtype=torch.uint8), torch.ones(N), torch.ones(N + 1, dtype=torch.bool), None],
)
def test_bad_relevant(rel):
    expect(graph(relevant=rel), f"`relevant` must be a bool [{N}] tensor")


@pytest.mark.parametrize("k", [torch.tensor(2), torch.tensor([2, 2]), torch.tensor([2.0]), None])
def test_bad_k_type(k):
    expect(graph(k=k), "`k` must be a long [1] tensor")


@pytest.mark.parametrize("k", [0, -1, N + 1])
def test_k_out_of_range(k):
    expect(graph(k=torch.tensor([k])), f"`k` must be in [1, {N}], got {k}")


@pytest.mark.parametrize("k", [1, N])
def test_k_bounds_inclusive(k):
    validate_scene_graph(graph(k=torch.tensor([k])))


@pytest.mark.parametrize("key", ["foo_index", "node_batch", "index", "batch_size_x"])
def test_fields_named_index_or_batch_rejected(key):
    expect(graph(**{key: torch.zeros(N)}), f"field {key!r} contains 'index'/'batch'")


def test_bad_pos():
    expect(graph(pos=torch.zeros(N, 2)), f"`pos` must be [{N}, 3]")


@pytest.mark.parametrize(
    ("key", "value"),
    [
        (c.GOAL, torch.zeros(8)),
        (c.GOAL, torch.zeros(2, 8)),
        (c.ACTION, torch.zeros(10, 7)),
        (c.GOAL, [0.0] * 8),
    ],
)
def test_graph_level_fields_need_leading_one(key, value):
    expect(graph(**{key: value}), f"graph-level `{key}` must have a leading dimension 1")


# --- set_fields ------------------------------------------------------------------------------


def _fields(n: int = N) -> dict:
    ref = graph(n)
    return {key: ref[key] for key in ref.keys()}  # noqa: SIM118 (a Data iterates its items)


def _same(a: Data, b: Data) -> None:
    assert list(a.keys()) == list(b.keys())
    for key in a.keys():  # noqa: SIM118
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key
    assert a.num_nodes == b.num_nodes and a.num_edges == b.num_edges
    for key in a.keys():  # noqa: SIM118
        assert a.is_node_attr(key) == b.is_node_attr(key)
        assert a.is_edge_attr(key) == b.is_edge_attr(key)


def test_set_fields_equals_item_assignment_and_batches_the_same():
    fields = _fields()
    public = Data()
    for key, value in fields.items():
        public[key] = value
    fast = set_fields(Data(), fields)
    _same(fast, public)
    assert all(fast[key] is value for key, value in fields.items())  # not copied
    a = Batch.from_data_list([public, graph(2)])
    b = Batch.from_data_list([fast, graph(2)])
    for key in a.keys():  # noqa: SIM118
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


def test_set_fields_on_a_graph_with_an_attribute_cache_and_with_none():
    """A graph whose storage has classified its attributes (is_node_attr caches it), and a
    None value (deletes the key), go item by item as PyG does; the cache stays right."""
    fields = _fields()
    public, fast = graph(), graph()
    for g in (public, fast):
        assert g.is_node_attr(c.X) and not g.is_node_attr(c.GOAL)  # fills the cache
    wider = {c.GOAL: torch.zeros(N, 8), c.POS: None}  # GOAL becomes a node attribute
    for key, value in wider.items():
        public[key] = value
    set_fields(fast, wider)
    _same(fast, public)
    assert c.POS not in fast and fast.is_node_attr(c.GOAL)
    assert set_fields(Data(), {}).keys() == [] and len(fields) > 5
