"""MDT-style diffusion action head: EDM preconditioning, log-logistic training noise, a
10-step deterministic (DDIM-type) sampler."""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sir_pyg import constants as c
from sir_pyg.compile_fallback import CompileGaveUpError, FallbackCompiled, compile_attempts, on_cpu
from sir_pyg.policies.base import ActionHead


def log_logistic_sigmas(
    n: int,
    loc: float,
    scale: float,
    sigma_min: float,
    sigma_max: float,
    generator: torch.Generator | None = None,
    device: torch.device | None = None,
) -> Tensor:
    r"""``n`` noise levels with :math:`\ln\sigma \sim \text{Logistic}(loc, scale)` truncated
    to :math:`[\sigma_{\min}, \sigma_{\max}]` (sampled by inverting the truncated CDF)."""

    def cdf(s: float) -> float:
        return 1.0 / (1.0 + math.exp(-(math.log(s) - loc) / scale))

    lo, hi = cdf(sigma_min), cdf(sigma_max)
    u = torch.rand(n, generator=generator, device=device) * (hi - lo) + lo
    u = u.clamp(1e-7, 1 - 1e-7)
    return torch.exp(loc + scale * torch.logit(u)).clamp(sigma_min, sigma_max)


def _schedule(head: DiffusionHead) -> list[float]:
    """The sampler's noise levels as Python floats (cached per head and schedule), the
    same float32 values as :func:`exponential_sigmas`."""
    key = (head.sampling_steps, head.sigma_max, head.sigma_min)
    cached = head.__dict__.get("_schedule_cache")
    if cached is None or cached[0] != key:
        levels = exponential_sigmas(*key).tolist()
        head.__dict__["_schedule_cache"] = cached = (key, levels)
    return cached[1]


def exponential_sigmas(steps: int, sigma_max: float, sigma_min: float) -> Tensor:
    """``steps`` noise levels log-spaced from ``sigma_max`` to ``sigma_min``, then 0."""
    s = torch.exp(torch.linspace(math.log(sigma_max), math.log(sigma_min), steps))
    return torch.cat([s, s.new_zeros(1)])


class _SigmaEmbedding(nn.Module):
    """Fourier features of :math:`c_\\text{noise} = \\ln(\\sigma)/4`, then an MLP."""

    freqs: Tensor

    def __init__(self, width: int, frequencies: int = 64) -> None:
        super().__init__()
        self.register_buffer("freqs", torch.randn(frequencies) * 16.0, persistent=True)
        self.mlp = nn.Sequential(
            nn.Linear(2 * frequencies, width), nn.SiLU(), nn.Linear(width, width)
        )

    def forward(self, c_noise: Tensor) -> Tensor:
        angle = 2 * math.pi * c_noise[:, None] * self.freqs[None]
        return self.mlp(torch.cat([angle.cos(), angle.sin()], dim=-1))


