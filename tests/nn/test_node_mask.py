"""Tests for sir_pyg.nn.node_mask: top-k / threshold / random / full masks and NodeMask."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sir_pyg.nn.node_mask import (
    NodeMask,
    NoNodeMask,
    RandomNodeMask,
    ThresholdNodeMask,
    TopKNodeMask,
    full_node_mask,
    random_node_mask,
    straight_through_weight,
    threshold_node_mask,
    topk_node_mask,
)

# --- helpers (loops allowed in tests) -----------------------------------------------------


def random_batch(
    gen: torch.Generator, max_graphs: int = 6, max_nodes: int = 9, ties: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random scores in [0, 1] and a batch vector; ``ties`` quantises scores to 4 levels."""
    num_graphs = int(torch.randint(1, max_graphs + 1, (1,), generator=gen))
    sizes = torch.randint(1, max_nodes + 1, (num_graphs,), generator=gen)
    batch = torch.repeat_interleave(torch.arange(num_graphs), sizes)
    n = int(sizes.sum())
    if ties:
        score = torch.randint(0, 4, (n,), generator=gen).float() / 3
    else:
        score = torch.rand(n, generator=gen)
    return score, batch


def graphs(batch: torch.Tensor) -> list[list[int]]:
    """Node ids of each graph, by a plain loop over the batch vector."""
    out: list[list[int]] = [[] for _ in range(int(batch.max()) + 1)]
    for i, g in enumerate(batch.tolist()):
        out[g].append(i)
    return out


def ranked(score: list[float], nodes: list[int]) -> list[int]:
    """Nodes by score descending, ties: lower index first."""
    return sorted(nodes, key=lambda i: (-score[i], i))


def reference_topk(score: torch.Tensor, batch: torch.Tensor, k: list[int]) -> torch.Tensor:
    values = score.tolist()
    mask = [False] * score.numel()
    for g, nodes in enumerate(graphs(batch)):
        for i in ranked(values, nodes)[: k[g]]:
            mask[i] = True
    return torch.tensor(mask, dtype=torch.bool)


def reference_threshold(
    score: torch.Tensor, batch: torch.Tensor, tau: float, min_keep: int
) -> torch.Tensor:
    values = score.tolist()
    mask = [v > tau for v in values]
    for nodes in graphs(batch):
        for i in ranked(values, nodes)[:min_keep]:
            mask[i] = True
    return torch.tensor(mask, dtype=torch.bool)


def per_graph_count(mask: torch.Tensor, batch: torch.Tensor) -> list[int]:
    kept = mask.tolist()
    return [sum(kept[i] for i in nodes) for nodes in graphs(batch)]


def all_masks(score: torch.Tensor, batch: torch.Tensor) -> list[NodeMask]:
    return [
        topk_node_mask(score, batch, 2),
        threshold_node_mask(score, batch, 0.5, 1),
        random_node_mask(score, batch, 2, torch.Generator().manual_seed(0)),
        full_node_mask(score, batch),
    ]


# --- top-k ------------------------------------------------------------------------------------


@pytest.mark.parametrize("ties", [False, True])
def test_topk_matches_reference_int_k(ties: bool) -> None:
    gen = torch.Generator().manual_seed(1)
    for _ in range(60):
        score, batch = random_batch(gen, ties=ties)
        k = int(torch.randint(1, 12, (1,), generator=gen))  # often larger than a graph
        out = topk_node_mask(score, batch, k)
        sizes = [len(nodes) for nodes in graphs(batch)]
        expected = reference_topk(score, batch, [k] * len(sizes))
        assert torch.equal(out.mask, expected)
        assert out.k.tolist() == [min(k, s) for s in sizes]
        assert per_graph_count(out.mask, batch) == out.k.tolist()
        assert out.k.dtype == torch.long


@pytest.mark.parametrize("ties", [False, True])
def test_topk_matches_reference_per_graph_k(ties: bool) -> None:
    gen = torch.Generator().manual_seed(2)
    for _ in range(60):
        score, batch = random_batch(gen, ties=ties)
        num_graphs = int(batch.max()) + 1
        k = torch.randint(1, 12, (num_graphs,), generator=gen)
        out = topk_node_mask(score, batch, k)
        sizes = [len(nodes) for nodes in graphs(batch)]
        assert torch.equal(out.mask, reference_topk(score, batch, k.tolist()))
        assert out.k.tolist() == [min(int(a), s) for a, s in zip(k, sizes)]


