"""Tests for sir_pyg.nn.weighted_mean_pool."""

from __future__ import annotations

import pytest
import torch

from sir_pyg.nn.node_mask import topk_node_mask
from sir_pyg.nn.weighted_mean_pool import WeightedMeanPool, weighted_mean_pool


def random_case(
    gen: torch.Generator, features: int = 5
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    num_graphs = int(torch.randint(1, 7, (1,), generator=gen))
    sizes = torch.randint(1, 10, (num_graphs,), generator=gen)
    batch = torch.repeat_interleave(torch.arange(num_graphs), sizes)
    n = batch.numel()
    x = torch.randn(n, features, generator=gen, dtype=torch.float64)
    weight = torch.rand(n, generator=gen, dtype=torch.float64)
    weight[torch.rand(n, generator=gen) < 0.4] = 0.0
    return x, weight, batch


def reference_pool(x: torch.Tensor, weight: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
    num_graphs = int(batch.max()) + 1
    out = torch.zeros(num_graphs, x.size(1), dtype=x.dtype)
    for g in range(num_graphs):
        total = torch.zeros(x.size(1), dtype=x.dtype)
        count = 0
        for i in range(batch.numel()):
            if int(batch[i]) == g:
                total += weight[i] * x[i]
                count += int(weight[i] > 0)
        out[g] = total / max(count, 1)
    return out


def test_matches_loop_reference() -> None:
    gen = torch.Generator().manual_seed(0)
    for _ in range(30):
        x, weight, batch = random_case(gen)
        got = weighted_mean_pool(x, weight, batch)
        assert got.shape == (int(batch.max()) + 1, x.size(1))
        assert torch.allclose(got, reference_pool(x, weight, batch))


def test_binary_weights_give_mean_over_kept_nodes() -> None:
    gen = torch.Generator().manual_seed(1)
    for _ in range(20):
        x, weight, batch = random_case(gen)
        keep = weight > 0
        got = weighted_mean_pool(x, keep.double(), batch)
        for g in range(int(batch.max()) + 1):
            nodes = (batch == g) & keep
            expected = x[nodes].mean(0) if bool(nodes.any()) else torch.zeros(x.size(1)).double()
            assert torch.allclose(got[g], expected)


def test_all_zero_graph_pools_to_zero_vector() -> None:
    x = torch.randn(5, 3)
    weight = torch.tensor([0.0, 0.0, 0.5, 1.0, 0.0])
    batch = torch.tensor([0, 0, 1, 1, 2])
    out = weighted_mean_pool(x, weight, batch)
    assert torch.equal(out[0], torch.zeros(3))
    assert torch.equal(out[2], torch.zeros(3))
    assert torch.allclose(out[1], (0.5 * x[2] + x[3]) / 2)


def test_invariant_to_features_of_zero_weight_nodes() -> None:
    gen = torch.Generator().manual_seed(2)
    for _ in range(20):
        x, weight, batch = random_case(gen)
        noise = 1e3 * torch.randn(x.shape, generator=gen, dtype=x.dtype)
        x2 = torch.where((weight > 0).unsqueeze(-1), x, x + noise)
        assert torch.equal(
            weighted_mean_pool(x, weight, batch), weighted_mean_pool(x2, weight, batch)
        )


def test_batched_equals_per_graph() -> None:
    gen = torch.Generator().manual_seed(3)
    x, weight, batch = random_case(gen)
    num_graphs = int(batch.max()) + 1
    batched = weighted_mean_pool(x, weight, batch, num_graphs=num_graphs)
    for g in range(num_graphs):
        nodes = batch == g
        single = weighted_mean_pool(
            x[nodes], weight[nodes], torch.zeros(int(nodes.sum()), dtype=torch.long)
        )
        assert torch.allclose(batched[g], single[0])


def test_gradients_reach_scores_of_dropped_nodes() -> None:
    x = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    score = torch.tensor([0.9, 0.5, 0.1], requires_grad=True)
    batch = torch.zeros(3, dtype=torch.long)
    out = topk_node_mask(score, batch, 2)
    pooled = weighted_mean_pool(x, out.weight, batch)
    assert torch.allclose(pooled[0], (0.9 * x[0] + 0.5 * x[1]) / 2)
    (grad,) = torch.autograd.grad(pooled.sum(), score)
    # d pooled / d NW(n) = x_n / count, passed straight through to NS(n), dropped node included.
    assert torch.allclose(grad, x.sum(1) / 2)


def test_dtype_follows_x_and_module_repr() -> None:
    x = torch.randn(4, 2, dtype=torch.float64)
    weight = torch.tensor([1.0, 0.0, 0.5, 0.2])
    batch = torch.tensor([0, 0, 1, 1])
    module = WeightedMeanPool()
    out = module(x, weight, batch)
    assert out.dtype == torch.float64
    assert torch.equal(out, weighted_mean_pool(x, weight, batch))
    assert repr(module) == "WeightedMeanPool()"


def test_errors() -> None:
    x = torch.randn(3, 2)
    weight = torch.tensor([0.5, 0.0, 1.0])
    batch = torch.tensor([0, 0, 1])
    cases = [
        (
            lambda: weighted_mean_pool(x, torch.tensor([0.5, -0.1, 1.0]), batch),
            r"`weight` must be >= 0",
        ),
        (
            lambda: weighted_mean_pool(x, torch.tensor([0.5, float("inf"), 1.0]), batch),
            r"`weight` contains 1 non-finite",
        ),
        (lambda: weighted_mean_pool(x, weight.long(), batch), r"`weight` must be a floating"),
        (lambda: weighted_mean_pool(x, weight[:2], batch), r"`weight` must have shape \[3\]"),
        (lambda: weighted_mean_pool(x[:, 0], weight, batch), r"`x` must have shape \[\*, \*\]"),
        (lambda: weighted_mean_pool(x.long(), weight, batch), r"`x` must be a floating"),
        (lambda: weighted_mean_pool(x, weight, batch[:2]), r"`batch` must have shape \[3\]"),
        (lambda: weighted_mean_pool(x, weight, torch.tensor([0, 0, 2])), r"`batch` skips graph 1"),
        (
            lambda: weighted_mean_pool(
                torch.empty(0, 2), torch.empty(0), torch.empty(0, dtype=torch.long)
            ),
            r"`batch` is empty",
        ),
        (lambda: weighted_mean_pool(x, weight, batch, num_graphs=3), r"`num_graphs`=3 but"),
    ]
    for fn, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            fn()
