"""Properties of the SIR node scorer :class:`sir_pyg.nn.film_decoder.FiLMDecoder`."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import Tensor

from sir_pyg.nn.film_decoder import FiLMDecoder

F_IN = 12
G_IN = 10
ATOL = 1e-5


def make_model(seed: int = 0, **kwargs: object) -> FiLMDecoder:
    torch.manual_seed(seed)
    defaults: dict[str, object] = {"hidden_channels": 32, "num_layers": 2, "heads": 4}
    defaults.update(kwargs)
    return FiLMDecoder(F_IN, G_IN, **defaults).eval()  # type: ignore[arg-type]


def make_batch(sizes: list[int], seed: int = 1) -> tuple[Tensor, Tensor, Tensor]:
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(sum(sizes), F_IN, generator=gen)
    batch = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    goal = torch.randn(len(sizes), G_IN, generator=gen)
    return x, batch, goal


def graph_slices(sizes: list[int]) -> list[slice]:
    starts = [0, *torch.tensor(sizes).cumsum(0).tolist()]
    return [slice(a, b) for a, b in itertools.pairwise(starts)]


MIXED = [3, 1, 7, 2, 5]


def test_scores_are_probabilities_one_per_node() -> None:
    model = make_model()
    x, batch, goal = make_batch(MIXED)
    scores = model(x, batch, goal)
    assert scores.shape == (x.size(0),)
    assert scores.dtype == x.dtype
    assert bool(((scores > 0) & (scores < 1)).all())
    # Not collapsed at initialisation: nodes get different scores.
    assert float(scores.detach().std()) > 1e-3


def test_node_permutation_equivariance_within_graphs() -> None:
    model = make_model()
    x, batch, goal = make_batch(MIXED)
    torch.manual_seed(3)
    perm = torch.cat([s.start + torch.randperm(s.stop - s.start) for s in graph_slices(MIXED)])
    assert not torch.equal(perm, torch.arange(len(perm)))
    out = model(x, batch, goal)
    out_perm = model(x[perm], batch, goal)  # batch is unchanged: nodes stay in their graph
    torch.testing.assert_close(out_perm, out[perm], atol=ATOL, rtol=0)


def test_reversing_node_order_is_not_causal() -> None:
    # A causal mask would make the first node's score independent of the others.
    model = make_model()
    x, batch, goal = make_batch([6])
    out = model(x, batch, goal)
    torch.testing.assert_close(model(x.flip(0), batch, goal), out.flip(0), atol=ATOL, rtol=0)
    changed = x.clone()
    changed[-1] += 3.0
    assert not torch.allclose(model(changed, batch, goal)[0], out[0], atol=1e-4)


def test_batched_equals_per_graph() -> None:
    model = make_model()
    x, batch, goal = make_batch(MIXED)
    out = model(x, batch, goal)
    for g, s in enumerate(graph_slices(MIXED)):
        n = s.stop - s.start
        alone = model(x[s], torch.zeros(n, dtype=torch.long), goal[g : g + 1])
        torch.testing.assert_close(out[s], alone, atol=ATOL, rtol=0)


def test_graph_order_in_batch_does_not_matter() -> None:
    model = make_model()
    x, batch, goal = make_batch(MIXED)
    out = model(x, batch, goal)
    slices = graph_slices(MIXED)
    order = [3, 0, 4, 1, 2]
    x2 = torch.cat([x[slices[g]] for g in order])
    batch2 = torch.repeat_interleave(
        torch.arange(len(order)), torch.tensor([MIXED[g] for g in order])
    )
    out2 = model(x2, batch2, goal[order])
    expected = torch.cat([out[slices[g]] for g in order])
    torch.testing.assert_close(out2, expected, atol=ATOL, rtol=0)


def test_padding_independence() -> None:
    model = make_model()
    x, batch, goal = make_batch(MIXED)
    out = model(x, batch, goal)
    # Add a much larger graph: every other graph now carries more padding.
    big_x, _, big_goal = make_batch([20], seed=7)
    x2 = torch.cat([x, big_x])
    batch2 = torch.cat([batch, torch.full((20,), len(MIXED))])
    out2 = model(x2, batch2, torch.cat([goal, big_goal]))
    torch.testing.assert_close(out2[: x.size(0)], out, atol=ATOL, rtol=0)
    # Extra padding requested explicitly changes nothing either.
    out3 = model(x, batch, goal, num_graphs=len(MIXED), max_num_nodes=30)
    torch.testing.assert_close(out3, out, atol=ATOL, rtol=0)


_PROPERTY_MODEL = make_model(seed=5, hidden_channels=16, heads=2, num_layers=1)


@settings(max_examples=15, deadline=None)
@given(st.lists(st.integers(1, 6), min_size=1, max_size=4), st.integers(0, 2**16))
def test_batched_equals_per_graph_property(sizes: list[int], seed: int) -> None:
    model = _PROPERTY_MODEL
    x, batch, goal = make_batch(sizes, seed=seed)
    out = model(x, batch, goal)
    assert bool(((out > 0) & (out < 1)).all())
    for g, s in enumerate(graph_slices(sizes)):
        n = s.stop - s.start
        alone = model(x[s], torch.zeros(n, dtype=torch.long), goal[g : g + 1])
        torch.testing.assert_close(out[s], alone, atol=ATOL, rtol=0)


def test_goal_conditions_the_scores() -> None:
    model = make_model()
    x, _, _ = make_batch([6])
    gen = torch.Generator().manual_seed(11)
    goal_a, goal_b = torch.randn(2, G_IN, generator=gen)
    # The same graph twice in one batch, with two goals or with one goal twice.
    xx = torch.cat([x, x])
    batch = torch.repeat_interleave(torch.arange(2), 6)
    diff = model(xx, batch, torch.stack([goal_a, goal_b]))
    same = model(xx, batch, torch.stack([goal_a, goal_a]))
    assert float((diff[:6] - diff[6:]).detach().abs().max()) > 1e-3
    torch.testing.assert_close(same[:6], same[6:], atol=ATOL, rtol=0)
    # The score ranking depends on the goal, not only a per-graph offset.
    assert not torch.allclose(diff[:6] - diff[:6].mean(), diff[6:] - diff[6:].mean(), atol=1e-4)


def test_gradients_reach_every_parameter_and_the_input() -> None:
    model = make_model().train()
    x, batch, goal = make_batch(MIXED)
    x.requires_grad_(True)
    goal.requires_grad_(True)
    scores = model(x, batch, goal)
    weights = torch.linspace(-1.0, 1.0, scores.numel())
    (scores * weights).sum().backward()
    for name, param in model.named_parameters():
        assert param.grad is not None, name
        assert bool(torch.isfinite(param.grad).all()), name
        assert float(param.grad.abs().sum()) > 0, name
    for name, t in (("x", x), ("goal", goal)):
        assert t.grad is not None, name
        assert bool(torch.isfinite(t.grad).all()), name
        assert float(t.grad.abs().sum()) > 0, name
    # Every node, including the 1-node graph, gets a gradient.
    assert bool((x.grad.abs().sum(1) > 0).all())  # type: ignore[union-attr]


def test_eval_mode_is_deterministic_and_dropout_acts_in_training() -> None:
    model = make_model(dropout=0.3)
    x, batch, goal = make_batch(MIXED)
    assert torch.equal(model(x, batch, goal), model(x, batch, goal))
    model.train()
    torch.manual_seed(0)
    a = model(x, batch, goal)
    b = model(x, batch, goal)
    assert not torch.allclose(a, b)


def test_defaults_repr_and_reset_parameters() -> None:
    torch.manual_seed(0)
    model = FiLMDecoder(F_IN, G_IN)
    assert model.hidden_channels == 128
    assert model.num_layers == 2
    assert model.heads == 4
    assert model.ff_channels == 4 * 128
    assert len(model.layers) == 2
    assert repr(model) == (
        f"FiLMDecoder(in_channels={F_IN}, goal_channels={G_IN}, hidden_channels=128, "
        "num_layers=2, heads=4)"
    )
    before = {k: v.clone() for k, v in model.state_dict().items()}
    model.reset_parameters()
    after = model.state_dict()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert any("modulation" in k for k in changed)
    assert any(k.startswith("lin_out") for k in changed)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"hidden_channels": 30, "heads": 4}, r"`hidden_channels` \(30\) must be divisible"),
        ({"hidden_channels": 0}, "`hidden_channels` must be a positive int"),
        ({"num_layers": 0}, "`num_layers` must be a positive int"),
        ({"heads": -1}, "`heads` must be a positive int"),
        ({"ff_channels": 0}, "`ff_channels` must be a positive int"),
        ({"goal_tokens": 0}, "`goal_tokens` must be a positive int"),
        ({"dropout": 1.0}, r"`dropout` must be in \[0, 1\)"),
    ],
)
def test_constructor_errors(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FiLMDecoder(F_IN, G_IN, **kwargs)  # type: ignore[arg-type]


def test_constructor_rejects_bad_in_channels() -> None:
    with pytest.raises(ValueError, match="`in_channels` must be a positive int"):
        FiLMDecoder(0, G_IN)
    with pytest.raises(ValueError, match="`goal_channels` must be a positive int"):
        FiLMDecoder(F_IN, 2.5)  # type: ignore[arg-type]


def _nan_at(t: Tensor, index: tuple[int, int]) -> Tensor:
    t = t.clone()
    t[index] = math.nan
    return t


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("wrong_in_channels", r"`x` must have shape \[num_nodes, in_channels=12\]"),
        ("x_not_2d", r"`x` must have shape \[\*, \*\]"),
        ("x_int", "`x` must be a floating-point tensor"),
        ("goal_rows", "`goal` must have one row per graph: `batch` holds 5 graphs"),
        ("goal_channels", r"`goal` must have shape \[num_graphs, goal_channels=10\]"),
        ("nan_x", r"`x` contains 1 non-finite value"),
        ("inf_goal", r"`goal` contains 1 non-finite value"),
        ("nan_goal", r"`goal` contains 1 non-finite value"),
        ("batch_length", r"`batch` must have shape \[18\]"),
        ("batch_float", "`batch` must be a long tensor"),
        ("batch_unsorted", "`batch` must be sorted and start at 0"),
        ("batch_gap", "`batch` skips graph 1"),
        ("num_graphs", "`num_graphs` is 4 but `batch` holds 5 graphs"),
        ("max_num_nodes", "`max_num_nodes` is 3 but a graph in `batch` has 7 nodes"),
    ],
)
def test_forward_errors(case: str, match: str) -> None:
    model = make_model()
    x, batch, goal = make_batch(MIXED)
    kwargs: dict[str, int] = {}
    if case == "wrong_in_channels":
        x = torch.randn(x.size(0), F_IN + 1)
    elif case == "x_not_2d":
        x = x.unsqueeze(0)
    elif case == "x_int":
        x = x.long()
    elif case == "goal_rows":
        goal = goal[:4]
    elif case == "goal_channels":
        goal = torch.randn(len(MIXED), G_IN - 1)
    elif case == "nan_x":
        x = _nan_at(x, (2, 3))
    elif case == "inf_goal":
        goal = goal.clone()
        goal[1, 0] = math.inf
    elif case == "nan_goal":
        goal = _nan_at(goal, (4, 9))
    elif case == "batch_length":
        batch = batch[:-1]
    elif case == "batch_float":
        batch = batch.float()
    elif case == "batch_unsorted":
        batch = batch.flip(0)
    elif case == "batch_gap":
        batch = torch.where(batch >= 1, batch + 1, batch)
        goal = torch.randn(len(MIXED) + 1, G_IN)
    elif case == "num_graphs":
        kwargs["num_graphs"] = 4
    elif case == "max_num_nodes":
        kwargs["max_num_nodes"] = 3
    with pytest.raises(ValueError, match=match):
        model(x, batch, goal, **kwargs)


def test_compile_fullgraph_matches_eager() -> None:
    # backend="eager" checks graph capture without graph breaks, quickly; inductor is slow.
    model = make_model()
    x, batch, goal = make_batch(MIXED)
    expected = model(x, batch, goal)
    compiled = torch.compile(model, fullgraph=True, backend="eager")
    out = compiled(x, batch, goal, max_num_nodes=max(MIXED))
    torch.testing.assert_close(out, expected, atol=ATOL, rtol=0)


@pytest.mark.slow
def test_compile_fullgraph_inductor_forward_backward() -> None:
    model = make_model().train()
    x, batch, goal = make_batch(MIXED)
    x.requires_grad_(True)
    expected = model(x, batch, goal)
    expected.sum().backward()
    grad_expected = x.grad.clone()  # type: ignore[union-attr]
    x.grad = None
    compiled = torch.compile(model, fullgraph=True)
    out = compiled(x, batch, goal, max_num_nodes=max(MIXED))
    out.sum().backward()
    torch.testing.assert_close(out, expected, atol=ATOL, rtol=0)
    torch.testing.assert_close(x.grad, grad_expected, atol=1e-4, rtol=1e-4)
