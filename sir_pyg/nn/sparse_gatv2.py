"""GATv2 with edge weights under which zero-weight edges carry no information."""

from __future__ import annotations

from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor
from torch_geometric.nn import GATv2Conv, MessagePassing
from torch_geometric.nn.dense.linear import is_uninitialized_parameter
from torch_geometric.typing import SparseTensor, torch_sparse
from torch_geometric.utils import add_self_loops, is_torch_sparse_tensor, remove_self_loops, scatter
from torch_geometric.utils.sparse import set_sparse_value

from sir_pyg.nn._validation import (
    allowed_dtypes,
    check_device,
    check_dtype,
    check_finite,
    check_not_meta,
    check_range,
    check_tensor,
    tracing,
)
from sir_pyg.nn.dense_gatv2_logits import dense_gatv2_logits
from sir_pyg.nn.fully_connected import DenseBucket, FullyConnectedLayout, fully_connected_layout
from sir_pyg.nn.fused_gatv2 import fused_gatv2_aggregate, fused_gatv2_logits

_REDUCE_FILLS = ("add", "sum", "mean", "min", "max", "mul")

#: MessagePassing's hook registries (PyG internals): a hook in any of them sends the layer
#: down PyG's own propagate. A test fails if a PyG release adds, renames or drops one.
PYG_HOOK_DICTS = (
    "_propagate_forward_pre_hooks",
    "_propagate_forward_hooks",
    "_message_forward_pre_hooks",
    "_message_forward_hooks",
    "_aggregate_forward_pre_hooks",
    "_aggregate_forward_hooks",
    "_message_and_aggregate_forward_pre_hooks",
    "_message_and_aggregate_forward_hooks",
    "_edge_update_forward_pre_hooks",
    "_edge_update_forward_hooks",
)

# Defaults of the rule that picks the dense path for a fully connected batch: the crossover
# against the sparse path measured by benchmarks/bench_dense_crossover.py (forward +
# backward, by graph size and batch size; docs/dense_crossover.md).

#: Least attention work, ``(E + N) * heads * out_channels`` pre-activation elements, for
#: which the dense path is taken: one chunk of the kernels. Below it the dense path's fixed
#: costs (layout detection, per-bucket gathers and scatters) are not paid back.
DENSE_MIN_ELEMENTS = 1 << 19
#: Most padded dense pairs per real pair (edges and self loops) for which the dense path is
#: taken: rounding sizes up to ``bucket_multiple`` costs work and memory in proportion
#: (a batch of 5-node graphs padded to 8 computes 2.56 times the pairs).
DENSE_MAX_PADDING = 1.25
#: Largest graph (nodes) the dense path takes; ``None``: any. With the dense logits chunked
#: by rows within a graph, the dense path keeps up with the sparse one at every measured
#: size, so there is no upper limit by default.
DENSE_MAX_NODES: int | None = None