def test_topk_ties_lower_index_wins() -> None:
    batch = torch.tensor([0, 0, 0, 0, 1, 1, 1])
    score = torch.full((7,), 0.5)
    out = topk_node_mask(score, batch, 2)
    assert out.mask.tolist() == [True, True, False, False, True, True, False]
    score = torch.tensor([0.2, 0.9, 0.2, 0.2, 0.7, 0.1, 0.7])
    out = topk_node_mask(score, batch, 2)
    assert out.mask.tolist() == [True, True, False, False, True, False, True]
    # Deterministic: repeated calls give the same mask.
    for _ in range(5):
        assert torch.equal(topk_node_mask(score, batch, 2).mask, out.mask)


def test_topk_large_batch_ties_and_num_graphs() -> None:
    gen = torch.Generator().manual_seed(3)
    sizes = torch.randint(1, 40, (200,), generator=gen)
    batch = torch.repeat_interleave(torch.arange(200), sizes)
    score = torch.randint(0, 3, (batch.numel(),), generator=gen).float() / 2
    k = torch.randint(1, 10, (200,), generator=gen)
    out = topk_node_mask(score, batch, k, num_graphs=200)
    assert torch.equal(out.mask, reference_topk(score, batch, k.tolist()))
    assert out.num_graphs == 200


