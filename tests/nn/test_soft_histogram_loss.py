"""Tests for sir_pyg.nn.soft_histogram_loss."""

from __future__ import annotations

import math

import pytest
import torch

from sir_pyg.constants import HISTOGRAM_BINS, HISTOGRAM_SIGMA
from sir_pyg.nn.soft_histogram_loss import SoftHistogramLoss, soft_histogram_loss


def reference_loss(scores: list[list[float]], num_bins: int, sigma: float) -> float:
    """Per-graph loop in plain Python floats."""
    centres = [b / (num_bins - 1) for b in range(num_bins)]
    losses = []
    for graph in scores:
        hist = [sum(math.exp(-0.5 * ((s - c) / sigma) ** 2) for s in graph) for c in centres]
        total = sum(hist)
        losses.append(sum((h / total - 1 / num_bins) ** 2 for h in hist) / num_bins)
    return sum(losses) / len(losses)


def make_batch(scores: list[list[float]]) -> tuple[torch.Tensor, torch.Tensor]:
    flat = torch.tensor([s for graph in scores for s in graph], dtype=torch.float64)
    batch = torch.repeat_interleave(
        torch.arange(len(scores)), torch.tensor([len(graph) for graph in scores])
    )
    return flat, batch


@pytest.mark.parametrize(("num_bins", "sigma"), [(10, 0.05), (2, 0.3), (5, 0.1), (20, 0.02)])
def test_matches_per_graph_loop_reference(num_bins: int, sigma: float) -> None:
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        num_graphs = int(torch.randint(1, 6, (1,), generator=gen))
        scores = [
            torch.rand(int(torch.randint(1, 15, (1,), generator=gen)), generator=gen).tolist()
            for _ in range(num_graphs)
        ]
        score, batch = make_batch(scores)
        got = soft_histogram_loss(score, batch, num_bins, sigma)
        assert got.dim() == 0
        assert float(got) == pytest.approx(reference_loss(scores, num_bins, sigma), rel=1e-9)


def test_spread_is_near_zero_and_collapse_is_large() -> None:
    centres = torch.linspace(0, 1, HISTOGRAM_BINS)
    batch = torch.zeros(HISTOGRAM_BINS, dtype=torch.long)
    spread = soft_histogram_loss(centres, batch)
    # Two copies of each centre: still evenly spread.
    spread2 = soft_histogram_loss(centres.repeat(2), torch.zeros(20, dtype=torch.long))
    collapsed = soft_histogram_loss(torch.full((10,), 0.5), batch)
    at_centre = soft_histogram_loss(torch.zeros(10), batch)
    worst = (1 - 1 / HISTOGRAM_BINS) / HISTOGRAM_BINS  # all mass in one bin
    assert float(spread) < 1e-4
    assert float(spread2) == pytest.approx(float(spread), rel=1e-5)
    assert float(collapsed) > 100 * float(spread)
    assert 0.7 * worst < float(at_centre) <= worst
    # Random uniform scores lie in between.
    uniform = soft_histogram_loss(
        torch.rand(200, generator=torch.Generator().manual_seed(1)),
        torch.zeros(200, dtype=torch.long),
    )
    assert float(spread) < float(uniform) < float(collapsed)


def test_batched_equals_mean_of_per_graph() -> None:
    gen = torch.Generator().manual_seed(2)
    sizes = torch.randint(1, 12, (7,), generator=gen)
    score = torch.rand(int(sizes.sum()), generator=gen, dtype=torch.float64)
    batch = torch.repeat_interleave(torch.arange(7), sizes)
    batched = soft_histogram_loss(score, batch, num_graphs=7)
    singles = [
        soft_histogram_loss(score[batch == g], torch.zeros(int(sizes[g]), dtype=torch.long))
        for g in range(7)
    ]
    assert torch.allclose(batched, torch.stack(singles).mean())
    # Every graph counts equally: not the same as pooling all nodes into one histogram.
    pooled = soft_histogram_loss(score, torch.zeros_like(batch))
    assert not torch.allclose(batched, pooled)


