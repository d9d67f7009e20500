"""Several observation encoders side by side: their tokens concatenated (``image_pointcloud``).

The paper's "Image + Point Clouds" baseline feeds the image tokens (one per view) and the
point-cloud patch tokens into the same action model; the policy builder composes
:class:`~sir_pyg.policies.image_observation_encoder.ImageObservationEncoder` and
:class:`~sir_pyg.policies.point_cloud_observation_encoder.PointCloudObservationEncoder`
with this module.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.data import Batch

from sir_pyg.nn.node_mask import NodeMask
from sir_pyg.policies.base import ObsBatch, ObservationEncoder, ObservationEncoding

__all__ = ["ConcatObservationEncoder"]


class ConcatObservationEncoder(ObservationEncoder):
    r"""Runs every encoder on the same batch and goal and concatenates their tokens in the
    given order:

    .. math::
        \mathbf{T} = [\mathbf{T}^{(1)} \,\|\, \cdots \,\|\, \mathbf{T}^{(E)}] \in
            \mathbb{R}^{B \times \sum_e S_e \times D}, \qquad
        \mathcal{L}_\text{aux} = \sum_e \mathcal{L}^{(e)}_\text{aux}

    All encoders must have the same :obj:`out_channels`. Logged losses are prefixed with the
    encoder's position (``"0/hist"``); node masks and graphs are merged (their view names
    must not collide).

    Args:
        encoders (list[ObservationEncoder]): At least one encoder.

    Shapes:
        - **input:** whatever batch fields the encoders read, goal :math:`(B, G)`
        - **output:** tokens :math:`(B, \sum_e S_e, D)`
    """

    def __init__(self, encoders: Sequence[ObservationEncoder]) -> None:
        super().__init__()
        encoders = list(encoders)
        if not encoders:
            raise ValueError("ConcatObservationEncoder needs at least one encoder")
        for i, enc in enumerate(encoders):
            if not isinstance(enc, ObservationEncoder):
                raise TypeError(
                    f"`encoders[{i}]` must be an ObservationEncoder, got {type(enc).__name__}"
                )
        widths = [enc.out_channels for enc in encoders]
        if len(set(widths)) != 1:
            names = [type(e).__name__ for e in encoders]
            raise ValueError(
                f"the encoders' token widths differ: {dict(zip(names, widths))}; "
                "give them the same `out_channels`"
            )
        self.encoders = nn.ModuleList(encoders)
        self.out_channels = widths[0]
        self.num_tokens = sum(enc.num_tokens for enc in encoders)

    def forward(
        self, obs: ObsBatch | dict[str, Any], goal: Tensor, losses: bool = True
    ) -> ObservationEncoding:
        tokens: list[Tensor] = []
        aux: Tensor | None = None
        named: dict[str, Tensor] = {}
        masks: dict[str, NodeMask] = {}
        graphs: dict[str, Batch] = {}
        for i, enc in enumerate(self.encoders):
            out = enc(obs, goal, losses)
            if tokens and out.tokens.shape[0] != tokens[0].shape[0]:
                raise ValueError(
                    f"encoder {i} ({type(enc).__name__}) gave {out.tokens.shape[0]} samples, "
                    f"encoder 0 gave {tokens[0].shape[0]}"
                )
            tokens.append(out.tokens)
            aux = out.aux_loss if aux is None else aux + out.aux_loss
            named.update({f"{i}/{k}": v for k, v in out.losses.items()})
            clash = sorted(set(masks) & set(out.node_masks))
            if clash:
                raise ValueError(f"encoder {i} repeats node-mask views {clash}")
            masks.update(out.node_masks)
            graphs.update(out.graphs)
        assert aux is not None
        return ObservationEncoding(
            tokens=torch.cat(tokens, dim=1),
            aux_loss=aux,
            losses=named,
            node_masks=masks,
            graphs=graphs,
        )

    def __repr__(self) -> str:
        inner = ", ".join(repr(e) for e in self.encoders)
        return f"{self.__class__.__name__}([{inner}])"
