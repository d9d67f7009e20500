"""The BC-Transformer action head: an encoder-decoder transformer regressing the action chunk.

Paper, "Action Generation": *"Both action generator models, MDT and BC-Transformer, use one
observation to generate 10 future actions."* The supplementary "RoboCasa - Behaviour
Cloning Results" compares this head against the diffusion head on the same observations.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sir_pyg import constants as c
from sir_pyg.nn._validation import check_finite, check_shape
from sir_pyg.policies.base import ActionHead

__all__ = ["BCTransformerHead", "gmm_nll", "masked_mean"]

OUTPUTS = ("deterministic", "gmm")
CRITERIA = ("mse", "l1")


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values [B, T]`` over the steps where ``mask [B, T]`` is ``True``.

    Padded steps contribute nothing, not even through a ``NaN``/``inf`` value (they are
    selected away, not multiplied by 0). A batch without any valid step gives 0.
    """
    picked = torch.where(mask, values, torch.zeros_like(values))
    return picked.sum() / mask.sum().clamp(min=1)


def gmm_nll(logits: Tensor, means: Tensor, stds: Tensor, target: Tensor) -> Tensor:
    r"""Negative log-likelihood of ``target`` under diagonal Gaussian mixtures.

    .. math::
        -\log p(\mathbf{a}) = -\log \sum_{k=1}^{K} \pi_k
            \prod_{d=1}^{D} \mathcal{N}(a_d \mid \mu_{k,d}, \sigma_{k,d}^2),
        \qquad \boldsymbol{\pi} = \mathrm{softmax}(\text{logits})

    computed with ``logsumexp`` for stability.

    Args:
        logits: ``[..., K]`` unnormalised mixture weights.
        means: ``[..., K, D]`` component means.
        stds: ``[..., K, D]`` positive component standard deviations.
        target: ``[..., D]`` the values to score.

    Returns:
        ``[...]`` the NLL of each target (summed over ``D``).
    """
    diff = (target.unsqueeze(-2) - means) / stds
    log_normal = -0.5 * diff.square() - stds.log() - 0.5 * math.log(2 * math.pi)
    log_comp = log_normal.sum(dim=-1)  # [..., K]
    return -torch.logsumexp(F.log_softmax(logits, dim=-1) + log_comp, dim=-1)


