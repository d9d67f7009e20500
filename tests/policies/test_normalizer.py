"""ActionNormalizer: round trips, the [-1, 1] range, constant dimensions, state dict."""

from __future__ import annotations

import pytest
import torch

from sir_pyg.policies import ActionNormalizer


def stats(a: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"mean": a.mean(0), "std": a.std(0), "min": a.amin(0), "max": a.amax(0)}


@pytest.mark.parametrize("mode", ["minmax", "meanstd", "identity"])
def test_round_trip(mode: str) -> None:
    a = torch.randn(50, 4) * torch.tensor([1.0, 5.0, 0.1, 2.0]) + 3
    n = ActionNormalizer(4, mode)
    n.set_stats(**stats(a))
    torch.testing.assert_close(n.unnormalize(n.normalize(a)), a, atol=1e-5, rtol=1e-5)


def test_minmax_maps_the_range_to_minus_one_one() -> None:
    a = torch.rand(100, 3) * 10 - 2
    n = ActionNormalizer(3)
    n.set_stats(**stats(a))
    z = n.normalize(a)
    torch.testing.assert_close(z.amin(0), -torch.ones(3))
    torch.testing.assert_close(z.amax(0), torch.ones(3))


def test_constant_dimension_maps_to_zero_and_back() -> None:
    a = torch.randn(20, 2)
    a[:, 1] = 0.7
    n = ActionNormalizer(2)
    n.set_stats(**stats(a))
    z = n.normalize(a)
    assert torch.isfinite(z).all() and (z[:, 1] == 0).all()
    torch.testing.assert_close(n.unnormalize(z)[:, 1], torch.full((20,), 0.7))


def test_state_dict_carries_the_statistics() -> None:
    a = torch.randn(30, 3)
    n = ActionNormalizer(3)
    n.set_stats(**stats(a))
    m = ActionNormalizer(3)
    assert not m.fitted
    m.load_state_dict(n.state_dict())
    assert m.fitted
    torch.testing.assert_close(m.normalize(a), n.normalize(a))


def test_errors() -> None:
    n = ActionNormalizer(3)
    with pytest.raises(RuntimeError, match="no statistics"):
        n.normalize(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="needs `max`"):
        n.set_stats(min=torch.zeros(3))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        n.set_stats(min=torch.zeros(4), max=torch.ones(4))
    with pytest.raises(ValueError, match="finite"):
        n.set_stats(min=torch.zeros(3), max=torch.tensor([1.0, float("nan"), 1.0]))
    n.set_stats(min=torch.zeros(3), max=torch.ones(3))
    with pytest.raises(ValueError, match="expects 3"):
        n.normalize(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="normalization must be one of"):
        ActionNormalizer(3, "zscore")