@settings(max_examples=25, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 7), min_size=1, max_size=5),
    k=st.integers(1, 8),
    levels=st.integers(1, 5),
    seed=st.integers(0, 2**16),
)
def test_topk_property(sizes: list[int], k: int, levels: int, seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    batch = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    score = torch.randint(0, levels, (batch.numel(),), generator=gen).float() / max(levels, 1)
    out = topk_node_mask(score, batch, k)
    assert torch.equal(out.mask, reference_topk(score, batch, [k] * len(sizes)))


# --- weights and straight-through gradient ----------------------------------------------------


def test_weight_equals_score_times_mask_exactly() -> None:
    gen = torch.Generator().manual_seed(4)
    for _ in range(20):
        score, batch = random_batch(gen, ties=bool(torch.rand(1, generator=gen) < 0.5))
        for out in all_masks(score, batch):
            assert torch.equal(out.weight, score * out.mask)
            assert out.weight.dtype == score.dtype


def test_straight_through_gradient_is_one_everywhere() -> None:
    gen = torch.Generator().manual_seed(5)
    score, batch = random_batch(gen, max_graphs=5, max_nodes=8)
    score = torch.cat([score, torch.tensor([0.05, 0.95, 0.5])])  # one more 3-node graph
    batch = torch.cat([batch, torch.full((3,), int(batch.max()) + 1)])
    base = score.clone()
    makers = {
        "topk": lambda s: topk_node_mask(s, batch, 1),
        "threshold": lambda s: threshold_node_mask(s, batch, 0.7, 1),
        "random": lambda s: random_node_mask(s, batch, 1, torch.Generator().manual_seed(0)),
        "full": lambda s: full_node_mask(s, batch),
    }
    for name, make in makers.items():
        s = base.clone().requires_grad_(True)
        out = make(s)
        if name != "full":
            assert not bool(out.mask.all())  # dropped nodes exist and must still get grad 1
        (grad,) = torch.autograd.grad(out.weight.sum(), s)
        assert torch.equal(grad, torch.ones_like(s)), name
        # With an arbitrary upstream gradient g: d(g . weight)/d score == g.
        s = base.clone().requires_grad_(True)
        g = torch.randn(s.shape, generator=gen)
        (grad,) = torch.autograd.grad((make(s).weight * g).sum(), s)
        assert torch.equal(grad, g), name


def test_straight_through_weight_helper_jacobian() -> None:
    score = torch.tensor([0.3, 0.0, 0.8, 1.0])
    mask = torch.tensor([True, True, False, False])
    jac = torch.autograd.functional.jacobian(lambda s: straight_through_weight(s, mask), score)
    assert torch.equal(jac, torch.eye(4))
    assert torch.equal(straight_through_weight(score, mask), score * mask)


def test_edge_weight_and_kept_fraction() -> None:
    batch = torch.tensor([0, 0, 0, 1, 1])
    score = torch.tensor([0.9, 0.2, 0.6, 0.4, 0.8], requires_grad=True)
    out = topk_node_mask(score, batch, 2)
    edge_index = torch.tensor([[0, 1, 2, 0, 3, 4], [1, 0, 0, 2, 4, 3]])
    ew = out.edge_weight(edge_index)
    w = out.weight.detach()
    assert torch.equal(ew.detach(), w[edge_index[0]] * w[edge_index[1]])
    assert ew[0].item() == 0.0 and ew[1].item() == 0.0  # node 1 is removed
    assert ew[2].item() == pytest.approx(0.6 * 0.9)
    (grad,) = torch.autograd.grad(ew[0], score)  # edge (0, 1): d/ds0 = w1 = 0, d/ds1 = w0
    assert grad.tolist() == pytest.approx([0.0, 0.9, 0.0, 0.0, 0.0])
    assert torch.allclose(out.kept_fraction(), torch.tensor([2 / 3, 1.0]))
    assert torch.equal(out.num_kept, out.k)
    assert out.num_graphs == 2
    assert out.num_nodes == 5


def test_detach_and_to() -> None:
    score = torch.tensor([0.9, 0.2, 0.6], requires_grad=True)
    out = topk_node_mask(score, torch.zeros(3, dtype=torch.long), 1)
    assert out.weight.requires_grad
    det = out.detach()
    assert not det.weight.requires_grad and not det.score.requires_grad
    assert torch.equal(det.weight, out.weight.detach()) and torch.equal(det.mask, out.mask)
    moved = out.to("cpu")
    assert torch.equal(moved.k, out.k) and moved.mask.dtype == torch.bool


def test_edge_weight_errors() -> None:
    out = full_node_mask(torch.rand(3), torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match="`edge_index` must have shape"):
        out.edge_weight(torch.zeros(3, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="`edge_index` must be a long tensor"):
        out.edge_weight(torch.zeros(2, 4))


def test_nodemask_post_init_validates_fields() -> None:
    n = 4
    good = {
        "score": torch.rand(n),
        "weight": torch.rand(n),
        "mask": torch.ones(n, dtype=torch.bool),
        "k": torch.tensor([4]),
        "batch": torch.zeros(n, dtype=torch.long),
    }
    NodeMask(**good)
    bad = [
        ("score", torch.ones(n, dtype=torch.long), r"`NodeMask.score` must be a float"),
        ("score", torch.rand(n, 1), r"`NodeMask.score` must have shape"),
        ("weight", torch.rand(n + 1), r"`NodeMask.weight` must have shape \[4\]"),
        ("weight", torch.ones(n, dtype=torch.long), r"`NodeMask.weight` must be a float"),
        ("mask", torch.ones(n), r"`NodeMask.mask` must be a bool"),
        ("mask", torch.ones(n - 1, dtype=torch.bool), r"`NodeMask.mask` must have shape"),
        ("batch", torch.zeros(n), r"`NodeMask.batch` must be a long"),
        ("batch", torch.zeros(2, dtype=torch.long), r"`NodeMask.batch` must have shape"),
        ("k", torch.tensor([4.0]), r"`NodeMask.k` must be a long"),
        ("k", torch.tensor([[4]]), r"`NodeMask.k` must have shape"),
    ]
    for field, value, pattern in bad:
        with pytest.raises(ValueError, match=pattern):
            NodeMask(**{**good, field: value})


# --- threshold ----------------------------------------------------------------------------


@pytest.mark.parametrize("min_keep", [0, 1, 2, 50])
@pytest.mark.parametrize("tau", [0.0, 0.3, 0.5, 0.9, 1.0])
def test_threshold_matches_reference(tau: float, min_keep: int) -> None:
    gen = torch.Generator().manual_seed(6)
    for _ in range(30):
        score, batch = random_batch(gen, ties=bool(torch.rand(1, generator=gen) < 0.5))
        out = threshold_node_mask(score, batch, tau, min_keep)
        assert torch.equal(out.mask, reference_threshold(score, batch, tau, min_keep))
        assert out.k.tolist() == per_graph_count(out.mask, batch)
        if min_keep > 0:
            assert bool((out.k >= 1).all())


def test_threshold_fallback_keeps_top_scored() -> None:
    batch = torch.tensor([0, 0, 0, 1, 1])
    score = torch.tensor([0.1, 0.3, 0.2, 0.9, 0.6])
    out = threshold_node_mask(score, batch, 0.5, min_keep=1)
    assert out.mask.tolist() == [False, True, False, True, True]
    assert out.k.tolist() == [1, 2]
    out = threshold_node_mask(score, batch, 0.5, min_keep=0)
    assert out.mask.tolist() == [False, False, False, True, True]
    assert out.k.tolist() == [0, 2]
    # Strictly greater: a score equal to the threshold is not kept by the threshold rule.
    out = threshold_node_mask(torch.tensor([0.5, 0.5]), torch.tensor([0, 0]), 0.5, 0)
    assert out.mask.tolist() == [False, False]


# --- random -------------------------------------------------------------------------------


def test_random_mask_counts_and_seed_reproducible() -> None:
    gen = torch.Generator().manual_seed(7)
    for _ in range(50):
        score, batch = random_batch(gen)
        num_graphs = int(batch.max()) + 1
        k = torch.randint(1, 10, (num_graphs,), generator=gen)
        a = random_node_mask(score, batch, k, torch.Generator().manual_seed(11))
        b = random_node_mask(score, batch, k, torch.Generator().manual_seed(11))
        assert torch.equal(a.mask, b.mask)
        sizes = [len(nodes) for nodes in graphs(batch)]
        expected = [min(int(x), s) for x, s in zip(k, sizes)]
        assert per_graph_count(a.mask, batch) == expected
        assert a.k.tolist() == expected
        assert torch.equal(a.weight, score * a.mask)


def test_random_mask_seeds_differ_and_is_roughly_uniform() -> None:
    batch = torch.zeros(5, dtype=torch.long)
    score = torch.linspace(0, 1, 5)  # random selection ignores the scores
    module = RandomNodeMask(k=2, seed=0)
    draws = torch.stack([module(score, batch).mask for _ in range(1000)]).float()
    freq = draws.mean(0)
    assert torch.allclose(freq, torch.full((5,), 0.4), atol=0.06)
    assert torch.equal(draws.sum(1), torch.full((1000,), 2.0))
    assert len({tuple(row.tolist()) for row in draws}) == 10  # all C(5, 2) subsets appear


def test_random_module_deterministic_sequence() -> None:
    gen = torch.Generator().manual_seed(8)
    score, batch = random_batch(gen, max_graphs=4, max_nodes=12)
    k = torch.full((int(batch.max()) + 1,), 3)
    a, b = RandomNodeMask(seed=5), RandomNodeMask(seed=5)
    seq_a = [a(score, batch, k).mask for _ in range(5)]
    seq_b = [b(score, batch, k).mask for _ in range(5)]
    assert all(torch.equal(x, y) for x, y in zip(seq_a, seq_b))
    assert not all(torch.equal(seq_a[0], x) for x in seq_a[1:])  # it does not repeat
    other = RandomNodeMask(seed=6)
    seq_c = [other(score, batch, k).mask for _ in range(5)]
    assert not all(torch.equal(x, y) for x, y in zip(seq_a, seq_c))


# --- full ---------------------------------------------------------------------------------


def test_full_mask_keeps_everything() -> None:
    batch = torch.tensor([0, 0, 1, 2, 2, 2])
    score = torch.rand(6)
    out = full_node_mask(score, batch)
    assert bool(out.mask.all())
    assert out.k.tolist() == [2, 1, 3]
    assert torch.equal(out.weight, score)
    assert torch.equal(out.kept_fraction(), torch.ones(3))


# --- modules ------------------------------------------------------------------------------


def test_modules_forward_and_repr() -> None:
    batch = torch.tensor([0, 0, 0, 1, 1])
    score = torch.tensor([0.1, 0.8, 0.5, 0.3, 0.9])
    k = torch.tensor([1, 2])
    assert TopKNodeMask()(score, batch, k).mask.tolist() == [False, True, False, True, True]
    # An int k at construction overrides the per-graph k given to forward.
    fixed = TopKNodeMask(k=2)(score, batch, k)
    assert fixed.mask.tolist() == [False, True, True, True, True]
    assert TopKNodeMask()(score, batch, 1).k.tolist() == [1, 1]
    thr = ThresholdNodeMask(0.4, 1)(score, batch, k)  # k ignored
    assert thr.mask.tolist() == [False, True, True, False, True]
    assert NoNodeMask()(score, batch, k).mask.all()
    assert RandomNodeMask(k=1, seed=0)(score, batch, k).k.tolist() == [1, 1]
    assert RandomNodeMask(seed=0)(score, batch, k).k.tolist() == [1, 2]
    assert repr(TopKNodeMask()) == "TopKNodeMask(k=None)"
    assert repr(TopKNodeMask(3)) == "TopKNodeMask(k=3)"
    assert repr(ThresholdNodeMask()) == "ThresholdNodeMask(threshold=0.5, min_keep=1)"
    assert repr(RandomNodeMask(k=2, seed=3)) == "RandomNodeMask(k=2, seed=3)"
    assert repr(NoNodeMask()) == "NoNodeMask()"


def test_module_errors() -> None:
    batch = torch.zeros(3, dtype=torch.long)
    score = torch.rand(3)
    with pytest.raises(ValueError, match="`k` is required"):
        TopKNodeMask()(score, batch)
    with pytest.raises(ValueError, match="`k` is required"):
        RandomNodeMask()(score, batch)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="`k` must be None or an int >= 1"):
            TopKNodeMask(bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="`k` must be None or an int >= 1"):
            RandomNodeMask(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"`threshold` must be a number in \[0, 1\]"):
        ThresholdNodeMask(1.5)
    with pytest.raises(ValueError, match=r"`threshold` must be a number in \[0, 1\]"):
        ThresholdNodeMask(float("nan"))
    with pytest.raises(ValueError, match="`min_keep` must be an int >= 0"):
        ThresholdNodeMask(0.5, -1)


# --- input errors ---------------------------------------------------------------------------


def test_function_errors() -> None:
    batch = torch.tensor([0, 0, 1])
    score = torch.tensor([0.2, 0.4, 0.6])
    cases: list[tuple[object, str]] = [
        (lambda: topk_node_mask(score, batch, 0), r"`k` must be >= 1, got 0"),
        (lambda: topk_node_mask(score, batch, -3), r"`k` must be >= 1"),
        (lambda: topk_node_mask(score, batch, torch.tensor([1, 0])), r"`k` must be >= 1"),
        (lambda: topk_node_mask(score, batch, torch.tensor([1.0, 2.0])), r"`k` must be an int"),
        (lambda: topk_node_mask(score, batch, torch.tensor([1, 2, 3])), r"`k` must have shape"),
        (lambda: topk_node_mask(score, batch, 2.0), r"`k` must be an int"),  # type: ignore[arg-type]
        (lambda: topk_node_mask(score, batch, True), r"`k` must be an int"),
        (lambda: random_node_mask(score, batch, 0), r"`k` must be >= 1"),
        (
            lambda: topk_node_mask(torch.tensor([0.2, float("nan"), 0.1]), batch, 1),
            r"`score` contains 1 non-finite",
        ),
        (
            lambda: threshold_node_mask(torch.tensor([0.2, float("inf"), 0.1]), batch),
            r"`score` contains 1 non-finite",
        ),
        (lambda: topk_node_mask(torch.tensor([0.2, 1.5, 0.1]), batch, 1), r"`score` must be <= 1"),
        (lambda: full_node_mask(torch.tensor([-0.1, 0.5, 0.1]), batch), r"`score` must be >= 0"),
        (lambda: topk_node_mask(torch.tensor([1, 0, 1]), batch, 1), r"`score` must be a floating"),
        (lambda: topk_node_mask(score.view(3, 1), batch, 1), r"`score` must have shape"),
        (lambda: topk_node_mask(score, torch.tensor([0, 1]), 1), r"`batch` must have shape \[3\]"),
        (lambda: topk_node_mask(score, batch.float(), 1), r"`batch` must be a long tensor"),
        (lambda: topk_node_mask(score, torch.tensor([0, 2, 2]), 1), r"`batch` skips graph 1"),
        (lambda: topk_node_mask(score, torch.tensor([1, 0, 0]), 1), r"`batch` must be sorted"),
        (
            lambda: topk_node_mask(torch.empty(0), torch.empty(0, dtype=torch.long), 1),
            r"`batch` is empty",
        ),
        (lambda: topk_node_mask(score, batch, 1, num_graphs=3), r"`num_graphs`=3 but `batch`"),
        (lambda: full_node_mask(score, batch, num_graphs=0), r"`num_graphs` must be a positive"),
        (lambda: threshold_node_mask(score, batch, -0.1), r"`threshold` must be a number"),
        (lambda: threshold_node_mask(score, batch, 0.5, -1), r"`min_keep` must be an int >= 0"),
    ]
    for fn, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            fn()  # type: ignore[operator]
