"""DiffusionHead: EDM preconditioning, noise schedules, masking, sampling, learning."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from sir_pyg.policies import DiffusionHead
from sir_pyg.policies.diffusion_head import exponential_sigmas, log_logistic_sigmas


@pytest.fixture(autouse=True)
def one_thread() -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def head(**kw: object) -> DiffusionHead:
    torch.manual_seed(0)
    args = {"width": 32, "encoder_layers": 1, "decoder_layers": 2, "heads": 2, **kw}
    return DiffusionHead(16, 3, chunk=5, **args)  # type: ignore[arg-type]


def test_log_logistic_sigmas_are_truncated_and_centred_on_sigma_data() -> None:
    g = torch.Generator().manual_seed(0)
    s = log_logistic_sigmas(20000, math.log(0.5), 0.5, 0.001, 80.0, generator=g)
    assert s.min() >= 0.001 and s.max() <= 80.0
    assert abs(s.log().median().item() - math.log(0.5)) < 0.05
    narrow = log_logistic_sigmas(2000, math.log(0.5), 0.5, 0.4, 0.6, generator=g)
    assert narrow.min() >= 0.4 and narrow.max() <= 0.6


def test_exponential_sigmas() -> None:
    s = exponential_sigmas(10, 80.0, 0.001)
    assert s.shape == (11,) and s[-1] == 0
    torch.testing.assert_close(s[0], torch.tensor(80.0))
    torch.testing.assert_close(s[9], torch.tensor(0.001))
    ratios = s[1:10] / s[:9]
    torch.testing.assert_close(ratios, ratios[:1].expand(9))  # log-spaced


def test_preconditioning_limits() -> None:
    """D(a; sigma) -> a as sigma -> 0 (c_skip -> 1, c_out -> 0), and the network input is
    scaled to unit variance for data of std sigma_data."""
    h = head().eval()
    memory = h.encode(torch.randn(4, 2, 16))
    a = torch.randn(4, 5, 3)
    d = h.denoise(a, torch.full((4,), 1e-6), memory)
    torch.testing.assert_close(d, a, atol=1e-4, rtol=1e-4)
    seen: list[torch.Tensor] = []
    h.network = lambda a_in, c_noise, mem, kv=None, mods=None: (  # type: ignore[method-assign]
        seen.append(a_in),
        torch.zeros_like(a_in),
    )[1]
    sigma = torch.full((4,), 3.0)
    big = torch.randn(4000, 5, 3) * math.sqrt(0.5**2 + 9.0)
    h.denoise(big, sigma.repeat(1000), memory.repeat(1000, 1, 1))
    assert abs(seen[0].std().item() - 1.0) < 0.05


def test_padded_steps_do_not_change_the_loss() -> None:
    h = head()
    cond = torch.randn(3, 2, 16)
    actions = torch.randn(3, 5, 3)
    mask = torch.ones(3, 5, dtype=torch.bool)
    mask[:, 3:] = False
    other = actions.clone()
    other[:, 3:] = 100.0
    torch.manual_seed(1)
    a = h.loss(cond, actions, mask)
    torch.manual_seed(1)
    b = h.loss(cond, other, mask)
    torch.testing.assert_close(a, b)


def test_sampling_is_seeded_and_shaped() -> None:
    h = head().eval()
    cond = torch.randn(2, 3, 16)
    a = h.sample(cond, generator=torch.Generator().manual_seed(5))
    b = h.sample(cond, generator=torch.Generator().manual_seed(5))
    c = h.sample(cond, generator=torch.Generator().manual_seed(6))
    assert a.shape == (2, 5, 3) and torch.isfinite(a).all()
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_learns_a_condition_dependent_chunk() -> None:
    """Two conditions, two target chunks: after training, sampling from each condition
    lands near its own target (the head uses the condition)."""
    h = head(sampling_steps=10)
    cond = torch.randn(2, 2, 16)
    target = torch.stack([torch.full((5, 3), 0.6), torch.full((5, 3), -0.6)])
    opt = torch.optim.AdamW(h.parameters(), lr=3e-3)
    mask = torch.ones(64, 5, dtype=torch.bool)
    idx = torch.arange(64) % 2
    for _ in range(300):
        loss = h.loss(cond[idx], target[idx], mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    h.eval()
    out = h.sample(cond, generator=torch.Generator().manual_seed(0))
    err = (out - target).abs().mean(dim=(1, 2))
    assert (err < 0.15).all(), err


def test_errors() -> None:
    h = head()
    with pytest.raises(ValueError, match=r"\[B, S, 16\]"):
        h.sample(torch.randn(2, 16))
    with pytest.raises(ValueError, match=r"actions must be \[B, 5, 3\]"):
        h.loss(torch.randn(2, 2, 16), torch.randn(2, 4, 3), torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="divisible"):
        DiffusionHead(16, 3, width=30, heads=4)
    with pytest.raises(ValueError, match="sigma_min < sigma_max"):
        DiffusionHead(16, 3, sigma_min=1.0, sigma_max=0.5)
    assert "DiffusionHead(cond=16" in repr(h)


def test_attention_equals_torch_multihead_attention_and_shares_its_state_dict() -> None:
    from torch import nn

    from sir_pyg.policies.diffusion_head import _Attention

    torch.manual_seed(0)
    ref = nn.MultiheadAttention(16, 4, batch_first=True).eval()
    ours = _Attention(16, 4, 0.0).eval()
    assert set(ours.state_dict()) == set(ref.state_dict())
    ours.load_state_dict(ref.state_dict())
    x, memory = torch.randn(3, 10, 16), torch.randn(3, 5, 16)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), ref(x, x, x, need_weights=False)[0])
        cross = ours(x, ours.project_kv(memory))
        torch.testing.assert_close(cross, ref(x, memory, memory, need_weights=False)[0])


def test_sampling_with_cached_memory_projections_equals_recomputing_them() -> None:
    torch.manual_seed(0)
    head = DiffusionHead(8, 3, chunk=4, width=16, encoder_layers=1, decoder_layers=2).eval()
    cond = torch.randn(2, 3, 8)
    memory = head.encode(cond)
    a, sigma = torch.randn(2, 4, 3), torch.tensor([0.7, 3.0])
    with torch.no_grad():
        torch.testing.assert_close(
            head.denoise(a, sigma, memory, head.memory_kv(memory)), head.denoise(a, sigma, memory)
        )


def test_sampler_equals_the_euler_steps_written_out() -> None:
    # Reference: the sampler's ODE steps with the plain denoiser (which computes its own
    # noise embedding and cross-attention projections); sample() precomputes both.
    torch.manual_seed(0)
    h = DiffusionHead(8, 3, chunk=4, width=16, encoder_layers=1, decoder_layers=2).eval()
    for p in h.parameters():  # AdaLN-Zero starts at zero: make the modulations matter
        p.data.normal_(0, 0.2)
    cond = torch.randn(3, 2, 8)
    got = h.sample(cond, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        memory = h.encode(cond)
        sigmas = exponential_sigmas(h.sampling_steps, h.sigma_max, h.sigma_min)
        a = torch.randn(3, 4, 3, generator=torch.Generator().manual_seed(5)) * sigmas[0]
        for i in range(h.sampling_steps):
            s, s_next = sigmas[i], sigmas[i + 1]
            d = h.denoise(a, s.expand(3), memory)
            a = d if s_next == 0 else a + (s_next - s) * (a - d) / s
    torch.testing.assert_close(got, a, atol=1e-5, rtol=1e-5)
    assert got.abs().max() > 0.1  # not a trivial zero output
    # modulations are per noise level: one row per sample, in order
    c_noise = torch.tensor([0.3, -1.0])
    batched = h.modulations(c_noise)
    for j in range(2):
        for m, single in zip(batched, h.modulations(c_noise[j : j + 1])):
            torch.testing.assert_close(m[j : j + 1], single)


def _failing_backend(gm, example_inputs):  # type: ignore[no-untyped-def]
    raise RuntimeError("no compiler on this machine")


def test_compiled_sampler_falls_back_to_eager_with_a_warning() -> None:
    h = head().eval()
    cond = torch.randn(2, 3, 16)
    want = h.sample(cond, generator=torch.Generator().manual_seed(0))
    assert not h.compiled
    assert h.compile_sampler(backend=_failing_backend) is h and h.compiled
    assert "_compiled_sampler" not in h.state_dict()  # not part of the model
    with pytest.warns(RuntimeWarning, match="compiled sampler failed.*sampling eagerly"):
        got = h.sample(cond, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, want)
    assert not h.compiled  # given up once, no warning on every call
    torch.testing.assert_close(h.sample(cond, generator=torch.Generator().manual_seed(0)), want)


def _eager_without_cpp_wrapper(gm, example_inputs, options=None):  # type: ignore[no-untyped-def]
    """A backend that runs the graph eagerly but cannot build a C++ wrapper."""
    if (options or {}).get("cpp_wrapper"):
        raise RuntimeError("cannot build the C++ wrapper here")
    return gm.forward


def test_compiled_sampler_falls_back_to_compiling_without_the_cpp_wrapper() -> None:
    h = head().eval()
    cond = torch.randn(2, 3, 16)
    want = h.sample(cond, generator=torch.Generator().manual_seed(0))
    h.compile_sampler(cpp_wrapper=True, backend=_eager_without_cpp_wrapper)
    with pytest.warns(RuntimeWarning, match="failed.*compiling it without the C\\+\\+ wrapper"):
        got = h.sample(cond, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, want)
    assert h.compiled  # compiled with the plain settings, not eager
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # settled: no further warning
        torch.testing.assert_close(h.sample(cond, generator=torch.Generator().manual_seed(0)), want)
    # Both settings failing: two warnings, then eager for good.
    h.compile_sampler(cpp_wrapper=True, backend=_failing_backend)
    with pytest.warns(RuntimeWarning) as record:
        got = h.sample(cond, generator=torch.Generator().manual_seed(0))
    assert [str(w.message).split("; ")[-1] for w in record] == [
        "compiling it without the C++ wrapper",
        "sampling eagerly",
    ]
    torch.testing.assert_close(got, want)
    assert not h.compiled


def test_compiled_sampler_uses_the_cpp_wrapper_by_default_on_cpu(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[dict[str, object]] = []

    def record(fn: object, **kwargs: object) -> object:
        calls.append(kwargs)
        return fn

    monkeypatch.setattr(torch, "compile", record)
    h = head().eval()
    h.compile_sampler()
    assert calls[-1] == {"dynamic": False, "fullgraph": True, "options": {"cpp_wrapper": True}}
    h.compile_sampler(mode="max-autotune")  # other settings given: taken as they are
    assert calls[-1] == {"dynamic": False, "fullgraph": True, "mode": "max-autotune"}
    h.compile_sampler(cpp_wrapper=False)
    assert calls[-1] == {"dynamic": False, "fullgraph": True}
    h.compile_sampler(options={"freezing": True})  # Inductor options: the wrapper added
    assert calls[-1]["options"] == {"freezing": True, "cpp_wrapper": True}
    h.compile_sampler(backend="eager")
    assert calls[-1] == {"dynamic": False, "fullgraph": True, "backend": "eager"}


@pytest.mark.slow
def test_compiled_sampler_equals_eager() -> None:
    h = head(decoder_layers=1).eval()
    for p in h.parameters():
        p.data.normal_(0, 0.2)
    cond = torch.randn(2, 3, 16)
    want = h.sample(cond, generator=torch.Generator().manual_seed(0))
    h.compile_sampler()  # with Inductor's C++ wrapper on this CPU
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fallback taken
        got = h.sample(cond, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert h.__dict__["_compiled_sampler"].settings["options"] == {"cpp_wrapper": True}
    # the weights are inputs of the compiled graph, not constants: new weights are used
    with torch.no_grad():
        h.action_out.bias.add_(1.0)
        noise = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(0))
        eager = h._integrate(cond, noise)
    changed = h.sample(cond, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(changed, eager, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(changed, want)
    # training-mode calls stay eager (and differentiable)
    h.train()
    assert h.loss(cond, torch.randn(2, 5, 3), torch.ones(2, 5, dtype=torch.bool)).requires_grad
