"""The batched, masked Chamfer distance :func:`sir_pyg.encoders.chamfer_distance`."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from sir_pyg.encoders import chamfer_distance


def brute_force(a: Tensor, b: Tensor) -> float:
    """Loop reference for one pair of unpadded sets, in float64."""
    a, b = a.double(), b.double()
    ab = sum(min(float(((p - q) ** 2).sum()) for q in b) for p in a) / len(a)
    ba = sum(min(float(((p - q) ** 2).sum()) for p in a) for q in b) / len(b)
    return ab + ba


def sets(batch: int, p: int, q: int, seed: int = 0) -> tuple[Tensor, Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(batch, p, 3, generator=gen), torch.randn(batch, q, 3, generator=gen)


def test_matches_brute_force_loop() -> None:
    a, b = sets(3, 9, 14)
    got = chamfer_distance(a, b)
    assert got.shape == (3,)
    assert got.dtype == torch.float32
    want = torch.tensor([brute_force(a[i], b[i]) for i in range(3)], dtype=torch.float32)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_large_sets_are_exact_too() -> None:
    # Past 25 points torch.cdist would switch to a matrix-product formula by default.
    a, b = sets(2, 40, 33, seed=1)
    want = torch.tensor([brute_force(a[i], b[i]) for i in range(2)], dtype=torch.float32)
    torch.testing.assert_close(chamfer_distance(a, b), want, rtol=1e-5, atol=1e-6)


def test_zero_for_identical_sets_and_permutations() -> None:
    a, _ = sets(2, 64, 1)
    assert torch.equal(chamfer_distance(a, a.clone()), torch.zeros(2))
    perm = torch.randperm(64, generator=torch.Generator().manual_seed(2))
    assert torch.equal(chamfer_distance(a, a[:, perm]), torch.zeros(2))


def test_symmetric_and_positive() -> None:
    a, b = sets(4, 7, 11, seed=3)
    torch.testing.assert_close(chamfer_distance(a, b), chamfer_distance(b, a))
    assert bool((chamfer_distance(a, b) > 0).all())


def test_masks_equal_the_unpadded_sets() -> None:
    a, b = sets(3, 10, 12, seed=4)
    a_len, b_len = [10, 4, 1], [5, 12, 2]
    a_mask = torch.arange(10)[None] < torch.tensor(a_len)[:, None]
    b_mask = torch.arange(12)[None] < torch.tensor(b_len)[:, None]
    # Padding may hold anything, even NaN.
    a_pad = a.masked_fill(~a_mask[..., None], float("nan"))
    b_pad = b.masked_fill(~b_mask[..., None], 1e6)
    got = chamfer_distance(a_pad, b_pad, a_mask, b_mask)
    for i in range(3):
        want = chamfer_distance(a[i : i + 1, : a_len[i]], b[i : i + 1, : b_len[i]])
        torch.testing.assert_close(got[i : i + 1], want)
    # One-sided masks.
    got_b = chamfer_distance(a, b_pad, b_mask=b_mask)
    for i in range(3):
        want = chamfer_distance(a[i : i + 1], b[i : i + 1, : b_len[i]])
        torch.testing.assert_close(got_b[i : i + 1], want)


def test_gradients_finite_and_zero_on_padding() -> None:
    a, b = sets(2, 8, 6, seed=5)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[0, 3:] = False
    b = b.masked_fill(~mask[..., None], float("nan")).requires_grad_(True)
    a = a.requires_grad_(True)
    chamfer_distance(a, b, b_mask=mask).sum().backward()
    assert a.grad is not None and b.grad is not None
    assert bool(torch.isfinite(a.grad).all()) and bool(torch.isfinite(b.grad).all())
    assert bool((b.grad[0, 3:] == 0).all())
    assert float(a.grad.abs().sum()) > 0
    # Identical sets: zero distance, finite (zero) gradient.
    c = a.detach().clone().requires_grad_(True)
    chamfer_distance(c, a.detach()).sum().backward()
    assert c.grad is not None and bool(torch.isfinite(c.grad).all())


def test_float64_and_other_dims() -> None:
    a, b = sets(2, 5, 6, seed=6)
    a2, b2 = a[..., :2].double(), b[..., :2].double()
    got = chamfer_distance(a2, b2)
    assert got.dtype == torch.float64
    assert abs(float(got[0]) - brute_force(a2[0], b2[0])) < 1e-12


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"a": torch.zeros(2, 5), "b": torch.zeros(2, 5, 3)}, "`a` must have shape"),
        ({"a": torch.zeros(2, 5, 3), "b": torch.zeros(3, 5, 3)}, "`b` must have shape"),
        ({"a": torch.zeros(2, 5, 3), "b": torch.zeros(2, 5, 2)}, "`b` must have shape"),
        ({"a": torch.zeros(2, 0, 3), "b": torch.zeros(2, 5, 3)}, "must not be empty"),
        ({"a": torch.zeros(2, 5, 3, dtype=torch.long), "b": torch.zeros(2, 5, 3)}, "floating"),
        (
            {"a": torch.zeros(2, 5, 3), "b": torch.zeros(2, 5, 3), "a_mask": torch.ones(2, 5)},
            "`a_mask` must be a bool",
        ),
        (
            {
                "a": torch.zeros(2, 5, 3),
                "b": torch.zeros(2, 5, 3),
                "b_mask": torch.tensor([[True] * 5, [False] * 5]),
            },
            "leaves point set 1 empty",
        ),
        (
            {"a": torch.full((1, 2, 3), float("nan")), "b": torch.zeros(1, 5, 3)},
            "non-finite",
        ),
    ],
)
def test_invalid_inputs_raise(kwargs: dict[str, Tensor], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        chamfer_distance(**kwargs)
