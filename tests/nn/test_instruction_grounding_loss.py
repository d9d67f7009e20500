"""Tests for sir_pyg.nn.instruction_grounding_loss."""

from __future__ import annotations

import math

import pytest
import torch

from sir_pyg.nn.instruction_grounding_loss import (
    InstructionGroundingLoss,
    instruction_grounding_bce,
    instruction_grounding_loss,
)
from sir_pyg.nn.node_mask import topk_node_mask


def reference_loss(weight: list[float], relevant: list[bool], batch: list[int]) -> float:
    per_graph: dict[int, list[float]] = {}
    for w, r, g in zip(weight, relevant, batch):
        per_graph.setdefault(g, []).append(abs(w - float(r)))
    return sum(sum(v) / len(v) for v in per_graph.values()) / len(per_graph)


def test_matches_per_graph_loop_reference() -> None:
    gen = torch.Generator().manual_seed(0)
    for _ in range(50):
        num_graphs = int(torch.randint(1, 7, (1,), generator=gen))
        sizes = torch.randint(1, 10, (num_graphs,), generator=gen)
        batch = torch.repeat_interleave(torch.arange(num_graphs), sizes)
        weight = torch.rand(batch.numel(), generator=gen, dtype=torch.float64)
        weight[torch.rand(batch.numel(), generator=gen) < 0.4] = 0.0
        relevant = torch.rand(batch.numel(), generator=gen) < 0.3
        got = instruction_grounding_loss(weight, relevant, batch)
        expected = reference_loss(weight.tolist(), relevant.tolist(), batch.tolist())
        assert got.dim() == 0
        assert float(got) == pytest.approx(expected, rel=1e-12)


def test_extremes_and_graph_weighting() -> None:
    batch = torch.tensor([0, 0, 0, 0, 1])
    relevant = torch.tensor([True, False, True, False, True])
    perfect = relevant.float()
    assert float(instruction_grounding_loss(perfect, relevant, batch)) == 0.0
    assert float(instruction_grounding_loss(1 - perfect, relevant, batch)) == 1.0
    # Graph 0 all wrong, graph 1 (a single node) right: each graph counts 1/2.
    weight = torch.tensor([0.0, 1.0, 0.0, 1.0, 1.0])
    assert float(instruction_grounding_loss(weight, relevant, batch)) == pytest.approx(0.5)


def test_gradient_through_straight_through_weights() -> None:
    batch = torch.tensor([0, 0, 0])
    score = torch.tensor([0.9, 0.6, 0.3], requires_grad=True)
    relevant = torch.tensor([False, False, True])  # node 2 is relevant but dropped by top-1
    out = topk_node_mask(score, batch, 1)
    assert out.mask.tolist() == [True, False, False]
    loss = instruction_grounding_loss(out.weight, relevant, batch)
    (grad,) = torch.autograd.grad(loss, score)
    # Kept irrelevant node pushed down, dropped relevant node pushed up (straight-through).
    assert grad[0] > 0
    assert grad[2] < 0
    assert grad.tolist() == pytest.approx([1 / 3, 0.0, -1 / 3])  # node 1: |0 - 0| has grad 0


def test_module_and_repr() -> None:
    weight = torch.tensor([0.2, 0.7, 0.0])
    relevant = torch.tensor([False, True, True])
    batch = torch.tensor([0, 0, 1])
    module = InstructionGroundingLoss()
    assert torch.equal(
        module(weight, relevant, batch), instruction_grounding_loss(weight, relevant, batch)
    )
    assert repr(module) == "InstructionGroundingLoss(kind='l1')"


