"""The SIR node scorer: a goal-conditioned (AdaLN) Transformer decoder over scene-graph nodes.

Paper, "Scene Graph Sparsification": *"To predict these node scores, we use a two-layer
Transformer-Decoder architecture with four heads per layer. Every layer employs AdaLN, which
conditions the node embeddings on the language goal."* :class:`FiLMDecoder` returns one score
``NS(n)`` in ``(0, 1)`` per node; the node mask turns it into the node weight ``NW(n)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.utils import to_dense_batch

from sir_pyg.nn._validation import check_batch, check_finite, check_shape, tracing

__all__ = ["FiLMDecoder"]


def _check_positive_int(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"`{name}` must be a positive int, got {value!r}")


class _AdaLN(nn.Module):
    """LayerNorm without affine parameters, modulated by the goal: ``(1 + γ(g)) ⊙ LN(h) + β(g)``."""

    def __init__(self, channels: int, goal_channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels, elementwise_affine=False)
        self.modulation = nn.Linear(goal_channels, 2 * channels)

    def reset_parameters(self) -> None:
        self.modulation.reset_parameters()

    def forward(self, h: Tensor, goal: Tensor) -> Tensor:
        # h: [B, M, C], goal: [B, G]
        scale, shift = self.modulation(goal).unsqueeze(1).chunk(2, dim=-1)
        return self.norm(h) * (1.0 + scale) + shift


class _DecoderLayer(nn.Module):
    """One pre-norm decoder layer: self-attention, cross-attention to the goal, FFN."""

    def __init__(
        self,
        hidden_channels: int,
        goal_channels: int,
        heads: int,
        ff_channels: int,
        dropout: float,
    ) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        h = hidden_channels
        self.norm_self = _AdaLN(h, goal_channels)
        self.self_qkv = nn.Linear(h, 3 * h)
        self.self_out = nn.Linear(h, h)
        self.norm_cross = _AdaLN(h, goal_channels)
        self.cross_q = nn.Linear(h, h)
        self.cross_kv = nn.Linear(h, 2 * h)
        self.cross_out = nn.Linear(h, h)
        self.norm_ff = _AdaLN(h, goal_channels)
        self.ff_in = nn.Linear(h, ff_channels)
        self.ff_out = nn.Linear(ff_channels, h)

    def reset_parameters(self) -> None:
        for module in self.children():
            module.reset_parameters()  # type: ignore[operator]

    def _split(self, t: Tensor) -> Tensor:
        # [B, L, H] -> [B, heads, L, H / heads]
        b, length, c = t.shape
        return t.view(b, length, self.heads, c // self.heads).transpose(1, 2)

    def _merge(self, t: Tensor) -> Tensor:
        # [B, heads, L, d] -> [B, L, heads * d]
        b, heads, length, d = t.shape
        return t.transpose(1, 2).reshape(b, length, heads * d)

    def forward(self, h: Tensor, key_mask: Tensor, goal: Tensor, memory: Tensor) -> Tensor:
        # h: [B, M, H]; key_mask: [B, 1, 1, M] bool (True = real node); goal: [B, G];
        # memory: [B, T, H] goal tokens.
        p = self.dropout if self.training else 0.0

        # Non-causal self-attention among the real nodes of each graph.
        q, k, v = self.self_qkv(self.norm_self(h, goal)).chunk(3, dim=-1)
        a = F.scaled_dot_product_attention(
            self._split(q), self._split(k), self._split(v), attn_mask=key_mask, dropout_p=p
        )
        h = h + F.dropout(self.self_out(self._merge(a)), p, self.training)

        # Cross-attention from every node to the goal tokens (no mask: all tokens are real).
        q = self.cross_q(self.norm_cross(h, goal))
        k, v = self.cross_kv(memory).chunk(2, dim=-1)
        a = F.scaled_dot_product_attention(
            self._split(q), self._split(k), self._split(v), dropout_p=p
        )
        h = h + F.dropout(self.cross_out(self._merge(a)), p, self.training)

        # Position-wise feed-forward network.
        f = F.gelu(self.ff_in(self.norm_ff(h, goal)))
        f = self.ff_out(F.dropout(f, p, self.training))
        return h + F.dropout(f, p, self.training)


class FiLMDecoder(nn.Module):
    r"""The SIR node scorer ("FiLMDecoder") from the paper
    `"SIR: Structured Image Representations for Explainable Robot Learning"`: a
    goal-conditioned Transformer decoder that gives every scene-graph node a score
    :math:`\mathrm{NS}(n) \in (0, 1)`.

    Node features are projected to :obj:`hidden_channels`; each of the :obj:`num_layers`
    pre-norm layers then applies, with a residual connection around each,

    .. math::
        \mathbf{H} &\leftarrow \mathbf{H} + \mathrm{SelfAttn}\big(
            \mathrm{AdaLN}_1(\mathbf{H}, \mathbf{g})\big) \\
        \mathbf{H} &\leftarrow \mathbf{H} + \mathrm{CrossAttn}\big(
            \mathrm{AdaLN}_2(\mathbf{H}, \mathbf{g}), \mathbf{M}(\mathbf{g})\big) \\
        \mathbf{H} &\leftarrow \mathbf{H} + \mathrm{FFN}\big(
            \mathrm{AdaLN}_3(\mathbf{H}, \mathbf{g})\big)

    where the adaptive LayerNorm (FiLM on a LayerNorm without affine parameters) is

    .. math::
        \mathrm{AdaLN}(\mathbf{h}, \mathbf{g}) = \big(1 + \boldsymbol{\gamma}(\mathbf{g})\big)
            \odot \frac{\mathbf{h} - \mu(\mathbf{h})}{\sqrt{\sigma^2(\mathbf{h}) + \epsilon}}
            + \boldsymbol{\beta}(\mathbf{g}),
        \qquad
        \big[\boldsymbol{\gamma}(\mathbf{g}) \,\|\, \boldsymbol{\beta}(\mathbf{g})\big]
            = \mathbf{W}\mathbf{g} + \mathbf{b},

    with its own :math:`\mathbf{W}, \mathbf{b}` for every layer and sub-layer. The score is

    .. math::
        \mathrm{NS}(n) = \sigma\big(\mathbf{w}^{\top}
            \mathrm{AdaLN}_{\mathrm{out}}(\mathbf{h}_n, \mathbf{g}) + b\big).

    Self-attention is multi-head and **non-causal** over the nodes of each graph only
    (padding keys are masked), so the scores are equivariant to node order and independent of
    the other graphs in the batch. The goal memory :math:`\mathbf{M}(\mathbf{g}) \in
    \mathbb{R}^{T \times H}` is :obj:`goal_tokens` tokens made from the goal vector by one
    linear map and a LayerNorm, shared by all layers; with a single token the cross-attention
    would be constant over nodes (a softmax over one key is 1), so several tokens let each node
    read a node-dependent mix of the goal.

    There is no adaLN-Zero gate and no zero initialisation: a zero-initialised modulation makes
    the scores goal-independent at initialisation (and the authors' release disables it too).

    Args:
        in_channels (int): Size of each node feature vector :math:`F`.
        goal_channels (int): Size of the goal (language) embedding :math:`G`.
        hidden_channels (int, optional): Width :math:`H` of the decoder.
            (default: :obj:`128`)
        num_layers (int, optional): Number of decoder layers. (default: :obj:`2`)
        heads (int, optional): Number of attention heads; must divide
            :obj:`hidden_channels`. (default: :obj:`4`)
        ff_channels (int, optional): Hidden size of the feed-forward network.
            (default: :obj:`None`, meaning :obj:`4 * hidden_channels`)
        dropout (float, optional): Dropout on attention weights and on every residual
            branch, active in training mode only. (default: :obj:`0.0`)
        goal_tokens (int, optional): Number :math:`T` of goal memory tokens the nodes
            cross-attend to. (default: :obj:`4`)

    Shapes:
        - **input:**
          node features :math:`(|\mathcal{V}|, F)`,
          batch vector :math:`(|\mathcal{V}|)` (sorted, every graph non-empty),
          goal :math:`(B, G)`
        - **output:** node scores :math:`(|\mathcal{V}|)` in :math:`(0, 1)`
    """

    def __init__(
        self,
        in_channels: int,
        goal_channels: int,
        hidden_channels: int = 128,
        num_layers: int = 2,
        heads: int = 4,
        ff_channels: int | None = None,
        dropout: float = 0.0,
        goal_tokens: int = 4,
    ) -> None:
        super().__init__()
        _check_positive_int("in_channels", in_channels)
        _check_positive_int("goal_channels", goal_channels)
        _check_positive_int("hidden_channels", hidden_channels)
        _check_positive_int("num_layers", num_layers)
        _check_positive_int("heads", heads)
        _check_positive_int("goal_tokens", goal_tokens)
        if ff_channels is None:
            ff_channels = 4 * hidden_channels
        _check_positive_int("ff_channels", ff_channels)
        if hidden_channels % heads != 0:
            raise ValueError(
                f"`hidden_channels` ({hidden_channels}) must be divisible by `heads` ({heads})"
            )
        if not (isinstance(dropout, (int, float)) and 0.0 <= dropout < 1.0):
            raise ValueError(f"`dropout` must be in [0, 1), got {dropout!r}")

        self.in_channels = in_channels
        self.goal_channels = goal_channels
        self.hidden_channels = hidden_channels
        self.num_layers = num_layers
        self.heads = heads
        self.ff_channels = ff_channels
        self.dropout = float(dropout)
        self.goal_tokens = goal_tokens

        self.lin_in = nn.Linear(in_channels, hidden_channels)
        self.goal_memory = nn.Linear(goal_channels, goal_tokens * hidden_channels)
        self.memory_norm = nn.LayerNorm(hidden_channels)
        self.layers = nn.ModuleList(
            _DecoderLayer(hidden_channels, goal_channels, heads, ff_channels, self.dropout)
            for _ in range(num_layers)
        )
        self.norm_out = _AdaLN(hidden_channels, goal_channels)
        self.lin_out = nn.Linear(hidden_channels, 1)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        r"""Resets all learnable parameters of the module."""
        self.lin_in.reset_parameters()
        self.goal_memory.reset_parameters()
        self.memory_norm.reset_parameters()
        for layer in self.layers:
            layer.reset_parameters()  # type: ignore[operator]
        self.norm_out.reset_parameters()
        self.lin_out.reset_parameters()

    def _check_inputs(
        self,
        x: Tensor,
        batch: Tensor,
        goal: Tensor,
        num_graphs: int | None,
        max_num_nodes: int | None,
    ) -> int:
        """Validate the inputs and return the number of graphs ``B``."""
        check_shape("x", x, (None, None))
        if not x.is_floating_point():
            raise ValueError(f"`x` must be a floating-point tensor, got {x.dtype}")
        if x.size(1) != self.in_channels:
            raise ValueError(
                f"`x` must have shape [num_nodes, in_channels={self.in_channels}], "
                f"got {list(x.shape)}"
            )
        check_shape("goal", goal, (None, None))
        if not goal.is_floating_point():
            raise ValueError(f"`goal` must be a floating-point tensor, got {goal.dtype}")
        if goal.size(1) != self.goal_channels:
            raise ValueError(
                f"`goal` must have shape [num_graphs, goal_channels={self.goal_channels}], "
                f"got {list(goal.shape)}"
            )
        found = check_batch("batch", batch, x.size(0))  # -1 while tracing
        if num_graphs is not None:
            _check_positive_int("num_graphs", num_graphs)
            if found != -1 and num_graphs != found:
                raise ValueError(f"`num_graphs` is {num_graphs} but `batch` holds {found} graphs")
        expected = num_graphs if num_graphs is not None else found
        if expected == -1:  # tracing without `num_graphs`: the goal's batch size is static
            expected = goal.size(0)
        if goal.size(0) != expected:
            raise ValueError(
                f"`goal` must have one row per graph: `batch` holds {expected} graphs, "
                f"`goal` has shape {list(goal.shape)}"
            )
        if max_num_nodes is not None:
            _check_positive_int("max_num_nodes", max_num_nodes)
        check_finite("x", x)
        check_finite("goal", goal)
        return expected

    def forward(
        self,
        x: Tensor,
        batch: Tensor,
        goal: Tensor,
        num_graphs: int | None = None,
        max_num_nodes: int | None = None,
    ) -> Tensor:
        r"""Score every node.

        Args:
            x (torch.Tensor): Node features, ``[N, in_channels]``.
            batch (torch.Tensor): PyG batch vector, ``[N]`` long, sorted, no empty graph.
            goal (torch.Tensor): One goal embedding per graph, ``[B, goal_channels]``.
            num_graphs (int, optional): Number of graphs ``B``; taken from :obj:`goal` when
                not given, so it is never needed to avoid a host sync.
                (default: :obj:`None`)
            max_num_nodes (int, optional): Padded size of the dense batch, at least the size
                of the largest graph. Pass it to avoid a host sync (needed for
                ``torch.compile(fullgraph=True)``). (default: :obj:`None`)

        Returns:
            torch.Tensor: ``[N]`` scores in ``(0, 1)``, in the node order of :obj:`x`.
        """
        num_graphs = self._check_inputs(x, batch, goal, num_graphs, max_num_nodes)
        num_nodes = x.size(0)

        # Node position inside its graph, to gather the dense output back to [N].
        counts = torch.zeros(num_graphs, dtype=torch.long, device=x.device)
        counts = counts.scatter_add(0, batch, torch.ones_like(batch))
        if max_num_nodes is None:
            max_num_nodes = int(counts.max())
        elif not tracing():
            largest = int(counts.max())
            if largest > max_num_nodes:
                raise ValueError(
                    f"`max_num_nodes` is {max_num_nodes} but a graph in `batch` has {largest} nodes"
                )
        start = torch.cumsum(counts, 0) - counts
        slot = batch * max_num_nodes + (torch.arange(num_nodes, device=x.device) - start[batch])

        h = self.lin_in(x)
        h, mask = to_dense_batch(h, batch, batch_size=num_graphs, max_num_nodes=max_num_nodes)
        key_mask = mask.view(num_graphs, 1, 1, max_num_nodes)  # broadcast over heads, queries

        memory = self.goal_memory(goal).view(num_graphs, self.goal_tokens, self.hidden_channels)
        memory = self.memory_norm(memory)

        for layer in self.layers:
            h = layer(h, key_mask, goal, memory)

        logits = self.lin_out(self.norm_out(h, goal)).view(-1)  # [B * M]
        return torch.sigmoid(logits[slot])

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(in_channels={self.in_channels}, "
            f"goal_channels={self.goal_channels}, hidden_channels={self.hidden_channels}, "
            f"num_layers={self.num_layers}, heads={self.heads})"
        )