class SparseGATv2(GATv2Conv):
    r"""GATv2 attention with edge weights: a drop-in for
    :class:`torch_geometric.nn.conv.GATv2Conv` (SIR, "Differentiability").

    Each message is multiplied by its attention coefficient *and* its edge weight, and the
    attention is normalised only over edges of positive weight:

    .. math::
        \mathbf{x}^{\prime}_i = \sum_{j \in \mathcal{N}^{+}(i)}
        w_{j,i}\,\alpha_{i,j}\,\mathbf{\Theta}_{t}\mathbf{x}_{j},
        \qquad
        \alpha_{i,j} = \frac{\exp(e_{i,j})}{\sum_{k \in \mathcal{N}^{+}(i)} \exp(e_{i,k})},

    .. math::
        e_{i,j} = \mathbf{a}^{\top}\mathrm{LeakyReLU}\left(\mathbf{\Theta}_{s}\mathbf{x}_i
        + \mathbf{\Theta}_{t}\mathbf{x}_j + \mathbf{\Theta}_{e}\mathbf{e}_{j,i}\right),
        \qquad
        \mathcal{N}^{+}(i) = \{ j : (j, i) \in \mathcal{E},\ w_{j,i} > 0 \} \cup \{ i \},

    with :math:`w_{i,i} = 1` for the added self loops. Edges of weight 0 are therefore
    absent three times over: from the message, from the softmax denominator, and from
    the self-loop features: with :obj:`fill_value` a reduction (e.g. ``"mean"``), the
    self-loop feature of node :math:`i` aggregates only the edges in
    :math:`\mathcal{N}^{+}(i) \setminus \{i\}`. A node all of whose edges have weight 0
    has no influence on any other node's output (SIR's "removed nodes have no impact on
    the graph embedding"). The gradient with respect to a positive weight is
    :math:`\partial \mathbf{x}'_i / \partial w_{j,i} = \alpha_{i,j}\mathbf{\Theta}_t
    \mathbf{x}_j`; at :math:`w = 0` it is 0 (finite everywhere).

    With :obj:`edge_weight=None` (every :math:`w = 1`) the layer computes exactly what
    :class:`~torch_geometric.nn.conv.GATv2Conv` computes, with the same parameters, so
    ``SparseGATv2(...).load_state_dict(GATv2Conv(...).state_dict())`` works.
    Self loops already in the input are masked out (weight 0) instead of being removed,
    which keeps shapes static for :func:`torch.compile`.

    **Returned attention** (:obj:`return_attention_weights=True`) is what GATv2Conv returns
    for the same input: on ``edge_index`` input the edge list is the input's edges with its
    self loops removed, followed by one self loop per node (none added with
    ``add_self_loops=False``, where input self loops are ordinary edges, as in GATv2Conv);
    on a torch sparse adjacency, the sparse adjacency of the coefficients and the
    coefficients, and on a ``SparseTensor`` one ``SparseTensor``, as GATv2Conv returns them.
    With :obj:`edge_weight`, the edge list is the same (zero-weight edges stay in it) and
    each coefficient is the effective :math:`w_{j,i}\alpha_{i,j}` that multiplies the
    message: :math:`\alpha` is the softmax over the positive-weight edges and the self
    loop, so zero-weight edges get exactly 0 and, with weights in :math:`\{0, 1\}`, the
    coefficients are GATv2Conv's on the positive-weight subgraph. While
    :func:`torch.compile` traces, the list keeps its static length instead: input self
    loops stay in place with coefficient 0 (equal to the above for inputs without self
    loops).

    **Lazy sizes** (``in_channels=-1``, ``(-1, -1)``, ``edge_dim=-1``) are materialised by
    the first call on every path, as in GATv2Conv (also inside
    :func:`~torch_geometric.nn.to_hetero` models and under PyG's explainers).

    **Paths** (:attr:`last_path` records which one ran; all agree to 1e-5 in values and
    gradients):

    - ``"dense"``: :obj:`x` is one tensor and :obj:`edge_index` a batch of fully connected
      graphs (detected exactly, see
      :func:`~sir_pyg.nn.fully_connected.fully_connected_layout`) where the dense path is
      the cheaper one: at least :obj:`dense_min_elements` of attention work, at most
      :obj:`dense_max_padding` padded pairs per real pair and no graph above
      :obj:`dense_max_nodes` nodes (the measured crossover, ``docs/dense_crossover.md``).
      Graphs are grouped by size; logits come from
      :func:`~sir_pyg.nn.dense_gatv2_logits.dense_gatv2_logits` (chunked, recomputed in
      backward) and aggregation is a batched matrix product.
    - ``"sparse"``: any other graph, and fully connected batches outside those limits.
      :mod:`~sir_pyg.nn.fused_gatv2` computes logits and
      aggregation over chunks of edges, so no :math:`(|\mathcal{E}|, H, C)` tensor is kept
      for backward.
    - ``"message_passing"``: PyG's own ``edge_updater``/``propagate`` with :obj:`alpha`
      passed to :meth:`message`. Used while :func:`torch.compile` traces (no host syncs,
      zero graph breaks), while any propagate/message/aggregate/edge-update hook is
      registered (PyG's :class:`~torch_geometric.explain.algorithm.AttentionExplainer`
      reads :obj:`alpha` there), in explain mode, and with ``decomposed_layers > 1``.
    - ``"pyg"``: :obj:`edge_index` is a ``SparseTensor`` or a torch sparse adjacency;
      GATv2Conv's own computation for it (no edge weights).

    The ``"dense"`` and ``"sparse"`` paths are first-order differentiable (no double
    backward).

    Inputs are checked before a path is chosen, so every path refuses the same inputs with
    the same message: :obj:`x`, :obj:`edge_attr` and :obj:`edge_weight` must have the
    parameters' dtype (or autocast's, under autocast) and every tensor the parameters'
    device; meta tensors are refused (their values are read).

    Args:
        in_channels (int or tuple): Size of each input sample, or ``-1`` (lazy). A tuple
            gives source and target sizes of a bipartite graph.
        out_channels (int): Size of each output sample.
        heads (int, optional): Number of attention heads. (default: ``1``)
        concat (bool, optional): Concatenate the heads (else average). (default: ``True``)
        negative_slope (float, optional): LeakyReLU slope. (default: ``0.2``)
        dropout (float, optional): Dropout on the normalised attention. (default: ``0.0``)
        add_self_loops (bool, optional): Add a self loop of weight 1 to every node.
            (default: ``True``)
        edge_dim (int, optional): Edge feature size. (default: ``None``)
        fill_value (float or Tensor or str, optional): Self-loop edge features, or the
            reduction (``"add"``, ``"mean"``, ``"min"``, ``"max"``, ``"mul"``) over the
            positive-weight incoming edges. (default: ``"mean"``)
        bias (bool, optional): Learn an additive bias. (default: ``True``)
        share_weights (bool, optional): :math:`\mathbf{\Theta}_s = \mathbf{\Theta}_t`.
            (default: ``False``)
        residual (bool, optional): Learnable skip connection. (default: ``False``)
        fast_path (bool, optional): Allow the dense path for fully connected batches.
            (default: ``True``)
        bucket_multiple (int, optional): Graph sizes are rounded up to this multiple to
            group mixed sizes in the dense path. (default: ``4``)
        dense_min_elements (int, optional): Least attention work for the dense path, in
            pre-activation elements ``(E + N) * heads * out_channels`` (``E`` alone without
            self loops); ``0``: no minimum. (default: :data:`DENSE_MIN_ELEMENTS`)
        dense_max_padding (float, optional): Most padded dense pairs per real pair (edges
            and self loops) for the dense path; ``None``: no limit.
            (default: :data:`DENSE_MAX_PADDING`)
        dense_max_nodes (int, optional): Largest graph, in nodes, the dense path takes;
            ``None``: no limit. (default: :data:`DENSE_MAX_NODES`)
        **kwargs (optional): Arguments of :class:`~torch_geometric.nn.conv.MessagePassing`.

    Shapes:
        - **input:** node features :math:`(|\mathcal{V}|, F_{in})` or a bipartite pair,
          edge indices :math:`(2, |\mathcal{E}|)`, edge features
          :math:`(|\mathcal{E}|, D)` *(optional)*, edge weights :math:`(|\mathcal{E}|)`
          *(optional, non-negative)*
        - **output:** node features :math:`(|\mathcal{V}|, H \cdot F_{out})` (or
          :math:`F_{out}` without concat); with :obj:`return_attention_weights`, also
          ``(edge_index, alpha)`` of shapes :math:`(2, |\mathcal{E}'| + |\mathcal{V}|)` and
          :math:`(|\mathcal{E}'| + |\mathcal{V}|, H)`, :math:`\mathcal{E}'` the input
          edges without self loops (GATv2Conv's; "Returned attention" above), where
          :obj:`alpha` is the effective coefficient :math:`w_{j,i}\alpha_{i,j}` that
          multiplies each message.
    """

    # GATv2Conv's generated (jinja) methods are specialised to its own signatures; start
    # from the generic ones so PyG generates ours from the type comments in `forward`.
    propagate = MessagePassing.propagate
    edge_updater = MessagePassing.edge_updater

    def __init__(
        self,
        in_channels: int | tuple[int, int],
        out_channels: int,
        heads: int = 1,
        concat: bool = True,
        negative_slope: float = 0.2,
        dropout: float = 0.0,
        add_self_loops: bool = True,
        edge_dim: int | None = None,
        fill_value: float | Tensor | str = "mean",
        bias: bool = True,
        share_weights: bool = False,
        residual: bool = False,
        fast_path: bool = True,
        bucket_multiple: int = 4,
        dense_min_elements: int = DENSE_MIN_ELEMENTS,
        dense_max_padding: float | None = DENSE_MAX_PADDING,
        dense_max_nodes: int | None = DENSE_MAX_NODES,
        **kwargs: Any,
    ) -> None:
        if isinstance(fill_value, str) and fill_value not in _REDUCE_FILLS:
            raise ValueError(
                f"`fill_value` must be a number, a tensor or one of {_REDUCE_FILLS}, "
                f"got {fill_value!r}"
            )
        if bucket_multiple < 1:
            raise ValueError(f"`bucket_multiple` must be >= 1, got {bucket_multiple}")
        if dense_min_elements < 0:
            raise ValueError(f"`dense_min_elements` must be >= 0, got {dense_min_elements}")
        if dense_max_padding is not None and not dense_max_padding >= 1.0:
            raise ValueError(f"`dense_max_padding` must be None or >= 1, got {dense_max_padding}")
        if dense_max_nodes is not None and dense_max_nodes < 1:
            raise ValueError(f"`dense_max_nodes` must be None or >= 1, got {dense_max_nodes}")
        super().__init__(
            in_channels,
            out_channels,
            heads=heads,
            concat=concat,
            negative_slope=negative_slope,
            dropout=dropout,
            add_self_loops=add_self_loops,
            edge_dim=edge_dim,
            fill_value=fill_value,
            bias=bias,
            share_weights=share_weights,
            residual=residual,
            **kwargs,
        )
        self.fast_path = fast_path
        self.bucket_multiple = bucket_multiple
        self.dense_min_elements = dense_min_elements
        self.dense_max_padding = dense_max_padding
        self.dense_max_nodes = dense_max_nodes
        #: Which path the last forward call took: ``"dense"``, ``"sparse"``,
        #: ``"message_passing"`` or ``"pyg"`` (see the class docstring).
        self.last_path: str = ""
        # Self loops appended to `edge_index` in the last message-passing call (None for a
        # sparse adjacency): how `explain_message` extends an explainer's edge mask.
        self._explain_added_loops: int | None = None

    # ------------------------------------------------------------------------------------
    def forward(
        self,
        x: Tensor | tuple[Tensor, Tensor | None],
        edge_index: Tensor | SparseTensor,
        edge_attr: Tensor | None = None,
        edge_weight: Tensor | None = None,
        return_attention_weights: bool | None = None,
    ) -> Tensor | tuple[Tensor, tuple[Tensor, Tensor]]:
        """Run the layer; see the class docstring for the math and shapes.

        Args:
            x: node features ``[N, F]`` or a bipartite pair.
            edge_index: ``[2, E]`` long (source row, target row); a ``SparseTensor`` or
                torch sparse adjacency is handled exactly as GATv2Conv handles it (its
                values are ignored; no edge weights).
            edge_attr: ``[E, D]`` or ``[E]`` edge features. (default: ``None``)
            edge_weight: ``[E]`` non-negative finite weights. (default: ``None``)
            return_attention_weights: also return ``(edge_index, alpha)``. (default: ``None``)
        """
        if isinstance(edge_index, SparseTensor) or is_torch_sparse_tensor(edge_index):
            if edge_weight is not None:
                raise ValueError(
                    "`edge_weight` needs `edge_index` as a [2, E] tensor, not a sparse "
                    "adjacency (a sparse adjacency's values are ignored, as in GATv2Conv; "
                    "convert it with torch_geometric.utils.to_edge_index)"
                )
            self._check_features(x)
            self.last_path = "pyg"
            self._explain_added_loops = None
            return self._adjacency_forward(x, edge_index, edge_attr, return_attention_weights)

        self._check_inputs(x, edge_index, edge_attr, edge_weight)
        H, C = self.heads, self.out_channels
        x_l, x_r, res = self._project(x)

        if edge_attr is not None and edge_attr.dim() == 1:
            edge_attr = edge_attr.view(-1, 1)
        if edge_attr is not None:
            self._materialize_lin_edge(edge_attr)

        message_passing = self._needs_message_passing()
        layout: FullyConnectedLayout | None = None
        if self.fast_path and isinstance(x, Tensor) and not message_passing:
            layout = self._dense_layout(edge_index, x.size(0))

        if layout is not None:
            self.last_path = "dense"
            out, alpha = self._dense_forward(
                x_l, x_r, edge_index, edge_attr, edge_weight, layout, return_attention_weights
            )
            full_index = self._with_loops(edge_index, x_l.size(0))
        else:
            full_index, full_attr, full_weight, keep = self._prepare_edges(
                edge_index, edge_attr, edge_weight, min(x_l.size(0), x_r.size(0))
            )
            if message_passing:
                self.last_path = "message_passing"
                self._explain_added_loops = full_index.size(1) - edge_index.size(1)
                # edge_updater_type: (x: PairTensor, edge_attr: OptTensor, edge_weight: OptTensor, keep: Tensor)  # noqa: E501
                alpha = self.edge_updater(
                    full_index,
                    x=(x_l, x_r),
                    edge_attr=full_attr,
                    edge_weight=full_weight,
                    keep=keep,
                )
                # propagate_type: (x: PairTensor, alpha: Tensor)
                out = self.propagate(full_index, x=(x_l, x_r), alpha=alpha)
            else:
                self.last_path = "sparse"
                alpha = self._fused_alpha(x_l, x_r, full_index, full_attr, full_weight, keep)
                out = fused_gatv2_aggregate(alpha, x_l, full_index, x_r.size(0))

        out = out.reshape(-1, H * C) if self.concat else out.mean(dim=1)
        if res is not None:
            out = out + res
        if self.bias is not None:
            out = out + self.bias
        if return_attention_weights:
            assert alpha is not None
            return out, self._gatv2_attention(edge_index, full_index, alpha)
        return out

    def _gatv2_attention(
        self, edge_index: Tensor, full_index: Tensor, alpha: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``(edge_index, alpha)`` as GATv2Conv returns them: the input self loops, which
        the layer masks (coefficient 0) rather than removes, are dropped, so the list is the
        input's edges without self loops followed by one self loop per node. Not while
        :func:`torch.compile` traces: there the list keeps its static length (input self
        loops stay in place, with coefficient 0)."""
        if not self.add_self_loops or tracing():
            return full_index, alpha
        num_edges = edge_index.size(1)
        not_loop = edge_index[0] != edge_index[1]
        if bool(not_loop.all()):
            return full_index, alpha
        keep = torch.cat([not_loop, not_loop.new_ones(full_index.size(1) - num_edges)])
        return full_index[:, keep], alpha[keep]

    def _materialize_lin_edge(self, edge_attr: Tensor) -> None:
        """With ``edge_dim=-1``, give :attr:`lin_edge` its size from ``edge_attr`` (the
        fused and dense kernels read its weight directly, not through its forward, which is
        where PyG's lazy :class:`~torch_geometric.nn.dense.Linear` materialises)."""
        lin = self.lin_edge
        if lin is not None and is_uninitialized_parameter(lin.weight):
            lin(edge_attr[:0])  # the lazy pre-hook sizes and initialises the weight

    def explain_message(self, inputs: Tensor, dim_size: int | None) -> Tensor:
        """PyG's edge-mask step of explain mode, for this layer's edge layout.

        On ``edge_index`` input the messages are the input edges, input self loops included
        (masked), followed by the added self loops; so the explainer's mask, one entry per
        input edge, is extended by ones for the added loops (PyG's own version drops the
        input self loops first, as GATv2Conv removes them). Input self loops carry no
        message here, so their mask entries get no gradient, as in GATv2Conv.
        """
        edge_mask = self._edge_mask
        added = self._explain_added_loops
        num_messages = inputs.size(self.node_dim)
        if edge_mask is None or added is None or num_messages != edge_mask.size(0) + added:
            return super().explain_message(inputs, dim_size)
        if self._apply_sigmoid:
            edge_mask = edge_mask.sigmoid()
        if added:
            edge_mask = torch.cat([edge_mask, edge_mask.new_ones(added)])
        size = [1] * inputs.dim()
        size[self.node_dim] = -1
        return inputs * edge_mask.view(size)

    # ------------------------------------------------------------------------------------
    def _dense_layout(self, edge_index: Tensor, num_nodes: int) -> FullyConnectedLayout | None:
        """The batch's dense layout where the dense path is to run, else ``None``: fully
        connected, and inside :attr:`dense_min_elements`, :attr:`dense_max_padding` and
        :attr:`dense_max_nodes` (the first and last are decided before the detection)."""
        num_edges = edge_index.size(1)
        pairs = num_edges + (num_nodes if self.add_self_loops else 0)
        if pairs * self.heads * self.out_channels < self.dense_min_elements:
            return None
        limit = self.dense_max_nodes
        # Complete graphs of at most `limit` nodes have at most `limit - 1` edges per node.
        if limit is not None and num_edges > num_nodes * (limit - 1):
            return None
        layout = _cached_layout(edge_index, num_nodes, self.bucket_multiple)
        if layout is None:
            return None
        if limit is not None and layout.max_graph_size > limit:
            return None
        padding = self.dense_max_padding
        if padding is not None and layout.num_pairs > padding * max(pairs, 1):
            return None
        return layout

    def _needs_message_passing(self) -> bool:
        """Use PyG's ``edge_updater``/``propagate`` (with its hooks, explain mode and
        templates) instead of the fused kernels: while compiling (static graph, inductor
        fuses by itself), with hooks registered (e.g. ``AttentionExplainer``), in explain
        mode, or with decomposed layers."""
        return bool(
            tracing()
            or self.explain
            or self.decomposed_layers > 1
            or any(getattr(self, name) for name in PYG_HOOK_DICTS)
        )

    def _fused_alpha(
        self,
        x_l: Tensor,
        x_r: Tensor,
        edge_index: Tensor,
        edge_attr: Tensor | None,
        edge_weight: Tensor | None,
        keep: Tensor,
    ) -> Tensor:
        """``edge_update`` computed by the fused kernel: ``w · masked softmax(logits)``."""
        H, C = self.heads, self.out_channels
        w_edge = None
        if edge_attr is not None:
            assert self.lin_edge is not None
            w_edge = self.lin_edge.weight.t().reshape(edge_attr.size(1), H, C)
        logits = fused_gatv2_logits(
            x_r, x_l, edge_index, self.att.view(H, C), self.negative_slope, edge_attr, w_edge
        )
        alpha = masked_softmax(logits, keep, edge_index[1], x_r.size(0))
        alpha = F.dropout(alpha, p=self.dropout, training=self.training)
        if edge_weight is not None:
            alpha = alpha * edge_weight.view(-1, 1)
        return alpha

    def _project(
        self, x: Tensor | tuple[Tensor, Tensor | None]
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Source/target projections ``[N, H, C]`` and the residual term (or ``None``)."""
        H, C = self.heads, self.out_channels
        res: Tensor | None = None
        if isinstance(x, Tensor):
            if self.res is not None:
                res = self.res(x)
            x_l = self.lin_l(x).view(-1, H, C)
            x_r = x_l if self.share_weights else self.lin_r(x).view(-1, H, C)
        else:
            x_dst = x[1]
            if x_dst is None:
                raise ValueError("bipartite `x` needs target features: got x[1] = None")
            if self.res is not None:
                res = self.res(x_dst)
            x_l = self.lin_l(x[0]).view(-1, H, C)
            x_r = self.lin_r(x_dst).view(-1, H, C)
        return x_l, x_r, res

    def _adjacency_forward(
        self,
        x: Tensor | tuple[Tensor, Tensor | None],
        adj: Tensor | SparseTensor,
        edge_attr: Tensor | None,
        return_attention_weights: bool | None,
    ) -> Any:
        """GATv2Conv's computation for a ``SparseTensor`` / torch sparse adjacency.

        ``GATv2Conv.forward`` itself cannot be reused: it calls ``edge_updater`` without the
        ``edge_weight`` and ``keep`` arguments that this class's generated updater requires.
        Self loops are handled exactly as in GATv2Conv; every weight is 1.
        """
        H, C = self.heads, self.out_channels
        x_l, x_r, res = self._project(x)
        if self.add_self_loops:
            if isinstance(adj, SparseTensor):
                if self.edge_dim is not None:
                    raise NotImplementedError(
                        "The usage of 'edge_attr' and 'add_self_loops' simultaneously is "
                        "currently not yet supported for 'edge_index' in a 'SparseTensor' form"
                    )
                adj = torch_sparse.set_diag(adj)
            else:
                num_nodes = min(x_l.size(0), x_r.size(0))
                adj, edge_attr = remove_self_loops(adj, edge_attr)
                adj, edge_attr = add_self_loops(
                    adj, edge_attr, fill_value=self.fill_value, num_nodes=num_nodes
                )
        nnz = adj.nnz() if isinstance(adj, SparseTensor) else adj._nnz()
        keep = torch.ones(nnz, dtype=torch.bool, device=x_l.device)
        # Explicit ones: with `None`, PyG's collect would use the adjacency's values as
        # weights (GATv2Conv ignores them; `add_self_loops` may even fill them with 0).
        ones = x_l.new_ones(nnz)
        alpha = self.edge_updater(
            adj, x=(x_l, x_r), edge_attr=edge_attr, edge_weight=ones, keep=keep
        )
        out = self.propagate(adj, x=(x_l, x_r), alpha=alpha)
        out = out.reshape(-1, H * C) if self.concat else out.mean(dim=1)
        if res is not None:
            out = out + res
        if self.bias is not None:
            out = out + self.bias
        if return_attention_weights:
            if isinstance(adj, SparseTensor):
                return out, adj.set_value(alpha, layout="coo")
            return out, (set_sparse_value(adj, alpha), alpha)
        return out

    def _check_features(self, x: Tensor | tuple[Tensor, Tensor | None]) -> tuple[torch.dtype, ...]:
        """Type, meta, device and dtype checks of the node features (named ``x``, or
        ``x[0]``/``x[1]`` for a bipartite pair); returns the dtypes inputs may have."""
        if isinstance(x, (tuple, list)):
            if len(x) != 2:
                raise ValueError(f"`x` must be a tensor or a (source, target) pair, got {len(x)}")
            named = [("x[0]", check_tensor("x[0]", x[0]))]
            if x[1] is not None:
                named.append(("x[1]", check_tensor("x[1]", x[1])))
        else:
            named = [("x", check_tensor("x", x))]
        dtype, device = self.att.dtype, self.att.device
        allowed = allowed_dtypes(dtype, device)
        for name, t in named:
            check_not_meta(name, t)
            check_device(name, t, device, "the device of the layer's parameters")
            check_dtype(name, t, allowed, "the dtype of the layer's parameters")
        return allowed

    def _check_inputs(
        self,
        x: Tensor | tuple[Tensor, Tensor | None],
        edge_index: Tensor,
        edge_attr: Tensor | None,
        edge_weight: Tensor | None,
    ) -> None:
        # Type, meta, device and dtype first: every path then refuses the same inputs with
        # the same message, before any check reads values.
        allowed = self._check_features(x)
        device = self.att.device
        where = "the device of the layer's parameters"
        check_tensor("edge_index", edge_index)
        check_not_meta("edge_index", edge_index)
        check_device("edge_index", edge_index, device, where)
        for name, value in (("edge_attr", edge_attr), ("edge_weight", edge_weight)):
            if value is None:
                continue
            check_tensor(name, value)
            check_not_meta(name, value)
            check_device(name, value, device, where)
        x_src = x if isinstance(x, Tensor) else x[0]
        if x_src.dim() != 2:
            raise ValueError(f"`x` must be 2-D [num_nodes, in_channels], got {list(x_src.shape)}")
        if edge_index.dim() != 2 or edge_index.size(0) != 2:
            raise ValueError(f"`edge_index` must have shape [2, E], got {list(edge_index.shape)}")
        if edge_index.dtype != torch.long:
            raise ValueError(f"`edge_index` must be a long tensor, got {edge_index.dtype}")
        num_edges = edge_index.size(1)
        if edge_attr is not None:
            if edge_attr.size(0) != num_edges or edge_attr.dim() > 2:
                raise ValueError(
                    f"`edge_attr` must have shape [E={num_edges}, D] or [E], "
                    f"got {list(edge_attr.shape)}"
                )
            if self.lin_edge is None:
                raise ValueError("`edge_attr` was given but the layer has `edge_dim=None`")
            check_dtype("edge_attr", edge_attr, allowed, "the dtype of the layer's parameters")
            check_finite("edge_attr", edge_attr)
        if edge_weight is not None:
            if edge_weight.dim() != 1 or edge_weight.numel() != num_edges:
                raise ValueError(
                    f"`edge_weight` must have shape [E={num_edges}], got {list(edge_weight.shape)}"
                )
            if not edge_weight.is_floating_point():
                raise ValueError(f"`edge_weight` must be floating point, got {edge_weight.dtype}")
            check_dtype("edge_weight", edge_weight, allowed, "the dtype of the layer's parameters")
            check_finite("edge_weight", edge_weight)
            check_range("edge_weight", edge_weight, 0.0, None)
        check_finite("x", x_src)
        if not tracing() and num_edges > 0:
            num_src = x_src.size(0)
            num_dst = num_src if isinstance(x, Tensor) or x[1] is None else x[1].size(0)
            lo, hi = int(edge_index.min()), edge_index.max(dim=1).values.tolist()
            if lo < 0 or hi[0] >= num_src or hi[1] >= num_dst:
                raise ValueError(
                    f"`edge_index` refers to nodes outside [0, {num_src}) x [0, {num_dst}): "
                    f"min {lo}, max {hi}"
                )

    def _loop_attr(
        self, edge_index: Tensor, edge_attr: Tensor, keep: Tensor, num_nodes: int
    ) -> Tensor:
        """Self-loop features from the kept (positive-weight, non-loop) incoming edges."""
        fill = self.fill_value
        shape = (num_nodes, edge_attr.size(1))
        if fill is None:  # as torch_geometric.utils.add_self_loops: all-ones features
            return edge_attr.new_ones(shape)
        if isinstance(fill, (int, float)):
            return edge_attr.new_full(shape, float(fill))
        if isinstance(fill, Tensor):
            loop = fill.to(edge_attr.device, edge_attr.dtype)
            if loop.dim() != edge_attr.dim():
                loop = loop.unsqueeze(0)
            return loop.expand(shape).contiguous()
        dst = edge_index[1]
        k = keep.view(-1, 1)
        if fill in ("add", "sum", "mean"):
            total = scatter(edge_attr * k, dst, 0, num_nodes, reduce="sum")
            if fill != "mean":
                return total
            count = scatter(k.to(edge_attr.dtype), dst, 0, num_nodes, reduce="sum")
            return total / count.clamp_min(1.0)
        count = scatter(k.to(edge_attr.dtype), dst, 0, num_nodes, reduce="sum")
        if fill == "mul":
            src = torch.where(k, edge_attr, torch.ones_like(edge_attr))
            out = scatter(src, dst, 0, num_nodes, reduce="mul")
        else:
            big = torch.finfo(edge_attr.dtype).max
            pad = torch.full_like(edge_attr, -big if fill == "max" else big)
            out = scatter(torch.where(k, edge_attr, pad), dst, 0, num_nodes, reduce=fill)
        return torch.where(count > 0, out, torch.zeros_like(out))

    def _with_loops(self, edge_index: Tensor, num_nodes: int) -> Tensor:
        if not self.add_self_loops:
            return edge_index
        loops = torch.arange(num_nodes, device=edge_index.device).view(1, -1).repeat(2, 1)
        return torch.cat([edge_index, loops], dim=1)

    def _prepare_edges(
        self,
        edge_index: Tensor,
        edge_attr: Tensor | None,
        edge_weight: Tensor | None,
        num_nodes: int,
    ) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor]:
        """Append self loops (weight 1) and build the keep mask; shapes stay static."""
        keep = torch.ones(edge_index.size(1), dtype=torch.bool, device=edge_index.device)
        if edge_weight is not None:
            keep = edge_weight > 0
        if not self.add_self_loops:
            return edge_index, edge_attr, edge_weight, keep
        keep = keep & (edge_index[0] != edge_index[1])
        full_index = self._with_loops(edge_index, num_nodes)
        loop_keep = torch.ones(num_nodes, dtype=torch.bool, device=keep.device)
        if edge_attr is not None:
            loop_attr = self._loop_attr(edge_index, edge_attr, keep, num_nodes)
            edge_attr = torch.cat([edge_attr, loop_attr], dim=0)
        if edge_weight is not None:
            edge_weight = torch.cat([edge_weight, edge_weight.new_ones(num_nodes)])
        return full_index, edge_attr, edge_weight, torch.cat([keep, loop_keep])

    def edge_update(
        self,
        x_j: Tensor,
        x_i: Tensor,
        edge_attr: Tensor | None,
        edge_weight: Tensor | None,
        keep: Tensor,
        index: Tensor,
        ptr: Tensor | None,
        dim_size: int | None,
    ) -> Tensor:
        x = x_i + x_j
        if edge_attr is not None:
            assert self.lin_edge is not None
            x = x + self.lin_edge(edge_attr).view(-1, self.heads, self.out_channels)
        x = F.leaky_relu(x, self.negative_slope)
        logits = (x * self.att).sum(dim=-1)
        alpha = masked_softmax(logits, keep, index, dim_size)
        alpha = F.dropout(alpha, p=self.dropout, training=self.training)
        if edge_weight is not None:
            alpha = alpha * edge_weight.view(-1, 1)
        return alpha

    def message(self, x_j: Tensor, alpha: Tensor) -> Tensor:
        return x_j * alpha.unsqueeze(-1)

    # ------------------------------------------------------------------------------------
    def _dense_forward(
        self,
        x_l: Tensor,
        x_r: Tensor,
        edge_index: Tensor,
        edge_attr: Tensor | None,
        edge_weight: Tensor | None,
        layout: FullyConnectedLayout,
        return_attention_weights: bool | None,
    ) -> tuple[Tensor, Tensor | None]:
        num_nodes, H, C = x_l.size(0), self.heads, self.out_channels
        keep = torch.ones(edge_index.size(1), dtype=torch.bool, device=x_l.device)
        if edge_weight is not None:
            keep = edge_weight > 0
        loop_attr = None
        if edge_attr is not None and self.add_self_loops:
            loop_attr = self._loop_attr(edge_index, edge_attr, keep, num_nodes)
        pad_l = torch.cat([x_l.reshape(num_nodes, H * C), x_l.new_zeros(1, H * C)])
        pad_r = pad_l if x_r is x_l else torch.cat([x_r.reshape(num_nodes, H * C), pad_l[-1:]])
        out = x_l.new_zeros(num_nodes, H, C)
        alpha_out: Tensor | None = None
        if return_attention_weights:
            alpha_out = x_l.new_zeros(
                edge_index.size(1) + (num_nodes if self.add_self_loops else 0), H
            )
        for bucket in layout.buckets:
            out_b, alpha_b = self._dense_bucket(
                bucket, pad_l, pad_r, edge_attr, loop_attr, edge_weight, keep
            )
            node_ids = bucket.node_index.view(bucket.valid.shape)[bucket.valid]
            out = out.index_copy(0, node_ids, out_b[bucket.valid])
            if alpha_out is not None:
                flat = alpha_b.reshape(-1, H)
                alpha_out = alpha_out.index_copy(0, bucket.edge_id, flat[bucket.edge_slot])
                if self.add_self_loops:
                    n = bucket.size
                    diag = torch.arange(n, device=flat.device) * (n + 1)
                    diag = (
                        torch.arange(bucket.num_graphs, device=flat.device).view(-1, 1) * n * n
                        + diag.view(1, -1)
                    )[bucket.valid]
                    alpha_out = alpha_out.index_copy(0, edge_index.size(1) + node_ids, flat[diag])
        return out, alpha_out

    def _dense_bucket(
        self,
        bucket: DenseBucket,
        pad_l: Tensor,
        pad_r: Tensor,
        edge_attr: Tensor | None,
        loop_attr: Tensor | None,
        edge_weight: Tensor | None,
        keep: Tensor,
    ) -> tuple[Tensor, Tensor]:
        G, n, H, C = bucket.num_graphs, bucket.size, self.heads, self.out_channels
        device = pad_l.device
        xl = pad_l.index_select(0, bucket.node_index).view(G, n, H, C)
        xr = pad_r.index_select(0, bucket.node_index).view(G, n, H, C)
        # Dense weights w[g, i, j] of the edge j -> i; 0 where there is no kept edge.
        flat_keep = torch.zeros(G * n * n, dtype=torch.bool, device=device)
        flat_keep[bucket.edge_slot] = keep[bucket.edge_id]
        weight: Tensor | None = None
        if edge_weight is not None:
            weight = edge_weight.new_zeros(G * n * n)
            weight[bucket.edge_slot] = edge_weight[bucket.edge_id]
            weight = weight.view(G, n, n)
        mask = flat_keep.view(G, n, n)
        if self.add_self_loops:
            eye = torch.eye(n, dtype=torch.bool, device=device).unsqueeze(0)
            diag = eye & bucket.valid.unsqueeze(-1)
            mask = mask | diag
            if weight is not None:
                weight = torch.where(diag, torch.ones_like(weight), weight)
        dense_attr: Tensor | None = None
        w_edge: Tensor | None = None
        if edge_attr is not None:
            assert self.lin_edge is not None
            dim = edge_attr.size(1)
            dense_attr = edge_attr.new_zeros(G * n * n, dim)
            dense_attr[bucket.edge_slot] = edge_attr[bucket.edge_id]
            dense_attr = dense_attr.view(G, n, n, dim)
            if loop_attr is not None:
                pad = torch.cat([loop_attr, loop_attr.new_zeros(1, dim)])
                idx = torch.arange(n, device=device)
                dense_attr[:, idx, idx] = pad.index_select(0, bucket.node_index).view(G, n, dim)
            w_edge = self.lin_edge.weight.t().reshape(dim, H, C)
        logits = dense_gatv2_logits(
            xr, xl, self.att.view(H, C), self.negative_slope, dense_attr, w_edge
        )
        alpha = _dense_masked_softmax(logits, mask)
        alpha = F.dropout(alpha, p=self.dropout, training=self.training)
        if weight is not None:
            alpha = alpha * weight.unsqueeze(-1)
        out = torch.einsum("gijh,gjhc->gihc", alpha, xl)
        return out, alpha

    def __repr__(self) -> str:
        """PyG's convention, as GATv2Conv: ``SparseGATv2(8, 32, heads=2)``; settings that
        differ from their defaults follow (``..., edge_dim=1, residual=True``)."""
        defaults = {
            "concat": True,
            "add_self_loops": True,
            "edge_dim": None,
            "share_weights": False,
            "residual": False,
            "fast_path": True,
        }
        extra = "".join(
            f", {name}={getattr(self, name)!r}"
            for name, default in defaults.items()
            if getattr(self, name) != default
        )
        return (
            f"{self.__class__.__name__}({self.in_channels}, {self.out_channels}, "
            f"heads={self.heads}{extra})"
        )


def masked_softmax(src: Tensor, keep: Tensor, index: Tensor, num_nodes: int | None) -> Tensor:
    r"""Softmax of ``src [E, H]`` over the edges of each target in ``index``, restricted to
    edges with ``keep`` (others get exactly 0 and do not enter the denominator).

    .. math::
        \alpha_e = \frac{\mathbb{1}[\mathrm{keep}_e] \exp(s_e - m_{i})}
        {\sum_{e' \to i} \mathbb{1}[\mathrm{keep}_{e'}] \exp(s_{e'} - m_{i})},
        \qquad m_i = \max_{e' \to i,\ \mathrm{keep}_{e'}} s_{e'}

    A target with no kept edge gets all-zero coefficients (no NaN, also in backward).
    """
    k = keep.view(-1, 1)
    lowest = torch.finfo(src.dtype).min
    src_max = scatter(src.detach().masked_fill(~k, lowest), index, 0, num_nodes, reduce="max")
    shifted = (src - src_max.index_select(0, index)).masked_fill(~k, 0.0)
    ex = shifted.exp() * k
    denom = scatter(ex, index, 0, num_nodes, reduce="sum")
    return ex / (denom.index_select(0, index) + 1e-16)


def _dense_masked_softmax(logits: Tensor, mask: Tensor) -> Tensor:
    """Softmax over dim 2 (sources j) of ``logits [G, i, j, H]``, restricted to ``mask``."""
    k = mask.unsqueeze(-1)
    lowest = torch.finfo(logits.dtype).min
    row_max = logits.detach().masked_fill(~k, lowest).amax(dim=2, keepdim=True)
    ex = (logits - row_max).masked_fill(~k, 0.0).exp() * k
    return ex / (ex.sum(dim=2, keepdim=True) + 1e-16)


#: The last detected layout: consecutive layers on the same ``edge_index`` (the SIR
#: encoder's two SparseGATv2 blocks) detect it once. One entry, keyed on the content of
#: ``edge_index`` (a private copy, compared in full on every lookup), the node count and
#: the bucket multiple. Pointer and version counter are not enough: a write through memory
#: shared with numpy (``torch.from_numpy``) bumps neither, and the layout would go stale.
_LAST_LAYOUT: list[Any] = [None]


def _cached_layout(
    edge_index: Tensor, num_nodes: int, bucket_multiple: int
) -> FullyConnectedLayout | None:
    if tracing():
        return fully_connected_layout(edge_index, num_nodes, bucket_multiple)
    entry = _LAST_LAYOUT[0]
    if entry is not None:
        copy, last_nodes, last_multiple, layout = entry
        if (
            last_nodes == num_nodes
            and last_multiple == bucket_multiple
            and copy.shape == edge_index.shape
            and copy.device == edge_index.device
            and torch.equal(copy, edge_index)
        ):
            return cast(FullyConnectedLayout | None, layout)
    layout = fully_connected_layout(edge_index, num_nodes, bucket_multiple)
    _LAST_LAYOUT[0] = (edge_index.clone(), num_nodes, bucket_multiple, layout)
    return layout
