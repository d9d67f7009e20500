"""Tests for :class:`sir_pyg.policies.bc_transformer_head.BCTransformerHead`."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from sir_pyg.policies.base import ActionHead
from sir_pyg.policies.bc_transformer_head import BCTransformerHead, gmm_nll, masked_mean

B, S, D, T, DA = 4, 3, 8, 4, 3


@pytest.fixture(autouse=True)
def one_thread():
    # Tiny models are far faster on one thread than on two contended ones.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny(output: str = "deterministic", **kw) -> BCTransformerHead:
    torch.manual_seed(0)
    args = dict(chunk=T, width=16, heads=2, encoder_layers=1, decoder_layers=1, output=output)
    args.update(kw)
    return BCTransformerHead(D, DA, **args)


def data(seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    cond = torch.randn(B, S, D, generator=g)
    actions = torch.randn(B, T, DA, generator=g)
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1, 2:] = False
    mask[3, 1:] = False
    return cond, actions, mask


@pytest.mark.parametrize("output", ["deterministic", "gmm"])
def test_shapes_and_interface(output):
    head = tiny(output, num_modes=3)
    assert isinstance(head, ActionHead)
    assert (head.cond_channels, head.action_dim, head.chunk) == (D, DA, T)
    cond, actions, mask = data()
    assert head.sample(cond).shape == (B, T, DA)
    loss = head.loss(cond, actions, mask)
    assert loss.dim() == 0 and torch.isfinite(loss)
    if output == "gmm":
        logits, means, stds = head(cond)
        assert logits.shape == (B, T, 3) and means.shape == stds.shape == (B, T, 3, DA)
        assert bool((stds > 0).all())
    # any number of condition tokens up to max_cond_tokens
    assert head.sample(torch.randn(2, 7, D)).shape == (2, T, DA)


def test_default_output_is_gmm_with_five_modes():
    head = BCTransformerHead(D, DA)
    assert head.output == "gmm" and head.num_modes == 5 and head.chunk == 10
    r = repr(head)
    assert "BCTransformerHead(8, 3" in r and "output='gmm'" in r and "num_modes=5" in r
    # all transformer layers are pre-norm
    layers = list(head.encoder.layers) + list(head.decoder.layers)
    assert layers and all(layer.norm_first for layer in layers)


def overfit(head: BCTransformerHead, steps: int, lr: float = 3e-3):
    cond, actions, mask = data()
    mask = torch.ones_like(mask)
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    first = head.loss(cond, actions, mask).item()
    first_err = (head.sample(cond) - actions).square().mean().item()
    for _ in range(steps):
        opt.zero_grad()
        loss = head.loss(cond, actions, mask)
        loss.backward()
        opt.step()
    err = (head.sample(cond) - actions).square().mean().item()
    return first, loss.item(), first_err, err


@pytest.mark.parametrize("criterion", ["mse", "l1"])
def test_deterministic_head_overfits_a_tiny_dataset(criterion):
    first, last, first_err, err = overfit(tiny(criterion=criterion), 200)
    assert last < first / 10
    assert err < first_err / 10


def test_gmm_head_overfits_a_tiny_dataset():
    first, last, first_err, err = overfit(tiny("gmm", num_modes=3), 300, lr=1e-3)
    # The NLL is unbounded below (a ratio means nothing): it must fall by many nats, and the
    # most likely mode's mean must approach the targets. A mixture fits slower than the
    # regressor (it first shrinks the spread where it already fits), hence the looser bound.
    assert last < first - 6.0
    assert err < first_err / 4


@pytest.mark.parametrize("output", ["deterministic", "gmm"])
def test_padded_steps_do_not_change_loss_or_gradients(output):
    head = tiny(output)
    cond, actions, mask = data()
    other = actions.clone()
    other[~mask] = torch.randn(int((~mask).sum()), DA) * 100
    nan = actions.clone()
    nan[~mask] = float("nan")
    grads = []
    for target in (actions, other, nan):
        head.zero_grad()
        loss = head.loss(cond, target, mask)
        loss.backward()
        grads.append((loss.detach(), head.readout.weight.grad.clone()))
    for loss, grad in grads[1:]:
        assert torch.equal(loss, grads[0][0])
        assert torch.equal(grad, grads[0][1])
    # ... while a valid step does change it
    changed = actions.clone()
    changed[0, 0] += 1.0
    assert head.loss(cond, changed, mask) != grads[0][0]


def test_deterministic_loss_is_the_masked_mean_error():
    head = tiny(criterion="mse")
    cond, actions, mask = data()
    pred = head(cond)
    want = ((pred - actions) ** 2).mean(-1)[mask].mean()
    assert torch.allclose(head.loss(cond, actions, mask), want, atol=1e-6)
    head_l1 = tiny(criterion="l1")
    pred = head_l1(cond)
    want = (pred - actions).abs().mean(-1)[mask].mean()
    assert torch.allclose(head_l1.loss(cond, actions, mask), want, atol=1e-6)


def test_gmm_nll_matches_a_hand_computed_mixture():
    # two 1-d modes: weights 1/4, 3/4 (logits 0, ln 3), means 0, 2, stds 1, 0.5; target 1
    logits = torch.tensor([0.0, math.log(3.0)], dtype=torch.float64)
    means = torch.tensor([[0.0], [2.0]], dtype=torch.float64)
    stds = torch.tensor([[1.0], [0.5]], dtype=torch.float64)
    target = torch.tensor([1.0], dtype=torch.float64)
    n1 = math.exp(-0.5 * 1.0**2) / math.sqrt(2 * math.pi)
    n2 = math.exp(-0.5 * ((1.0 - 2.0) / 0.5) ** 2) / (0.5 * math.sqrt(2 * math.pi))
    want = -math.log(0.25 * n1 + 0.75 * n2)
    assert gmm_nll(logits, means, stds, target).item() == pytest.approx(want, rel=1e-12)
    # two dimensions: the components are products over dimensions
    means2 = torch.tensor([[0.0, 1.0], [2.0, -1.0]], dtype=torch.float64)
    stds2 = torch.tensor([[1.0, 2.0], [0.5, 1.0]], dtype=torch.float64)
    target2 = torch.tensor([1.0, 0.0], dtype=torch.float64)

    def normal(x, m, s):
        return math.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))

    p = 0.25 * normal(1, 0, 1) * normal(0, 1, 2) + 0.75 * normal(1, 2, 0.5) * normal(0, -1, 1)
    assert gmm_nll(logits, means2, stds2, target2).item() == pytest.approx(-math.log(p))


def test_gmm_head_loss_is_the_masked_mixture_nll():
    head = tiny("gmm", num_modes=3)
    cond, actions, mask = data()
    logits, means, stds = head(cond)
    mix = MixtureSameFamily(Categorical(logits=logits), Independent(Normal(means, stds), 1))
    want = -mix.log_prob(actions)[mask].mean()
    assert torch.allclose(head.loss(cond, actions, mask), want, atol=1e-5)


def test_sampling():
    cond, _, _ = data()
    det = tiny().eval()
    assert torch.equal(det.sample(cond), det.sample(cond))
    assert torch.equal(det.sample(cond, torch.Generator().manual_seed(3)), det.sample(cond))

    gmm = tiny("gmm", num_modes=3).eval()
    logits, means, _ = gmm(cond)
    best = logits.argmax(-1)
    want = torch.stack([torch.stack([means[b, t, best[b, t]] for t in range(T)]) for b in range(B)])
    assert torch.allclose(gmm.sample(cond), want)
    a = gmm.sample(cond, torch.Generator().manual_seed(7))
    b = gmm.sample(cond, torch.Generator().manual_seed(7))
    c = gmm.sample(cond, torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    with pytest.raises(TypeError, match="generator"):
        gmm.sample(cond, generator=7)


def test_masked_mean():
    values = torch.tensor([[1.0, 2.0, float("nan")], [4.0, float("inf"), 6.0]])
    mask = torch.tensor([[True, True, False], [True, False, True]])
    assert masked_mean(values, mask).item() == pytest.approx((1 + 2 + 4 + 6) / 4)
    assert masked_mean(values, torch.zeros_like(mask)).item() == 0.0


def test_bad_input():
    head = tiny()
    cond, actions, mask = data()
    with pytest.raises(ValueError, match=r"`cond` must have shape \[\*, \*, 8\]"):
        head.sample(torch.randn(B, S, D + 1))
    with pytest.raises(ValueError, match="max_cond_tokens=64"):
        head.sample(torch.randn(1, 65, D))
    with pytest.raises(ValueError, match=r"`actions` must have shape \[4, 4, 3\]"):
        head.loss(cond, actions[:, :3], mask)
    with pytest.raises(ValueError, match=r"`mask` must have shape"):
        head.loss(cond, actions, mask[:, :2])
    with pytest.raises(ValueError, match="`mask` must be a bool"):
        head.loss(cond, actions, mask.float())
    with pytest.raises(ValueError, match="non-finite"):
        head.sample(torch.full((1, S, D), float("nan")))
    with pytest.raises(ValueError, match="`output` must be one of"):
        BCTransformerHead(D, DA, output="diffusion")
    with pytest.raises(ValueError, match="`criterion` must be one of"):
        BCTransformerHead(D, DA, output="deterministic", criterion="huber")
    with pytest.raises(ValueError, match=r"`heads` \(3\) must divide `width` \(16\)"):
        BCTransformerHead(D, DA, width=16, heads=3)
    with pytest.raises(ValueError, match="`action_dim` must be a positive int"):
        BCTransformerHead(D, 0)