class _Attention(nn.Module):
    """Multi-head attention with the parameters (and state-dict keys) of
    ``nn.MultiheadAttention(width, heads, batch_first=True)``, computed with
    :func:`~torch.nn.functional.scaled_dot_product_attention`, whose key/value projection
    of a fixed memory can be computed once (:meth:`project_kv`) and reused — the sampler
    cross-attends to the same condition memory at every step."""

    def __init__(self, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.width, self.heads, self.dropout = width, heads, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * width, width))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * width))
        self.out_proj = nn.Linear(width, width)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, t: Tensor) -> Tensor:  # [B, L, W] -> [B, heads, L, W / heads]
        return t.unflatten(-1, (self.heads, -1)).transpose(1, 2)

    def project_kv(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values ``[B, heads, S, W / heads]`` of ``memory [B, S, W]``."""
        w = self.width
        kv = F.linear(memory, self.in_proj_weight[w:], self.in_proj_bias[w:])
        k, v = kv.chunk(2, dim=-1)
        return self._heads(k), self._heads(v)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """Self-attention over ``x [B, L, W]``, or attention to the projected ``kv``."""
        w = self.width
        if kv is None:
            q, k, v = F.linear(x, self.in_proj_weight, self.in_proj_bias).chunk(3, dim=-1)
            k, v = self._heads(k), self._heads(v)
        else:
            q = F.linear(x, self.in_proj_weight[:w], self.in_proj_bias[:w])
            k, v = kv
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(self._heads(q), k, v, dropout_p=p)
        return self.out_proj(out.transpose(1, 2).flatten(-2))


class _AdaLNDecoderLayer(nn.Module):
    """Self-attention over action tokens, cross-attention to the condition, MLP; each
    pre-norm modulated (shift, scale, gate) by the noise embedding (AdaLN-Zero)."""

    def __init__(self, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False)
        self.self_attn = _Attention(width, heads, dropout)
        self.norm2 = nn.LayerNorm(width)
        self.cross_attn = _Attention(width, heads, dropout)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width), nn.GELU(), nn.Dropout(dropout), nn.Linear(4 * width, width)
        )
        ada = nn.Linear(width, 6 * width)
        nn.init.zeros_(ada.weight)
        nn.init.zeros_(ada.bias)
        self.ada = nn.Sequential(nn.SiLU(), ada)

    def forward(
        self,
        h: Tensor,
        memory_kv: tuple[Tensor, Tensor],
        emb: Tensor | None,
        modulation: Tensor | None = None,
    ) -> Tensor:
        """``memory_kv``: ``self.cross_attn.project_kv(memory)``; ``modulation``:
        ``self.ada(emb)`` when already computed (the sampler does it for all steps at once)."""
        if modulation is None:
            if emb is None:
                raise ValueError("_AdaLNDecoderLayer needs the noise embedding or its modulation")
            modulation = self.ada(emb)
        s1, g1, b1, s2, g2, b2 = modulation[:, None].chunk(6, dim=-1)
        x = self.norm1(h) * (1 + s1) + b1
        h = h + g1 * self.self_attn(x)
        h = h + self.cross_attn(self.norm2(h), memory_kv)
        x = self.norm3(h) * (1 + s2) + b2
        return h + g2 * self.mlp(x)


class DiffusionHead(ActionHead):
    r"""Diffusion action generator in the style of MDT (Reuss et al.), as used by SIR.

    A transformer encoder reads the condition tokens (goal, one token per view embedding,
    optional proprioception); a decoder over :math:`T` noisy action tokens, each layer
    modulated by the noise level (AdaLN), cross-attends to it and predicts
    :math:`F_\theta`. EDM preconditioning (Karras et al. 2022) with
    :math:`\sigma_\text{data}`:

    .. math::
        D_\theta(\mathbf{a}; \sigma) = c_\text{skip}(\sigma)\,\mathbf{a} +
        c_\text{out}(\sigma)\,F_\theta\big(c_\text{in}(\sigma)\,\mathbf{a};\,
        c_\text{noise}(\sigma)\big),

    .. math::
        c_\text{skip} = \frac{\sigma_d^2}{\sigma^2 + \sigma_d^2},\quad
        c_\text{out} = \frac{\sigma\,\sigma_d}{\sqrt{\sigma^2 + \sigma_d^2}},\quad
        c_\text{in} = \frac{1}{\sqrt{\sigma^2 + \sigma_d^2}},\quad
        c_\text{noise} = \tfrac{1}{4}\ln\sigma .

    Training draws :math:`\ln\sigma` from a logistic distribution (location
    :math:`\ln\sigma_d`, scale ``sigma_scale``) truncated to
    :math:`[\sigma_{\min}, \sigma_{\max}]` and minimises
    :math:`\lambda(\sigma)\lVert D_\theta(\mathbf{a} + \sigma\epsilon; \sigma) -
    \mathbf{a}\rVert^2` with :math:`\lambda = (\sigma^2 + \sigma_d^2)/(\sigma\sigma_d)^2`
    over the valid steps. Sampling integrates the probability-flow ODE with
    ``sampling_steps`` Euler (DDIM) steps on exponentially spaced :math:`\sigma` from
    :math:`\sigma_{\max}` to :math:`\sigma_{\min}`, then denoises to :math:`\sigma = 0`.

    Args:
        cond_channels (int): Width ``D`` of the condition tokens.
        action_dim (int): Action size ``Da``.
        chunk (int, optional): Action steps ``T`` per chunk. (default: ``10``)
        width (int, optional): Transformer width (paper: 512). (default: ``128``)
        encoder_layers (int, optional): Condition encoder layers (paper: 4). (default: ``2``)
        decoder_layers (int, optional): Action decoder layers (paper: 6). (default: ``3``)
        heads (int, optional): Attention heads. (default: ``4``)
        dropout (float, optional): Dropout. (default: ``0.0``)
        sigma_data (float, optional): :math:`\sigma_d`. (default: ``0.5``)
        sigma_min (float, optional): Smallest noise level. (default: ``0.001``)
        sigma_max (float, optional): Largest noise level. (default: ``80``)
        sigma_scale (float, optional): Scale of the log-logistic training noise.
            (default: ``0.5``)
        sampling_steps (int, optional): Sampler steps. (default: ``10``)
        max_cond_tokens (int, optional): Most condition tokens (learned positions).
            (default: ``256``)

    Shapes:
        - **cond:** :math:`(B, S, D)`; **actions:** :math:`(B, T, D_a)`; **mask:** :math:`(B, T)`
        - **sample output:** :math:`(B, T, D_a)` normalised actions
    """

    def __init__(
        self,
        cond_channels: int,
        action_dim: int,
        chunk: int = c.ACTION_CHUNK,
        width: int = 128,
        encoder_layers: int = 2,
        decoder_layers: int = 3,
        heads: int = 4,
        dropout: float = 0.0,
        sigma_data: float = 0.5,
        sigma_min: float = 0.001,
        sigma_max: float = 80.0,
        sigma_scale: float = 0.5,
        sampling_steps: int = 10,
        max_cond_tokens: int = 256,
    ) -> None:
        super().__init__()
        for name, value in (
            ("cond_channels", cond_channels),
            ("action_dim", action_dim),
            ("chunk", chunk),
            ("width", width),
            ("decoder_layers", decoder_layers),
            ("sampling_steps", sampling_steps),
        ):
            if value < 1:
                raise ValueError(f"DiffusionHead: `{name}` must be >= 1, got {value}")
        if width % heads:
            raise ValueError(f"DiffusionHead: `width` {width} is not divisible by heads {heads}")
        if not 0 < sigma_min < sigma_max:
            raise ValueError(f"need 0 < sigma_min < sigma_max, got {sigma_min}, {sigma_max}")
        self.cond_channels = cond_channels
        self.action_dim = action_dim
        self.chunk = chunk
        self.width = width
        self.sigma_data = sigma_data
        self.sigma_min = sigma_min
        self.sigma_max = sigma_max
        self.sigma_scale = sigma_scale
        self.sampling_steps = sampling_steps

        self.cond_in = nn.Linear(cond_channels, width)
        self.cond_pos = nn.Parameter(torch.zeros(1, max_cond_tokens, width))
        layer = nn.TransformerEncoderLayer(
            width, heads, 4 * width, dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.encoder = (
            nn.TransformerEncoder(layer, encoder_layers, enable_nested_tensor=False)
            if encoder_layers > 0
            else nn.Identity()
        )
        self.cond_norm = nn.LayerNorm(width)
        self.sigma_emb = _SigmaEmbedding(width)
        self.action_in = nn.Linear(action_dim, width)
        self.action_pos = nn.Parameter(torch.randn(1, chunk, width) * 0.02)
        self.decoder = nn.ModuleList(
            _AdaLNDecoderLayer(width, heads, dropout) for _ in range(decoder_layers)
        )
        self.out_norm = nn.LayerNorm(width, elementwise_affine=False)
        out_ada = nn.Linear(width, 2 * width)
        nn.init.zeros_(out_ada.weight)
        nn.init.zeros_(out_ada.bias)
        self.out_ada = nn.Sequential(nn.SiLU(), out_ada)
        self.action_out = nn.Linear(width, action_dim)

    # ------------------------------------------------------------------------------------
    def _check(self, cond: Tensor) -> None:
        if cond.dim() != 3 or cond.size(-1) != self.cond_channels:
            raise ValueError(
                f"DiffusionHead: `cond` must be [B, S, {self.cond_channels}], "
                f"got {tuple(cond.shape)}"
            )
        if cond.size(1) > self.cond_pos.size(1):
            raise ValueError(f"DiffusionHead: at most {self.cond_pos.size(1)} condition tokens")

    def encode(self, cond: Tensor) -> Tensor:
        """The condition memory ``[B, S, width]`` (computed once per sample call)."""
        self._check(cond)
        h = self.cond_in(cond) + self.cond_pos[:, : cond.size(1)]
        return self.cond_norm(self.encoder(h))

    def memory_kv(self, memory: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Each decoder layer's cross-attention keys/values of the condition memory."""
        return [layer.cross_attn.project_kv(memory) for layer in self.decoder]  # type: ignore[union-attr,operator]

    def modulations(self, c_noise: Tensor) -> list[Tensor]:
        """The noise-level modulations of every decoder layer (``[B, 6·width]`` each) and
        of the output (``[B, 2·width]``, last) for ``c_noise [B]``; they depend on the
        noise level only, so the sampler computes those of all its steps in one call."""
        emb = self.sigma_emb(c_noise)
        return [layer.ada(emb) for layer in self.decoder] + [self.out_ada(emb)]  # type: ignore[operator]

    def network(
        self,
        a_in: Tensor,
        c_noise: Tensor,
        memory: Tensor,
        memory_kv: list[tuple[Tensor, Tensor]] | None = None,
        modulations: list[Tensor] | None = None,
    ) -> Tensor:
        """:math:`F_\\theta(c_\\text{in} a; c_\\text{noise})` given the encoded condition
        (``memory_kv``: :meth:`memory_kv` of ``memory``; ``modulations``:
        :meth:`modulations` of ``c_noise``; each computed here when ``None``)."""
        mods = self.modulations(c_noise) if modulations is None else modulations
        h = self.action_in(a_in) + self.action_pos
        kvs = self.memory_kv(memory) if memory_kv is None else memory_kv
        for layer, kv, mod in zip(self.decoder, kvs, mods):
            h = layer(h, kv, None, mod)
        shift, scale = mods[-1][:, None].chunk(2, dim=-1)
        return self.action_out(self.out_norm(h) * (1 + scale) + shift)

    def denoise(
        self,
        a: Tensor,
        sigma: Tensor,
        memory: Tensor,
        memory_kv: list[tuple[Tensor, Tensor]] | None = None,
        modulations: list[Tensor] | None = None,
    ) -> Tensor:
        """The preconditioned denoiser :math:`D_\\theta(a; \\sigma)` (sigma ``[B]``;
        ``modulations``: :meth:`modulations` of :math:`c_\\text{noise}(\\sigma)`)."""
        sd2 = self.sigma_data**2
        s = sigma.view(-1, 1, 1)
        c_skip = sd2 / (s**2 + sd2)
        c_out = s * self.sigma_data / (s**2 + sd2).sqrt()
        c_in = 1 / (s**2 + sd2).sqrt()
        f = self.network(c_in * a, self._c_noise(sigma), memory, memory_kv, modulations)
        return c_skip * a + c_out * f

    @staticmethod
    def _c_noise(sigma: Tensor) -> Tensor:
        return sigma.log() / 4

    def loss(self, cond: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        if actions.shape[1:] != (self.chunk, self.action_dim):
            raise ValueError(
                f"DiffusionHead: actions must be [B, {self.chunk}, {self.action_dim}], "
                f"got {tuple(actions.shape)}"
            )
        if mask.shape != actions.shape[:2]:
            raise ValueError(f"DiffusionHead: mask {tuple(mask.shape)} must be [B, T]")
        memory = self.encode(cond)
        sigma = log_logistic_sigmas(
            actions.size(0),
            math.log(self.sigma_data),
            self.sigma_scale,
            self.sigma_min,
            self.sigma_max,
            device=actions.device,
        )
        noisy = actions + torch.randn_like(actions) * sigma.view(-1, 1, 1)
        denoised = self.denoise(noisy, sigma, memory)
        weight = (sigma**2 + self.sigma_data**2) / (sigma * self.sigma_data) ** 2
        err = F.mse_loss(denoised, actions, reduction="none").mean(-1)  # [B, T]
        m = mask.to(err.dtype)
        per_sample = (err * m).sum(1) / m.sum(1).clamp_min(1)
        return (weight * per_sample).mean()

    def _noise(self, cond: Tensor, generator: Any | None) -> Tensor:
        """The sampler's unit noise ``[B, T, Da]`` (the one draw from ``generator``)."""
        shape = (cond.size(0), self.chunk, self.action_dim)
        return torch.randn(shape, generator=generator, device=cond.device, dtype=cond.dtype)

    @torch.no_grad()
    def sample(self, cond: Tensor, generator: Any | None = None) -> Tensor:
        self._check(cond)
        noise = self._noise(cond, generator)
        compiled = self.__dict__.get("_compiled_sampler")
        if compiled is not None and not self.training:
            try:
                out: Tensor = compiled(cond, noise)
                return out
            except CompileGaveUpError:  # no working compiler here: sample eagerly from now on
                self.__dict__["_compiled_sampler"] = None
        return self._integrate(cond, noise)

    def sample_with_grad(self, cond: Tensor, generator: Any | None = None) -> Tensor:
        """:meth:`sample` with autograd: the same noise from the same ``generator`` state,
        integrated eagerly (never the compiled sampler), so gradients reach ``cond``."""
        self._check(cond)
        return self._integrate(cond, self._noise(cond, generator))

    def _integrate(self, cond: Tensor, noise: Tensor) -> Tensor:
        """The sampler from unit noise ``[B, T, Da]``: tensor code only (no data-dependent
        Python branch), so :func:`torch.compile` takes it whole."""
        memory = self.encode(cond)
        kv = self.memory_kv(memory)  # the same for every step
        b = cond.size(0)
        steps = self.sampling_steps
        sigmas = _schedule(self)
        a = noise * sigmas[0]
        # The noise levels are fixed: every step's modulations in one batched call.
        levels = torch.tensor(sigmas[:steps], device=cond.device, dtype=cond.dtype)
        c_noise = self._c_noise(levels)
        per_step = self.modulations(c_noise.repeat_interleave(b))
        for i in range(steps):
            s, s_next = sigmas[i], sigmas[i + 1]
            mods = [m[i * b : (i + 1) * b] for m in per_step]
            sigma = torch.full((b,), s, device=cond.device, dtype=cond.dtype)
            d = self.denoise(a, sigma, memory, kv, mods)
            a = d if s_next == 0 else a + ((s_next - s) / s) * (a - d)
        return a

    def compile_sampler(self, cpp_wrapper: bool | None = None, **options: Any) -> DiffusionHead:
        """Compile the sampler with :func:`torch.compile` (static shapes, whole graph) for
        inference, where a small head is bound by per-op overhead: compiling fuses the
        sampling loop's small ops, and Inductor's C++ wrapper (``cpp_wrapper``: the
        compiled graph calls its kernels from C++ instead of Python) removes most of the
        per-call overhead left, with identical outputs (``docs/benchmarks.md``, "Compiled
        agent"). The first call compiles, which runs Inductor's code generation and a C++
        compiler: slow with an empty Inductor cache, much faster when Inductor's on-disk
        cache has the graph; new batch or condition shapes compile again. Training-mode
        calls stay eager. If compiling with the wrapper fails, the sampler is compiled
        without it; if that fails too (e.g. no C++ compiler), sampling continues eagerly;
        each step warns once (``RuntimeWarning``).

        Args:
            cpp_wrapper (bool, optional): Compile with Inductor's C++ wrapper first (falling
                back to the same settings without it). ``None``: on a CPU head with the
                Inductor backend and no ``mode``
                (:func:`~sir_pyg.compile_fallback.compile_attempts`). (default: ``None``)
            **options: passed to :func:`torch.compile` (``mode``, ``backend``, ...).

        Returns:
            ``self``.
        """
        attempts = compile_attempts(
            {"dynamic": False, "fullgraph": True}, options, cpp_wrapper, on_cpu(self)
        )
        _schedule(self)  # filled before tracing: the compiled graph reads it as constants
        # Kept out of the module's attributes proper: not a submodule, not in state_dict.
        self.__dict__["_compiled_sampler"] = FallbackCompiled(
            self._integrate, attempts, type(self).__name__, "sampler", "sampling eagerly"
        )
        return self

    @property
    def compiled(self) -> bool:
        """Whether :meth:`compile_sampler` is in effect."""
        return self.__dict__.get("_compiled_sampler") is not None

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(cond={self.cond_channels}, action_dim={self.action_dim}, "
            f"chunk={self.chunk}, width={self.width}, decoder_layers={len(self.decoder)}, "
            f"sampling_steps={self.sampling_steps})"
        )