def test_errors() -> None:
    weight = torch.tensor([0.2, 0.7, 0.0])
    relevant = torch.tensor([False, True, True])
    batch = torch.tensor([0, 0, 1])
    cases = [
        (
            lambda: instruction_grounding_loss(weight, relevant.long(), batch),
            r"`relevant` must be a bool",
        ),
        (
            lambda: instruction_grounding_loss(weight, relevant[:2], batch),
            r"`relevant` must have shape \[3\]",
        ),
        (
            lambda: instruction_grounding_loss(
                torch.tensor([0.2, float("nan"), 0.0]), relevant, batch
            ),
            r"`weight` contains 1 non-finite",
        ),
        (lambda: instruction_grounding_loss(weight + 1, relevant, batch), r"`weight` must be <= 1"),
        (lambda: instruction_grounding_loss(weight - 1, relevant, batch), r"`weight` must be >= 0"),
        (
            lambda: instruction_grounding_loss(weight.long(), relevant, batch),
            r"`weight` must be a floating",
        ),
        (
            lambda: instruction_grounding_loss(weight, relevant, batch[:2]),
            r"`batch` must have shape \[3\]",
        ),
        (
            lambda: instruction_grounding_loss(
                torch.empty(0), torch.empty(0, dtype=torch.bool), torch.empty(0, dtype=torch.long)
            ),
            r"`batch` is empty",
        ),
    ]
    for fn, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            fn()


# --- the cross-entropy form ------------------------------------------------------------------


def reference_bce(score: list[float], relevant: list[bool], batch: list[int]) -> float:
    per_graph: dict[int, list[float]] = {}
    for p, r, g in zip(score, relevant, batch):
        p = min(max(p, 1e-6), 1 - 1e-6)
        per_graph.setdefault(g, []).append(-math.log(p) if r else -math.log(1 - p))
    return sum(sum(v) / len(v) for v in per_graph.values()) / len(per_graph)


def test_bce_matches_per_graph_loop_reference() -> None:
    gen = torch.Generator().manual_seed(1)
    for _ in range(50):
        num_graphs = int(torch.randint(1, 7, (1,), generator=gen))
        sizes = torch.randint(1, 10, (num_graphs,), generator=gen)
        batch = torch.repeat_interleave(torch.arange(num_graphs), sizes)
        score = torch.rand(batch.numel(), generator=gen, dtype=torch.float64)
        score[torch.rand(batch.numel(), generator=gen) < 0.2] = 0.0  # clamped, finite
        relevant = torch.rand(batch.numel(), generator=gen) < 0.3
        got = instruction_grounding_bce(score, relevant, batch)
        assert got.dim() == 0 and torch.isfinite(got)
        expected = reference_bce(score.tolist(), relevant.tolist(), batch.tolist())
        assert float(got) == pytest.approx(expected, rel=1e-9)


def test_bce_gradient_does_not_vanish_on_a_saturated_wrong_score() -> None:
    """The reason for the form: a relevant node scored ~0 (a saturated sigmoid) still gets
    a logit gradient of about -1/N from the cross-entropy; the L1 form gives ~NS/N."""
    batch = torch.zeros(4, dtype=torch.long)
    relevant = torch.tensor([True, False, False, False])
    logit = torch.tensor([-9.0, -9.0, -9.0, -9.0], requires_grad=True)
    (g_bce,) = torch.autograd.grad(
        instruction_grounding_bce(torch.sigmoid(logit), relevant, batch), logit
    )
    (g_l1,) = torch.autograd.grad(
        instruction_grounding_loss(torch.sigmoid(logit), relevant, batch), logit
    )
    assert g_bce[0] == pytest.approx(-0.25, rel=1e-3)  # (NS - 1) / 4
    assert abs(float(g_l1[0])) < 1e-4  # -NS (1 - NS) / 4
    assert g_bce[0] < 0 and g_l1[0] < 0  # both push the relevant score up


def test_module_kinds_and_bad_kind() -> None:
    score = torch.tensor([0.2, 0.7, 0.0])
    relevant = torch.tensor([False, True, True])
    batch = torch.tensor([0, 0, 1])
    bce = InstructionGroundingLoss("bce")
    assert torch.equal(
        bce(score, relevant, batch), instruction_grounding_bce(score, relevant, batch)
    )
    assert repr(bce) == "InstructionGroundingLoss(kind='bce')"
    with pytest.raises(ValueError, match=r"`kind` must be one of \('l1', 'bce'\), got 'l2'"):
        InstructionGroundingLoss("l2")
    with pytest.raises(ValueError, match=r"`score` contains 1 non-finite"):
        instruction_grounding_bce(torch.tensor([0.2, float("nan"), 0.0]), relevant, batch)
    with pytest.raises(ValueError, match=r"`relevant` must be a bool"):
        instruction_grounding_bce(score, relevant.long(), batch)