def test_gradients_finite_and_descent_spreads_scores() -> None:
    for values in (torch.full((8,), 0.5), torch.zeros(8), torch.ones(8), torch.rand(8)):
        score = values.clone().requires_grad_(True)
        loss = soft_histogram_loss(score, torch.zeros(8, dtype=torch.long))
        (grad,) = torch.autograd.grad(loss, score)
        assert bool(torch.isfinite(grad).all())
    # A few gradient steps from nearly collapsed scores lower the loss.
    gen = torch.Generator().manual_seed(3)
    logits = (0.1 * torch.randn(10, generator=gen)).requires_grad_(True)
    batch = torch.zeros(10, dtype=torch.long)
    opt = torch.optim.Adam([logits], lr=0.1)
    first = soft_histogram_loss(torch.sigmoid(logits), batch).item()
    for _ in range(100):
        opt.zero_grad()
        soft_histogram_loss(torch.sigmoid(logits), batch).backward()
        opt.step()
    last = soft_histogram_loss(torch.sigmoid(logits), batch).item()
    assert last < 0.25 * first


def test_tiny_sigma_stays_finite() -> None:
    score = torch.tensor([0.05, 0.06], requires_grad=True)  # far from every centre
    loss = soft_histogram_loss(score, torch.zeros(2, dtype=torch.long), sigma=1e-4)
    assert bool(torch.isfinite(loss))
    (grad,) = torch.autograd.grad(loss, score)
    assert bool(torch.isfinite(grad).all())


def test_module_defaults_and_repr() -> None:
    module = SoftHistogramLoss()
    assert module.num_bins == HISTOGRAM_BINS
    assert module.sigma == HISTOGRAM_SIGMA
    assert repr(module) == f"SoftHistogramLoss(num_bins={HISTOGRAM_BINS}, sigma={HISTOGRAM_SIGMA})"
    score = torch.rand(6)
    batch = torch.tensor([0, 0, 0, 1, 1, 1])
    assert torch.equal(module(score, batch), soft_histogram_loss(score, batch))
    assert torch.equal(
        SoftHistogramLoss(4, 0.2)(score, batch), soft_histogram_loss(score, batch, 4, 0.2)
    )


def test_errors() -> None:
    score = torch.tensor([0.1, 0.5, 0.9])
    batch = torch.tensor([0, 0, 1])
    cases = [
        (lambda: soft_histogram_loss(score, batch, num_bins=1), r"`num_bins` must be an int >= 2"),
        (lambda: soft_histogram_loss(score, batch, num_bins=2.5), r"`num_bins` must be an int"),  # type: ignore[arg-type]
        (
            lambda: soft_histogram_loss(score, batch, sigma=0.0),
            r"`sigma` must be a finite number > 0",
        ),
        (lambda: soft_histogram_loss(score, batch, sigma=-1), r"`sigma` must be a finite"),
        (lambda: soft_histogram_loss(score, batch, sigma=math.inf), r"`sigma` must be a finite"),
        (lambda: SoftHistogramLoss(num_bins=0), r"`num_bins` must be an int >= 2"),
        (lambda: SoftHistogramLoss(sigma=float("nan")), r"`sigma` must be a finite"),
        (
            lambda: soft_histogram_loss(torch.tensor([0.1, float("nan"), 0.3]), batch),
            r"`score` contains 1 non-finite",
        ),
        (
            lambda: soft_histogram_loss(torch.tensor([0.1, 1.2, 0.3]), batch),
            r"`score` must be <= 1",
        ),
        (
            lambda: soft_histogram_loss(torch.tensor([0, 1, 1]), batch),
            r"`score` must be a floating",
        ),
        (
            lambda: soft_histogram_loss(score, torch.tensor([0, 1])),
            r"`batch` must have shape \[3\]",
        ),
        (
            lambda: soft_histogram_loss(torch.empty(0), torch.empty(0, dtype=torch.long)),
            r"`batch` is empty",
        ),
        (lambda: soft_histogram_loss(score, batch, num_graphs=4), r"`num_graphs`=4 but"),
    ]
    for fn, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            fn()
