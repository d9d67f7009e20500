"""The SIR scene-graph encoder: score nodes, keep a sub-graph, embed it with a GNN."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sir_pyg import constants as c
from sir_pyg.compile_fallback import CompileGaveUpError, FallbackCompiled, compile_attempts, on_cpu
from sir_pyg.nn._validation import (
    allowed_dtypes,
    check_batch,
    check_device,
    check_dtype,
    check_finite,
    check_not_meta,
    check_shape,
    check_tensor,
    tracing,
)
from sir_pyg.nn.film_decoder import FiLMDecoder
from sir_pyg.nn.instruction_grounding_loss import (
    GROUNDING_LOSSES,
    instruction_grounding_bce,
    instruction_grounding_loss,
)
from sir_pyg.nn.node_mask import (
    NodeMask,
    NoNodeMask,
    RandomNodeMask,
    ThresholdNodeMask,
    TopKNodeMask,
)
from sir_pyg.nn.soft_histogram_loss import soft_histogram_loss
from sir_pyg.nn.sparse_gatv2 import SparseGATv2
from sir_pyg.nn.weighted_mean_pool import weighted_mean_pool

#: What each variant does: (learned scorer, histogram loss, instruction L1 loss).
_VARIANT_FLAGS: dict[str, tuple[bool, bool, bool]] = {
    c.VARIANT_NONE: (False, False, False),
    c.VARIANT_RANDOM: (False, False, False),
    c.VARIANT_NAIVE: (True, False, False),
    c.VARIANT_THRESHOLD: (True, True, False),
    c.VARIANT_TOPK: (True, True, False),
    c.VARIANT_SIR: (True, True, True),
}


@dataclass(frozen=True, eq=False)
class SceneGraphEncoding:
    """Output of :class:`SceneGraphEncoder`.

    Attributes:
        embedding: ``[B, out_channels]`` graph embeddings.
        node_embedding: ``[N, hidden_channels]`` final node features :math:`X_n` (removed
            nodes included; they carry no weight in :attr:`embedding`).
        node_mask: the :class:`~sir_pyg.nn.node_mask.NodeMask` (scores, weights, kept mask,
            k per graph) — the explanation, passed up to the policy's outputs.
        losses: unweighted auxiliary losses by name (``"histogram"``, ``"grounding"``),
            only those the variant uses.
        aux_loss: the weighted sum of :attr:`losses` to add to the action loss (a 0-d
            tensor, ``0`` when the variant has none).
    """

    embedding: Tensor
    node_embedding: Tensor
    node_mask: NodeMask
    losses: dict[str, Tensor]
    aux_loss: Tensor

    def __post_init__(self) -> None:
        check_shape(
            "SceneGraphEncoding.embedding", self.embedding, (self.node_mask.num_graphs, None)
        )
        check_shape(
            "SceneGraphEncoding.node_embedding",
            self.node_embedding,
            (self.node_mask.num_nodes, None),
        )
        if self.aux_loss.dim() != 0:
            raise ValueError(
                f"`SceneGraphEncoding.aux_loss` must be 0-d, got {list(self.aux_loss.shape)}"
            )


class _GNNBlock(nn.Module):
    """Pre-norm residual block: ``h + Dropout(GELU(GATv2(LayerNorm(h), w)))``, per node."""

    def __init__(self, channels: int, heads: int, edge_dim: int | None, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)
        self.conv = SparseGATv2(channels, channels, heads=heads, concat=False, edge_dim=edge_dim)
        self.dropout = dropout

    def forward(
        self, h: Tensor, edge_index: Tensor, edge_attr: Tensor | None, edge_weight: Tensor | None
    ) -> Tensor:
        out = self.conv(self.norm(h), edge_index, edge_attr, edge_weight=edge_weight)
        return h + F.dropout(F.gelu(out), self.dropout, self.training)


class SceneGraphEncoder(nn.Module):
    r"""The SIR module: goal-conditioned node scoring, sparsification and graph embedding.

    A :class:`~sir_pyg.nn.film_decoder.FiLMDecoder` scores every node, a node mask keeps a
    sub-graph, and two residual :class:`~sir_pyg.nn.sparse_gatv2.SparseGATv2` layers with
    edge weights :math:`\text{NW}(u)\,\text{NW}(v)` embed it; a weighted mean pool gives the
    graph embedding (paper, "Scene Graph Embedding Generation" and "Differentiability"):

    .. math::
        \text{NW}(n) = \text{NS}(n) \cdot \mathbb{1}[n \text{ kept}], \qquad
        \mathbf{h}^{(l+1)}_n = \mathbf{h}^{(l)}_n + \mathrm{GELU}\Big(
        \mathrm{GATv2}\big(\mathrm{LN}(\mathbf{h}^{(l)}), \text{NW}(u)\text{NW}(v)\big)_n\Big),

    .. math::
        \mathbf{z} = \mathbf{W}_o\,\frac{\sum_{n} \text{NW}(n)\, \mathbf{X}_n}
        {\sum_n \mathbb{1}[\text{NW}(n) > 0]},
        \qquad \mathbf{X}_n = \mathrm{LN}(\mathbf{h}^{(L)}_n).

    Normalisation is per node (LayerNorm over features), never across nodes, so a removed
    node influences no kept node and not the embedding. The variants (paper, table of
    sparsification ablations):

    ============= ============ ======================= =========== ==========
    variant       scorer       kept nodes              histogram   L1 guide
    ============= ============ ======================= =========== ==========
    ``none``      —            all (NS = 1)            —           —
    ``random``    —            ``k`` random (NS = 1)   —           —
    ``naive``     FiLMDecoder  top ``k`` (fixed)       —           —
    ``threshold`` FiLMDecoder  NS > ``threshold``      yes         —
    ``topk``      FiLMDecoder  top ``k`` (fixed)       yes         —
    ``sir``       FiLMDecoder  top ``k`` per graph     yes         yes
    ============= ============ ======================= =========== ==========

    ``sir`` takes ``k`` per graph from the data (the number of task-relevant nodes) and
    guides the weights with an L1 loss towards the ``relevant`` mask; ``random`` uses the
    fixed ``k`` when given, else the per-graph ``k``.

    .. note::
        The scorer attends over *all* nodes, so removed nodes can change which nodes are
        kept and the kept nodes' scores. Given the node mask, the embedding is a function
        of the kept sub-graph alone (:meth:`embed`); that is the guarantee tested.

    Args:
        in_channels (int): Node feature size.
        goal_channels (int): Goal (language) embedding size.
        hidden_channels (int, optional): GNN width. (default: ``128``)
        out_channels (int, optional): Embedding size; a linear map after pooling when it
            differs from :obj:`hidden_channels`. (default: ``None`` = hidden)
        variant (str, optional): One of ``none, random, naive, threshold, topk, sir``.
            (default: ``"sir"``)
        k (int, optional): Fixed nodes per graph for ``naive``/``topk`` (required there)
            and optionally ``random``. (default: ``None``)
        threshold (float, optional): Score threshold of ``threshold``. (default: ``0.5``)
        heads (int, optional): Attention heads of the GNN layers. (default: ``4``)
        num_layers (int, optional): Residual GNN layers. (default: ``2``)
        edge_dim (int, optional): Edge feature size (e.g. 1 for distances). (default: ``None``)
        scorer_hidden_channels (int, optional): FiLMDecoder width. (default: ``128``)
        scorer_layers (int, optional): FiLMDecoder layers. (default: ``2``)
        scorer_heads (int, optional): FiLMDecoder heads. (default: ``4``)
        dropout (float, optional): Dropout in the GNN blocks and the scorer. (default: ``0``)
        histogram_weight (float, optional): Weight of the soft-histogram loss. (default: ``0.1``)
        grounding_weight (float, optional): Weight of the grounding loss. (default: ``1``)
        grounding_loss (str, optional): ``"l1"`` on the node weights (paper) or ``"bce"`` on
            the node scores (:func:`~sir_pyg.nn.instruction_grounding_bce`; trains the
            selection where the L1 form stalls, see its module). (default: ``"l1"``)
        num_bins (int, optional): Soft-histogram bins. (default: ``10``)
        sigma (float, optional): Soft-histogram kernel width. (default: ``0.05``)
        seed (int, optional): Seed of the ``random`` variant's generator. (default: ``0``)

    Shapes:
        - **input:** x :math:`(N, F)`, edge_index :math:`(2, E)`, batch :math:`(N)`,
          goal :math:`(B, G)`, edge_attr :math:`(E, D)` *(optional)*, k :math:`(B)`
          *(sir, random)*, relevant :math:`(N)` bool *(sir)*
        - **output:** :class:`SceneGraphEncoding` with embedding :math:`(B, out)`
    """

    def __init__(
        self,
        in_channels: int,
        goal_channels: int,
        hidden_channels: int = 128,
        out_channels: int | None = None,
        variant: str = c.VARIANT_SIR,
        k: int | None = None,
        threshold: float = 0.5,
        heads: int = 4,
        num_layers: int = 2,
        edge_dim: int | None = None,
        scorer_hidden_channels: int = 128,
        scorer_layers: int = 2,
        scorer_heads: int = 4,
        dropout: float = 0.0,
        histogram_weight: float = c.HISTOGRAM_WEIGHT,
        grounding_weight: float = 1.0,
        grounding_loss: str = "l1",
        num_bins: int = c.HISTOGRAM_BINS,
        sigma: float = c.HISTOGRAM_SIGMA,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if variant not in _VARIANT_FLAGS:
            raise ValueError(f"`variant` must be one of {c.VARIANTS}, got {variant!r}")
        if grounding_loss not in GROUNDING_LOSSES:
            raise ValueError(
                f"`grounding_loss` must be one of {GROUNDING_LOSSES}, got {grounding_loss!r}"
            )
        if variant in (c.VARIANT_NAIVE, c.VARIANT_TOPK) and k is None:
            raise ValueError(f"variant {variant!r} keeps a fixed number of nodes: pass `k`")
        if k is not None and k < 1:
            raise ValueError(f"`k` must be >= 1, got {k}")
        for name, value in (
            ("in_channels", in_channels),
            ("goal_channels", goal_channels),
            ("hidden_channels", hidden_channels),
            ("num_layers", num_layers),
        ):
            if value < 1:
                raise ValueError(f"`{name}` must be >= 1, got {value}")
        if out_channels is not None and out_channels < 1:
            raise ValueError(f"`out_channels` must be None or >= 1, got {out_channels}")
        self.in_channels = in_channels
        self.goal_channels = goal_channels
        self.hidden_channels = hidden_channels
        self.out_channels = hidden_channels if out_channels is None else out_channels
        self.variant = variant
        self.k = k
        self.histogram_weight = histogram_weight
        self.grounding_weight = grounding_weight
        self.grounding_loss = grounding_loss
        self.num_bins = num_bins
        self.sigma = sigma
        learned, self.use_histogram, self.use_grounding = _VARIANT_FLAGS[variant]

        self.scorer: FiLMDecoder | None = None
        if learned:
            self.scorer = FiLMDecoder(
                in_channels,
                goal_channels,
                hidden_channels=scorer_hidden_channels,
                num_layers=scorer_layers,
                heads=scorer_heads,
                dropout=dropout,
            )
        self.selector: nn.Module
        if variant == c.VARIANT_NONE:
            self.selector = NoNodeMask()
        elif variant == c.VARIANT_RANDOM:
            self.selector = RandomNodeMask(k, seed=seed)
        elif variant == c.VARIANT_THRESHOLD:
            self.selector = ThresholdNodeMask(threshold)
        elif variant == c.VARIANT_SIR:
            self.selector = TopKNodeMask(None)
        else:
            self.selector = TopKNodeMask(k)

        self.lin_in = nn.Linear(in_channels, hidden_channels)
        self.blocks = nn.ModuleList(
            _GNNBlock(hidden_channels, heads, edge_dim, dropout) for _ in range(num_layers)
        )
        self.norm_out = nn.LayerNorm(hidden_channels)
        self.lin_out: nn.Module = (
            nn.Linear(hidden_channels, self.out_channels)
            if self.out_channels != hidden_channels
            else nn.Identity()
        )

    # ------------------------------------------------------------------------------------
    def select(
        self,
        x: Tensor,
        batch: Tensor,
        goal: Tensor,
        k: Tensor | None = None,
        num_graphs: int | None = None,
        max_num_nodes: int | None = None,
    ) -> NodeMask:
        """Score the nodes and choose the sub-graph (no GNN); see :meth:`forward`
        (``max_num_nodes``: the largest graph's node count, when known)."""
        if self.scorer is not None:
            score = self.scorer(x, batch, goal, num_graphs=num_graphs, max_num_nodes=max_num_nodes)
        else:
            score = x.new_ones(x.size(0))
        if self.variant == c.VARIANT_SIR and k is None:
            raise ValueError(
                "variant 'sir' keeps the task-specific k nodes per graph: pass `k` "
                "([B] long, the number of instruction-relevant nodes)"
            )
        if self.variant == c.VARIANT_RANDOM and self.k is None and k is None:
            raise ValueError("variant 'random' needs `k`: fixed in the constructor or per graph")
        return self.selector(score, batch, k, num_graphs=num_graphs)

    def embed(
        self,
        x: Tensor,
        edge_index: Tensor,
        node_mask: NodeMask,
        edge_attr: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Embed the kept sub-graph given a node mask.

        Returns:
            ``(embedding [B, out], node_embedding [N, hidden])``.
        """
        edge_weight = None if self.variant == c.VARIANT_NONE else node_mask.edge_weight(edge_index)
        h = self.lin_in(x)
        for block in self.blocks:
            h = block(h, edge_index, edge_attr, edge_weight)
        h = self.norm_out(h)
        pooled = weighted_mean_pool(h, node_mask.weight, node_mask.batch, node_mask.num_graphs)
        return self.lin_out(pooled), h

    def forward(
        self,
        x: Tensor,
        edge_index: Tensor,
        batch: Tensor,
        goal: Tensor,
        edge_attr: Tensor | None = None,
        k: Tensor | None = None,
        relevant: Tensor | None = None,
        compute_losses: bool = True,
    ) -> SceneGraphEncoding:
        """Encode a batch of scene graphs.

        Args:
            x: ``[N, in_channels]`` node features.
            edge_index: ``[2, E]`` long (fully connected per graph, no self loops; edges
                between two graphs of the batch are refused).
            batch: ``[N]`` long PyG batch vector.
            goal: ``[B, goal_channels]`` goal embeddings.
            edge_attr: ``[E, edge_dim]`` edge features. (default: ``None``)
            k: ``[B]`` long nodes to keep per graph (``sir``; ``random`` without a fixed
                k). (default: ``None``)
            relevant: ``[N]`` bool instruction-relevant nodes (``sir``). (default: ``None``)
            compute_losses: ``False`` leaves :attr:`SceneGraphEncoding.losses` empty and
                ``aux_loss`` 0 (inference; or :meth:`auxiliary_losses` later on parts of
                the batch). (default: ``True``)
        """
        num_graphs = self._check_inputs(x, edge_index, batch, goal, edge_attr, k, relevant)
        compiled = self.__dict__.get("_compiled_encode")
        if compiled is not None and not self.training:
            # The largest graph's size, read here, eagerly: the scorer's dense batch needs
            # it, and reading it inside the compiled `_encode` would break its graph.
            largest = int(torch.bincount(batch, minlength=num_graphs).max()) if x.size(0) else 1
            args = (x, edge_index, batch, goal, edge_attr, k, num_graphs, largest)
            try:
                node_mask, embedding, node_embedding = compiled(*args)
            except CompileGaveUpError:  # no working compiler here: encode eagerly from now on
                self.__dict__["_compiled_encode"] = None
                node_mask, embedding, node_embedding = self._encode(*args)
        else:  # eager: the scorer finds the largest graph itself
            node_mask, embedding, node_embedding = self._encode(
                x, edge_index, batch, goal, edge_attr, k, num_graphs, None
            )
        if compute_losses:
            losses, aux = self.auxiliary_losses(node_mask, relevant)
        else:
            losses, aux = {}, x.new_zeros(())
        return SceneGraphEncoding(embedding, node_embedding, node_mask, losses, aux)

    def _encode(
        self,
        x: Tensor,
        edge_index: Tensor,
        batch: Tensor,
        goal: Tensor,
        edge_attr: Tensor | None,
        k: Tensor | None,
        num_graphs: int,
        max_num_nodes: int | None,
    ) -> tuple[NodeMask, Tensor, Tensor]:
        """:meth:`select` then :meth:`embed` (the part :meth:`compile_for_inference`
        compiles: one graph, no host sync)."""
        node_mask = self.select(x, batch, goal, k, num_graphs, max_num_nodes)
        embedding, node_embedding = self.embed(x, edge_index, node_mask, edge_attr)
        return node_mask, embedding, node_embedding

    def compile_for_inference(self, cpp_wrapper: bool | None = None, **options: Any) -> bool:
        """Compile node selection and embedding with :func:`torch.compile` (dynamic
        shapes: graphs of any size share the compiled code; one graph, as the host syncs
        happen before it, except for ``threshold``'s data-dependent node count) for the
        control step, where a batch of one or two small graphs is bound by per-op
        overhead, which compiling removes for the most part (``docs/benchmarks.md``,
        "Control step"); the first call compiles. Input checks and the
        auxiliary losses stay eager; training-mode calls are not affected. The ``random``
        variant (a seeded generator) is not compiled. If compiling fails, it is compiled
        again without the C++ wrapper (where that was tried), then encoding continues
        eagerly, with a ``RuntimeWarning`` at each step. Returns whether the encoder is
        compiled.

        Args:
            cpp_wrapper (bool, optional): Try Inductor's C++ wrapper first. ``None``: on
                CPU with the Inductor backend and no ``mode``
                (:func:`~sir_pyg.compile_fallback.compile_attempts`). (default: ``None``)
            **options: passed to :func:`torch.compile` (``mode``, ``backend``, ...).
        """
        if self.variant == c.VARIANT_RANDOM:
            return False
        attempts = compile_attempts({"dynamic": True}, options, cpp_wrapper, on_cpu(self))
        # Kept out of the module's attributes proper: not a submodule, not in state_dict.
        self.__dict__["_compiled_encode"] = FallbackCompiled(
            self._encode, attempts, type(self).__name__, "encoder", "encoding eagerly"
        )
        return True

    @property
    def compiled(self) -> bool:
        """Whether :meth:`compile_for_inference` is in effect."""
        return self.__dict__.get("_compiled_encode") is not None

    def auxiliary_losses(
        self, node_mask: NodeMask, relevant: Tensor | None = None
    ) -> tuple[dict[str, Tensor], Tensor]:
        """The variant's auxiliary losses of a node mask: ``(losses by name, weighted sum)``
        (what :meth:`forward` returns in :attr:`SceneGraphEncoding.losses` and
        :attr:`~SceneGraphEncoding.aux_loss`)."""
        losses: dict[str, Tensor] = {}
        aux = node_mask.score.new_zeros(())
        num_graphs = node_mask.num_graphs
        if self.use_histogram:
            losses["histogram"] = soft_histogram_loss(
                node_mask.score, node_mask.batch, self.num_bins, self.sigma, num_graphs
            )
            aux = aux + self.histogram_weight * losses["histogram"]
        if self.use_grounding:
            if relevant is None:
                raise ValueError("variant 'sir' needs `relevant` ([N] bool) for the L1 guidance")
            if self.grounding_loss == "bce":
                losses["grounding"] = instruction_grounding_bce(
                    node_mask.score, relevant, node_mask.batch, num_graphs
                )
            else:
                losses["grounding"] = instruction_grounding_loss(
                    node_mask.weight, relevant, node_mask.batch, num_graphs
                )
            aux = aux + self.grounding_weight * losses["grounding"]
        return losses, aux

    def forward_data(self, data: object) -> SceneGraphEncoding:
        """Encode a PyG ``Data``/``Batch`` with the scene-graph schema (``x``, ``edge_index``,
        ``edge_attr``, ``goal [B, G]``, ``k [B]``, ``relevant [N]``, ``batch``)."""
        get = getattr
        x = get(data, c.X)
        batch = get(data, c.BATCH, None)
        if batch is None:
            batch = torch.zeros(x.size(0), dtype=torch.long, device=x.device)
        goal = get(data, c.GOAL, None)
        if goal is None:
            raise ValueError("the scene graph has no `goal` field ([B, G] goal embedding)")
        return self(
            x,
            get(data, c.EDGE_INDEX),
            batch,
            goal,
            edge_attr=get(data, c.EDGE_ATTR, None),
            k=get(data, c.K, None),
            relevant=get(data, c.RELEVANT, None),
        )

    def _check_inputs(
        self,
        x: Tensor,
        edge_index: Tensor,
        batch: Tensor,
        goal: Tensor,
        edge_attr: Tensor | None,
        k: Tensor | None,
        relevant: Tensor | None,
    ) -> int:
        # Type, meta and device first, before any check reads values.
        param = self.lin_in.weight
        inputs = {"x": x, "edge_index": edge_index, "batch": batch, "goal": goal}
        optional = {"edge_attr": edge_attr, "k": k, "relevant": relevant}
        inputs.update({name: t for name, t in optional.items() if t is not None})
        for name, value in inputs.items():
            check_tensor(name, value)
            check_not_meta(name, value)
            check_device(name, value, param.device, "the device of the encoder's parameters")
        if x.dim() != 2 or x.size(1) != self.in_channels or not x.is_floating_point():
            raise ValueError(
                f"`x` must be a float tensor [N, {self.in_channels}], got {list(x.shape)} {x.dtype}"
            )
        allowed = allowed_dtypes(param.dtype, param.device)
        for name in ("x", "goal", "edge_attr"):
            if name in inputs:
                check_dtype(name, inputs[name], allowed, "the dtype of the encoder's parameters")
        num_graphs = check_batch("batch", batch, x.size(0))
        if num_graphs < 0:  # tracing: trust the goal
            num_graphs = goal.size(0)
        check_shape("goal", goal, (num_graphs, self.goal_channels))
        check_finite("x", x)
        check_finite("goal", goal)
        # Checked here, before the node mask indexes its weights with it (an index past the
        # last node would otherwise surface as an IndexError, not a ValueError).
        if edge_index.dtype != torch.long:
            raise ValueError(f"`edge_index` must be a long tensor, got {edge_index.dtype}")
        check_shape("edge_index", edge_index, (2, None))
        if not tracing() and edge_index.numel() > 0:
            lo, hi = int(edge_index.min()), int(edge_index.max())
            if lo < 0 or hi >= x.size(0):
                raise ValueError(
                    f"`edge_index` refers to nodes outside [0, {x.size(0)}): min {lo}, max {hi}"
                )
            # Each scene graph is encoded on its own (scorer, node mask, pooling per graph):
            # an edge between two graphs of the batch would mix them silently.
            graph_of = batch.index_select(0, edge_index.view(-1)).view(2, -1)
            cross = graph_of[0] != graph_of[1]
            if bool(cross.any()):
                first = int(cross.nonzero()[0, 0])
                src, dst = edge_index[:, first].tolist()
                g_src, g_dst = graph_of[:, first].tolist()
                raise ValueError(
                    f"`edge_index` connects different graphs of the batch: edge {first} "
                    f"({src} -> {dst}) goes from graph {g_src} to graph {g_dst}; "
                    "edges must stay inside one scene graph (batch[src] == batch[dst])"
                )
        if k is not None:
            if k.dtype != torch.long:
                raise ValueError(f"`k` must be a long tensor, got {k.dtype}")
            check_shape("k", k, (num_graphs,))
            if not tracing() and bool((k < 1).any()):
                raise ValueError(f"`k` must be >= 1 for every graph, got min {int(k.min())}")
        if self.use_grounding:
            if relevant is None:
                raise ValueError("variant 'sir' needs `relevant` ([N] bool) for the L1 guidance")
            if relevant.dtype != torch.bool:
                raise ValueError(f"`relevant` must be a bool tensor, got {relevant.dtype}")
            check_shape("relevant", relevant, (x.size(0),))
        if (
            edge_attr is not None
            and edge_attr.dim() == 2
            and edge_attr.size(0) != edge_index.size(1)
        ):
            raise ValueError(
                f"`edge_attr` has {edge_attr.size(0)} rows but `edge_index` has "
                f"{edge_index.size(1)} edges"
            )
        return num_graphs

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.in_channels}, {self.out_channels}, "
            f"variant={self.variant!r}, k={self.k}, hidden_channels={self.hidden_channels}, "
            f"layers={len(self.blocks)}"
            + (f", grounding_loss={self.grounding_loss!r})" if self.use_grounding else ")")
        )
