"""Tests for sir_pyg.nn.fully_connected (exact detection of batches of complete digraphs)."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import complete_edges
from hypothesis import given, settings
from hypothesis import strategies as st

from sir_pyg.nn.fully_connected import FullyConnectedLayout, fully_connected_layout


def check_layout(
    layout: FullyConnectedLayout | None,
    edge_index: torch.Tensor,
    sizes: list[int],
    bucket_multiple: int,
) -> None:
    """Every structural promise of a layout, checked against the known graph sizes."""
    assert layout is not None
    num_nodes, num_edges = sum(sizes), edge_index.size(1)
    assert layout.num_nodes == num_nodes
    assert layout.num_edges == num_edges
    assert layout.num_graphs == len(sizes)
    assert layout.graph_size.tolist() == sizes
    starts = torch.tensor([0, *sizes]).cumsum(0)[:-1]
    graph_of = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))

    seen_nodes, seen_edges, seen_graph_sizes = [], [], []
    for bucket in layout.buckets:
        n = bucket.size
        assert n % bucket_multiple == 0
        assert bucket.node_index.shape == (bucket.num_graphs * n,)
        assert bucket.valid.shape == (bucket.num_graphs, n)
        node_index = bucket.node_index.view(bucket.num_graphs, n)
        # Padding slots point one past the last node; real slots are contiguous per graph.
        assert bool((node_index[~bucket.valid] == num_nodes).all())
        for g in range(bucket.num_graphs):
            real = node_index[g][bucket.valid[g]]
            count = int(real.numel())
            assert n - bucket_multiple < count <= n  # sizes rounded up to the multiple
            assert bool(bucket.valid[g, :count].all())  # padding only at the end
            assert real.tolist() == list(range(int(real[0]), int(real[0]) + count))
            graph = int(graph_of[real[0]])
            assert int(starts[graph]) == int(real[0]) and sizes[graph] == count
            seen_graph_sizes.append(count)
        seen_nodes.append(node_index[bucket.valid])
        # edge_slot decodes to (graph slot, local target i, local source j) of each edge.
        slot = bucket.edge_slot
        g, rest = slot // (n * n), slot % (n * n)
        i, j = rest // n, rest % n
        src, dst = edge_index[:, bucket.edge_id]
        assert torch.equal(node_index[g, i], dst)
        assert torch.equal(node_index[g, j], src)
        assert bool(bucket.valid[g, i].all()) and bool(bucket.valid[g, j].all())
        assert int(torch.unique(slot).numel()) == int(slot.numel())  # no two edges share a slot
        seen_edges.append(bucket.edge_id)
    # Buckets cover every node and every edge exactly once.
    assert torch.equal(torch.sort(torch.cat(seen_nodes)).values, torch.arange(num_nodes))
    all_edges = torch.cat(seen_edges) if seen_edges else torch.empty(0, dtype=torch.long)
    assert torch.equal(torch.sort(all_edges).values, torch.arange(num_edges))
    assert sorted(seen_graph_sizes) == sorted(sizes)
    # Bucket sizes are distinct (one bucket per rounded size).
    assert len({b.size for b in layout.buckets}) == len(layout.buckets)
    slots = sum(b.valid.numel() for b in layout.buckets)
    assert math.isclose(layout.padding_fraction, 1 - num_nodes / slots)
    if bucket_multiple == 1:
        assert layout.padding_fraction == 0.0


@settings(max_examples=60, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 9), min_size=1, max_size=7),
    bucket_multiple=st.sampled_from([1, 2, 3, 4, 8]),
    seed=st.integers(0, 2**16),
)
def test_layout_for_any_batch_of_complete_graphs(
    sizes: list[int], bucket_multiple: int, seed: int
) -> None:
    gen = torch.Generator().manual_seed(seed)
    edge_index = complete_edges(sizes, gen)
    layout = fully_connected_layout(edge_index, sum(sizes), bucket_multiple)
    check_layout(layout, edge_index, sizes, bucket_multiple)


@pytest.mark.parametrize(
    "sizes",
    [[1], [1, 1, 1], [2], [5, 5, 5, 5], [3, 1, 4, 1, 5], [20], [1, 20, 2, 13]],
)
@pytest.mark.parametrize("bucket_multiple", [1, 4])
def test_layout_fixed_cases(sizes: list[int], bucket_multiple: int) -> None:
    gen = torch.Generator().manual_seed(0)
    for edge_index in (complete_edges(sizes), complete_edges(sizes, gen)):
        check_layout(
            fully_connected_layout(edge_index, sum(sizes), bucket_multiple),
            edge_index,
            sizes,
            bucket_multiple,
        )


def test_equal_sizes_give_one_bucket_without_padding() -> None:
    layout = fully_connected_layout(complete_edges([6] * 5), 30, bucket_multiple=3)
    assert layout is not None
    assert len(layout.buckets) == 1 and layout.buckets[0].size == 6
    assert layout.padding_fraction == 0.0


def test_mixed_sizes_bucketing() -> None:
    sizes = [1, 2, 3, 4, 5, 8, 9]
    layout = fully_connected_layout(complete_edges(sizes), sum(sizes), bucket_multiple=4)
    assert layout is not None
    assert sorted(b.size for b in layout.buckets) == [4, 8, 12]
    exact = fully_connected_layout(complete_edges(sizes), sum(sizes), bucket_multiple=1)
    assert exact is not None
    assert sorted(b.size for b in exact.buckets) == sorted(set(sizes))


def test_no_edges_means_singletons() -> None:
    edge_index = torch.empty(2, 0, dtype=torch.long)
    layout = fully_connected_layout(edge_index, 4, bucket_multiple=1)
    check_layout(layout, edge_index, [1, 1, 1, 1], 1)


def _fc(sizes: list[int]) -> tuple[torch.Tensor, int]:
    return complete_edges(sizes), sum(sizes)


def _drop(edge_index: torch.Tensor, src: int, dst: int) -> torch.Tensor:
    keep = ~((edge_index[0] == src) & (edge_index[1] == dst))
    assert int((~keep).sum()) == 1
    return edge_index[:, keep]


def _add(edge_index: torch.Tensor, src: int, dst: int) -> torch.Tensor:
    return torch.cat([edge_index, torch.tensor([[src], [dst]])], dim=1)


def not_fully_connected_cases() -> list[tuple[str, torch.Tensor, int]]:
    cases = []
    ei, n = _fc([3, 4])
    cases.append(("missing edge", _drop(ei, 0, 1), n))
    cases.append(("missing both directions", _drop(_drop(ei, 0, 1), 1, 0), n))
    # A duplicate plus a missing edge of the same source: every out-degree still matches.
    cases.append(("duplicate edge", _add(_drop(ei, 0, 1), 0, 2), n))
    cases.append(("duplicate edge, other end", _add(_drop(ei, 4, 6), 4, 5), n))
    cases.append(("self loop", _add(ei, 2, 2), n))
    cases.append(("self loop replacing an edge", _add(_drop(ei, 0, 2), 0, 0), n))
    cases.append(("edge between graphs", _add(ei, 2, 3), n))
    cases.append(("edge between graphs, degree kept", _add(_drop(ei, 2, 1), 2, 3), n))
    cases.append(
        (
            "edges between graphs, both ways, degrees kept",
            _add(_add(_drop(_drop(ei, 2, 1), 3, 4), 2, 3), 3, 2),
            n,
        )
    )
    # Directed only: one direction of a pair, and a directed 3-cycle.
    cases.append(("directed pair", torch.tensor([[0], [1]]), 2))
    cases.append(("directed cycle", torch.tensor([[0, 1, 2], [1, 2, 0]]), 3))
    cases.append(("directed pair inside a batch", _add(complete_edges([2, 1, 1]), 2, 3), 4))
    # Interleaved node ranges: graphs {0, 2} and {1, 3}, and {0, 2, 4} and {1, 3}.
    interleaved = torch.tensor([[0, 2, 1, 3], [2, 0, 3, 1]])
    cases.append(("interleaved pairs", interleaved, 4))
    odd = torch.tensor([[0, 0, 2, 2, 4, 4, 1, 3], [2, 4, 0, 4, 0, 2, 3, 1]])
    cases.append(("interleaved triangle and pair", odd, 5))
    # Every degree and the tiling sum match, but node 3's block [1, 3] straddles the
    # graphs {0, 1} and {2, 3} (edge 3 -> 1 crosses them).
    straddle = torch.tensor([[0, 1, 2, 3, 3], [1, 0, 3, 1, 2]])
    cases.append(("straddling block, degrees consistent", straddle, 4))
    # Complete over a non-contiguous node set, with the gap node isolated.
    gap = torch.tensor([[0, 2], [2, 0]])
    cases.append(("complete pair with a gap", gap, 3))
    # Edge referring to a node outside [0, N).
    cases.append(("out of range", complete_edges([3]), 2))
    cases.append(("negative index", torch.tensor([[-1, 0], [0, -1]]), 2))
    return cases


@pytest.mark.parametrize("case", not_fully_connected_cases(), ids=lambda c: c[0])
@pytest.mark.parametrize("bucket_multiple", [1, 4])
def test_rejects_everything_else(case: tuple[str, torch.Tensor, int], bucket_multiple: int) -> None:
    _, edge_index, num_nodes = case
    assert fully_connected_layout(edge_index, num_nodes, bucket_multiple) is None
    gen = torch.Generator().manual_seed(1)
    shuffled = edge_index[:, torch.randperm(edge_index.size(1), generator=gen)]
    assert fully_connected_layout(shuffled, num_nodes, bucket_multiple) is None


@settings(max_examples=60, deadline=None)
@given(
    sizes=st.lists(st.integers(2, 7), min_size=1, max_size=5),
    seed=st.integers(0, 2**16),
    kind=st.sampled_from(["drop", "duplicate", "loop", "cross", "reverse"]),
)
def test_any_single_corruption_is_rejected(sizes: list[int], seed: int, kind: str) -> None:
    gen = torch.Generator().manual_seed(seed)
    edge_index = complete_edges(sizes, gen)
    n, E = sum(sizes), edge_index.size(1)
    e = int(torch.randint(E, (1,), generator=gen))
    src, dst = edge_index[:, e].tolist()
    rest = torch.cat([edge_index[:, :e], edge_index[:, e + 1 :]], dim=1)
    if kind == "drop":
        bad = rest
    elif kind == "duplicate":  # replace the edge by a copy of another edge of the same source
        others = rest[:, rest[0] == src]
        if others.size(1) == 0:
            return
        bad = torch.cat([rest, others[:, :1]], dim=1)
    elif kind == "loop":
        bad = torch.cat([rest, torch.tensor([[src], [src]])], dim=1)
    elif kind == "cross":  # retarget the edge to a node outside its graph
        if len(sizes) == 1:
            return
        bounds = torch.tensor([0, *sizes]).cumsum(0)
        g = int(torch.searchsorted(bounds, torch.tensor(src), right=True)) - 1
        outside = [v for v in range(n) if not int(bounds[g]) <= v < int(bounds[g + 1])]
        bad = torch.cat([rest, torch.tensor([[src], [outside[0]]])], dim=1)
    else:  # reverse: a duplicate of the reverse edge instead of the edge itself
        bad = torch.cat([rest, torch.tensor([[dst], [src]])], dim=1)
    assert fully_connected_layout(bad, n) is None


def test_empty_or_malformed_input_returns_none() -> None:
    assert fully_connected_layout(torch.empty(2, 0, dtype=torch.long), 0) is None
    assert fully_connected_layout(torch.zeros(3, 2, dtype=torch.long), 2) is None
    assert fully_connected_layout(torch.zeros(2, dtype=torch.long), 2) is None


def test_bad_bucket_multiple() -> None:
    with pytest.raises(ValueError, match="bucket_multiple"):
        fully_connected_layout(complete_edges([3]), 3, bucket_multiple=0)