class BCTransformerHead(ActionHead):
    r"""A BC-Transformer over condition tokens: a transformer encoder over the condition
    tokens and a decoder over :obj:`chunk` learned action queries that cross-attend to the
    encoder output, read out per step:

    .. math::
        \mathbf{M} &= \mathrm{Enc}\big(\mathbf{W}_c\,\mathbf{c}_{1:S} + \mathbf{p}_{1:S}\big)

        \mathbf{h}_{1:T} &= \mathrm{Dec}\big(\mathbf{q}_{1:T}, \mathbf{M}\big)

        \hat{\mathbf{a}}_t &= \mathbf{W}_o\,\mathbf{h}_t + \mathbf{b}_o

    with learned token positions :math:`\mathbf{p}` (the condition tokens are ordered: goal,
    views or patches, proprioception) and learned queries :math:`\mathbf{q}`; the decoder's
    self-attention over the queries is non-causal. All layers are pre-norm
    (``norm_first=True``), with a final LayerNorm after each stack.

    Two outputs:

    - ``"gmm"`` (default): per step a mixture of :obj:`num_modes` diagonal Gaussians
      :math:`(\boldsymbol{\pi}_t, \boldsymbol{\mu}_{t,k}, \boldsymbol{\sigma}_{t,k})`,
      :math:`\sigma = \mathrm{softplus}(\cdot) + \sigma_{min}`, trained with the masked mean
      of the per-step NLL (:func:`gmm_nll`, summed over action dimensions);
      :meth:`sample` returns the mean of the most likely mode, or draws a mode and a
      Gaussian sample when a ``generator`` is given.
    - ``"deterministic"``: :math:`\hat{\mathbf{a}}_t` regressed with the masked mean
      of the squared (``criterion="mse"``) or absolute (``"l1"``) error over valid steps
      and action dimensions; :meth:`sample` is the prediction.

    Why ``"gmm"`` is the default: the paper's BC-Transformer runs on RoboCasa, whose
    BC-Transformer baseline (robomimic's) uses a 5-mode GMM output, and the paper's
    supplementary BC results show that head matching the diffusion head on images (14.48 %
    vs 14.81 % average success) — a unimodal regressor averages the modes of human
    demonstrations, which a mixture does not. ``"deterministic"`` is the simpler choice for
    unimodal data such as the embedded suite's scripted experts.

    Args:
        cond_channels (int): Width :math:`D` of the condition tokens.
        action_dim (int): Action dimension :math:`D_a`.
        chunk (int, optional): Predicted steps :math:`T`. (default: :obj:`10`)
        width (int, optional): Transformer width. (default: :obj:`256`)
        encoder_layers (int, optional): Encoder depth. (default: :obj:`2`)
        decoder_layers (int, optional): Decoder depth. (default: :obj:`2`)
        heads (int, optional): Attention heads (must divide :obj:`width`). (default: :obj:`4`)
        dropout (float, optional): Dropout in the transformer layers. (default: :obj:`0.0`)
        output (str, optional): ``"gmm"`` or ``"deterministic"``. (default: :obj:`"gmm"`)
        num_modes (int, optional): Mixture components of the GMM output. (default: :obj:`5`)
        criterion (str, optional): Deterministic loss, ``"mse"`` or ``"l1"``.
            (default: :obj:`"mse"`)
        min_std (float, optional): Lower bound of the GMM standard deviations.
            (default: :obj:`1e-4`)
        max_cond_tokens (int, optional): Most condition tokens :math:`S` (size of the
            learned position table). (default: :obj:`64`)

    Shapes:
        - **cond:** :math:`(B, S, D)` condition tokens
        - **actions / mask:** :math:`(B, T, D_a)` normalised actions, :math:`(B, T)` bool
          (``False`` = padding after the episode's end)
        - **loss:** scalar; **sample / predict:** :math:`(B, T, D_a)`
    """

    def __init__(
        self,
        cond_channels: int,
        action_dim: int,
        chunk: int = c.ACTION_CHUNK,
        width: int = 256,
        encoder_layers: int = 2,
        decoder_layers: int = 2,
        heads: int = 4,
        dropout: float = 0.0,
        output: str = "gmm",
        num_modes: int = 5,
        criterion: str = "mse",
        min_std: float = 1e-4,
        max_cond_tokens: int = 64,
    ) -> None:
        super().__init__()
        for name, value in (
            ("cond_channels", cond_channels),
            ("action_dim", action_dim),
            ("chunk", chunk),
            ("width", width),
            ("encoder_layers", encoder_layers),
            ("decoder_layers", decoder_layers),
            ("heads", heads),
            ("num_modes", num_modes),
            ("max_cond_tokens", max_cond_tokens),
        ):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"`{name}` must be a positive int, got {value!r}")
        if width % heads:
            raise ValueError(f"`heads` ({heads}) must divide `width` ({width})")
        if output not in OUTPUTS:
            raise ValueError(f"`output` must be one of {OUTPUTS}, got {output!r}")
        if criterion not in CRITERIA:
            raise ValueError(f"`criterion` must be one of {CRITERIA}, got {criterion!r}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"`dropout` must be in [0, 1), got {dropout}")
        if not min_std > 0:
            raise ValueError(f"`min_std` must be > 0, got {min_std}")
        self.cond_channels = cond_channels
        self.action_dim = action_dim
        self.chunk = chunk
        self.width = width
        self.heads = heads
        self.output = output
        self.num_modes = num_modes
        self.criterion = criterion
        self.min_std = float(min_std)
        self.max_cond_tokens = max_cond_tokens

        self.cond_proj = nn.Linear(cond_channels, width)
        self.cond_pos = nn.Parameter(torch.zeros(max_cond_tokens, width))
        self.queries = nn.Parameter(torch.zeros(chunk, width))
        nn.init.normal_(self.cond_pos, std=0.02)
        nn.init.normal_(self.queries, std=0.02)

        def enc_layer() -> nn.TransformerEncoderLayer:
            return nn.TransformerEncoderLayer(
                width,
                heads,
                4 * width,
                dropout,
                activation="gelu",
                batch_first=True,
                norm_first=True,
            )

        def dec_layer() -> nn.TransformerDecoderLayer:
            return nn.TransformerDecoderLayer(
                width,
                heads,
                4 * width,
                dropout,
                activation="gelu",
                batch_first=True,
                norm_first=True,
            )

        self.encoder = nn.TransformerEncoder(
            enc_layer(), encoder_layers, norm=nn.LayerNorm(width), enable_nested_tensor=False
        )
        self.decoder = nn.TransformerDecoder(dec_layer(), decoder_layers, norm=nn.LayerNorm(width))
        out = action_dim if output == "deterministic" else num_modes * (1 + 2 * action_dim)
        self.readout = nn.Linear(width, out)
        self.encoder_layers = encoder_layers
        self.decoder_layers = decoder_layers
        self.dropout = dropout

    # --- network ------------------------------------------------------------------------
    def _check_cond(self, cond: Tensor) -> None:
        check_shape("cond", cond, (None, None, self.cond_channels))
        if cond.size(1) == 0 or cond.size(1) > self.max_cond_tokens:
            raise ValueError(
                f"`cond` must have 1 to max_cond_tokens={self.max_cond_tokens} tokens, "
                f"got {cond.size(1)}"
            )
        check_finite("cond", cond)

    def features(self, cond: Tensor) -> Tensor:
        """Decoder output ``[B, T, width]`` for condition tokens ``[B, S, D]``."""
        self._check_cond(cond)
        b, s, _ = cond.shape
        memory = self.encoder(self.cond_proj(cond) + self.cond_pos[:s])
        queries = self.queries.unsqueeze(0).expand(b, -1, -1)
        return self.decoder(queries, memory)

    def forward(self, cond: Tensor) -> Tensor | tuple[Tensor, Tensor, Tensor]:
        """Deterministic: the actions ``[B, T, Da]``; gmm: ``(logits [B, T, K],
        means [B, T, K, Da], stds [B, T, K, Da])``."""
        raw = self.readout(self.features(cond))
        if self.output == "deterministic":
            return raw
        b, t, _ = raw.shape
        k, d = self.num_modes, self.action_dim
        logits = raw[..., :k]
        means = raw[..., k : k + k * d].reshape(b, t, k, d)
        stds = F.softplus(raw[..., k + k * d :].reshape(b, t, k, d)) + self.min_std
        return logits, means, stds

    # --- ActionHead ---------------------------------------------------------------------
    def _check_targets(self, cond: Tensor, actions: Tensor, mask: Tensor) -> None:
        b = cond.size(0) if cond.dim() == 3 else None
        check_shape("actions", actions, (b, self.chunk, self.action_dim))
        check_shape("mask", mask, (b, self.chunk))
        if mask.dtype != torch.bool:
            raise ValueError(f"`mask` must be a bool tensor, got {mask.dtype}")

    def loss(self, cond: Tensor, actions: Tensor, mask: Tensor) -> Tensor:
        """Masked action loss (see the class docstring); padded steps (``mask == False``)
        do not affect the value or its gradient."""
        self._check_targets(cond, actions, mask)
        # Padded targets are replaced before they meet the network's output, so even NaN
        # padding leaves the loss and its gradients untouched.
        safe = torch.where(mask.unsqueeze(-1), actions, torch.zeros_like(actions))
        out = self(cond)
        if isinstance(out, Tensor):
            err = (out - safe).square() if self.criterion == "mse" else (out - safe).abs()
            return masked_mean(err.mean(dim=-1), mask)
        logits, means, stds = out
        return masked_mean(gmm_nll(logits, means, stds, safe), mask)

    @torch.no_grad()
    def sample(self, cond: Tensor, generator: Any | None = None) -> Tensor:
        """Normalised actions ``[B, T, Da]``.

        Deterministic output: the prediction (``generator`` is ignored). GMM output: the
        mean of each step's most likely mode (the largest mixture weight); with a
        ``torch.Generator``, a mode drawn from the mixture weights and a Gaussian sample of
        it (reproducible per generator state).
        """
        return self.sample_with_grad(cond, generator)

    def sample_with_grad(self, cond: Tensor, generator: Any | None = None) -> Tensor:
        """:meth:`sample` with autograd (the same draws from the same ``generator``
        state): gradients reach ``cond`` through the chosen modes' means and stds."""
        out = self(cond)
        if isinstance(out, Tensor):
            return out
        logits, means, stds = out
        if generator is None:
            mode = logits.argmax(dim=-1)
        else:
            if not isinstance(generator, torch.Generator):
                raise TypeError(
                    f"`generator` must be a torch.Generator or None, got {type(generator)}"
                )
            probs = logits.softmax(dim=-1).flatten(0, 1)
            mode = torch.multinomial(probs, 1, generator=generator).view(logits.shape[:2])
        idx = mode[..., None, None].expand(-1, -1, 1, self.action_dim)
        mean = means.gather(2, idx).squeeze(2)
        if generator is None:
            return mean
        std = stds.gather(2, idx).squeeze(2)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + std * noise

    def __repr__(self) -> str:
        extra = f", num_modes={self.num_modes}" if self.output == "gmm" else ""
        crit = f", criterion={self.criterion!r}" if self.output == "deterministic" else ""
        return (
            f"{self.__class__.__name__}({self.cond_channels}, {self.action_dim}, "
            f"chunk={self.chunk}, width={self.width}, encoder_layers={self.encoder_layers}, "
            f"decoder_layers={self.decoder_layers}, heads={self.heads}, "
            f"output={self.output!r}{extra}{crit})"
        )
