"""Scene-graph observation encoder: one :class:`SceneGraphEncoder` embedding per view."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.data import Batch

from sir_pyg import constants as c
from sir_pyg.nn.node_mask import NodeMask
from sir_pyg.nn.scene_graph_encoder import SceneGraphEncoder, SceneGraphEncoding
from sir_pyg.policies.base import ObsBatch, ObservationEncoder, ObservationEncoding


class GraphObservationEncoder(ObservationEncoder):
    r"""Embeds the scene graph of each view (Split-View) or one Fusion Graph with the SIR
    module (:class:`~sir_pyg.nn.SceneGraphEncoder`: goal-conditioned node scoring,
    sparsification, two SparseGATv2 layers, weighted mean pool), giving one condition
    token per view:

    .. math::
        \mathbf{z}_v = \mathrm{SIR}_v(\mathcal{G}_v, \mathbf{g}), \qquad
        \mathcal{L}_\text{aux} = \tfrac{1}{V}\sum_v \mathcal{L}^{(v)}_\text{hist}
        + \mathcal{L}^{(v)}_\text{L1}

    The node masks of every view are returned in the :class:`ObservationEncoding`, so the
    explainer needs no recomputation.

    Args:
        in_channels (int): Node feature size.
        goal_channels (int): Goal embedding size.
        views (list[str]): View names in token order (``["fusion"]`` for a Fusion Graph).
        edge_dim (int, optional): Edge feature size. (default: ``1``)
        shared (bool, optional): One encoder for all views (``False``: one per view).
            (default: ``True``)
        **encoder_kwargs: :class:`SceneGraphEncoder` arguments (``variant``, ``k``,
            ``hidden_channels``, ``out_channels``, ...).

    Shapes:
        - **input:** a ``dict`` view → ``Batch`` (or one ``Batch`` for a single view),
          goal :math:`(B, G)`
        - **output:** tokens :math:`(B, V, \text{out})`
    """

    def __init__(
        self,
        in_channels: int,
        goal_channels: int,
        views: list[str],
        edge_dim: int = 1,
        shared: bool = True,
        **encoder_kwargs: Any,
    ) -> None:
        super().__init__()
        if not views:
            raise ValueError("GraphObservationEncoder: `views` is empty")
        self.views = list(views)
        self.shared = shared

        def make() -> SceneGraphEncoder:
            try:
                return SceneGraphEncoder(
                    in_channels, goal_channels, edge_dim=edge_dim or None, **encoder_kwargs
                )
            except TypeError as err:
                raise TypeError(f"graph encoder settings: {err}") from err

        if shared:
            enc = make()
            self.encoders = nn.ModuleDict({v: enc for v in self.views})
        else:
            self.encoders = nn.ModuleDict({v: make() for v in self.views})
        first = self.encoders[self.views[0]]
        assert isinstance(first, SceneGraphEncoder)
        self.variant = first.variant
        self.out_channels = first.out_channels
        self.num_tokens = len(self.views)
        self.in_channels = in_channels

    def _views(self, obs: ObsBatch) -> dict[str, Batch]:
        if isinstance(obs, dict):
            missing = [v for v in self.views if v not in obs]
            if missing:
                raise KeyError(
                    f"the batch has views {sorted(obs)}; the graph encoder needs {missing}"
                )
            return {v: obs[v] for v in self.views}
        if len(self.views) != 1:
            raise ValueError(f"a single graph batch was given; the encoder expects {self.views}")
        return {self.views[0]: obs}

    def _check_view(self, view: str, data: Batch) -> None:
        x = data[c.X]
        if x.size(-1) != self.in_channels:
            raise ValueError(
                f"view {view!r}: node features have {x.size(-1)} channels, the model was "
                f"built for {self.in_channels} (data and model configs disagree)"
            )
        if self.variant == c.VARIANT_SIR and (c.RELEVANT not in data or c.K not in data):
            raise ValueError(
                f"view {view!r}: variant 'sir' needs `relevant` and `k` in the scene graphs"
            )

    def forward(self, obs: ObsBatch, goal: Tensor, losses: bool = True) -> ObservationEncoding:
        """Tokens, node masks and (``losses=True``) the per-view auxiliary losses."""
        graphs = self._views(obs)
        for view, data in graphs.items():
            self._check_view(view, data)
        outs: dict[str, SceneGraphEncoding] | None = None
        if self.shared and len(graphs) > 1 and _stackable(graphs.values()):
            try:
                outs = self._forward_stacked(graphs, goal, losses)
            except ValueError:
                outs = None  # encoded per view below, for an error that names the view
        if outs is None:
            outs = {
                view: self.encoders[view](
                    data[c.X],
                    data[c.EDGE_INDEX],
                    _batch_vector(data),
                    goal,
                    edge_attr=data.get(c.EDGE_ATTR),
                    k=data.get(c.K),
                    relevant=data.get(c.RELEVANT),
                    compute_losses=losses,
                )
                for view, data in graphs.items()
            }
        tokens, masks, named = [], {}, {}
        aux = goal.new_zeros(())
        for view, out in outs.items():
            tokens.append(out.embedding)
            masks[view] = out.node_mask
            aux = aux + out.aux_loss / len(graphs)
            for name, value in out.losses.items():
                named[f"{name}/{view}"] = value
        return ObservationEncoding(
            tokens=torch.stack(tokens, dim=1),
            aux_loss=aux,
            losses=named,
            node_masks=masks,
            graphs=graphs,
        )

    def _forward_stacked(
        self, graphs: dict[str, Batch], goal: Tensor, losses: bool = True
    ) -> dict[str, SceneGraphEncoding]:
        """The shared encoder once over the graphs of every view (view-major: graph
        ``v·B + b``), then split back per view; each view's losses are its own, as in
        one call per view (equal outputs, one set of kernel launches instead of ``V``)."""
        encoder = self.encoders[self.views[0]]
        assert isinstance(encoder, SceneGraphEncoder)
        b = goal.size(0)
        datas = list(graphs.values())
        for view, data in graphs.items():
            n = getattr(data, "num_graphs", 1)
            if n != b:
                raise ValueError(f"view {view!r} has {n} graphs but the goal has {b} rows")
        sizes = [int(d[c.X].size(0)) for d in datas]
        offsets = [0]
        for n in sizes[:-1]:
            offsets.append(offsets[-1] + n)
        x = torch.cat([d[c.X] for d in datas])
        edge_index = torch.cat([d[c.EDGE_INDEX] + o for d, o in zip(datas, offsets)], dim=1)
        batch = torch.cat([_batch_vector(d) + v * b for v, d in enumerate(datas)])
        edge_attr = _cat_optional([d.get(c.EDGE_ATTR) for d in datas])
        k = _cat_optional([d.get(c.K) for d in datas])
        relevant = _cat_optional([d.get(c.RELEVANT) for d in datas])
        out = encoder(
            x,
            edge_index,
            batch,
            goal.repeat(len(datas), 1),
            edge_attr=edge_attr,
            k=k,
            relevant=relevant,
            compute_losses=False,
        )
        m = out.node_mask
        outs: dict[str, SceneGraphEncoding] = {}
        for v, (view, data) in enumerate(graphs.items()):
            nodes = slice(offsets[v], offsets[v] + sizes[v])
            rows = slice(v * b, (v + 1) * b)
            mask = NodeMask(
                score=m.score[nodes],
                weight=m.weight[nodes],
                mask=m.mask[nodes],
                k=m.k[rows],
                batch=m.batch[nodes] - v * b,
            )
            if losses:
                view_losses, view_aux = encoder.auxiliary_losses(mask, data.get(c.RELEVANT))
            else:
                view_losses, view_aux = {}, x.new_zeros(())
            outs[view] = SceneGraphEncoding(
                out.embedding[rows], out.node_embedding[nodes], mask, view_losses, view_aux
            )
        return outs

    def compile_for_inference(self, **options: Any) -> bool:
        """Compile each (distinct) view encoder for inference
        (:meth:`SceneGraphEncoder.compile_for_inference`); returns whether any is."""
        compiled = False
        for encoder in {id(e): e for e in self.encoders.values()}.values():
            assert isinstance(encoder, SceneGraphEncoder)
            compiled = encoder.compile_for_inference(**options) or compiled
        return compiled

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}({self.in_channels}, views={self.views}, "
            f"variant={self.variant!r}, shared={self.shared}, out={self.out_channels})"
        )


def _batch_vector(data: Batch) -> Tensor:
    batch = data.batch
    if batch is None:
        x = data[c.X]
        return x.new_zeros(x.size(0), dtype=torch.long)
    return batch


def _stackable(datas: Any) -> bool:
    """Whether the views' optional fields are all present or all absent (one call over
    all views needs them aligned); otherwise the views are encoded one by one."""
    datas = list(datas)
    return all(
        len({d.get(key) is None for d in datas}) == 1 for key in (c.EDGE_ATTR, c.K, c.RELEVANT)
    )


def _cat_optional(parts: list[Tensor | None]) -> Tensor | None:
    if any(p is None for p in parts):
        return None
    return torch.cat(parts)  # type: ignore[arg-type]
