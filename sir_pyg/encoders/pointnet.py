"""The point-cloud encoder: a PointNet pre-trained to reconstruct object point clouds.

Paper: *"the Point-Cloud-Feature is embedded using a pre-trained PointNet architecture. This
network was trained on an object point cloud reconstruction task, using a Chamfer distance
loss."* :class:`PointAutoencoder` does that pre-training with
:func:`~sir_pyg.encoders.chamfer_distance`; afterwards :class:`PointNetEncoder` is used frozen.

Every point set is expected in its object's own frame: the caller subtracts the centroid of
the object's (real) points, e.g. with :func:`center_points`, both when pre-training and when
computing node features, so the embedding describes shape and extent, not position (the
position reaches the graph through the box coordinates and edge distances).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch import Tensor, nn

from sir_pyg.encoders._registry import build_module, module_spec, register_encoder
from sir_pyg.encoders._utils import (
    check_point_mask,
    check_points,
    check_positive_int,
    check_widths,
)
from sir_pyg.encoders.chamfer import chamfer_distance
from sir_pyg.nn._validation import check_finite, check_shape

__all__ = ["PointAutoencoder", "PointNetDecoder", "PointNetEncoder", "center_points"]


def _mlp(in_channels: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_channels, width), nn.ReLU(inplace=True)]
        in_channels = width
    return nn.Sequential(*layers)


def center_points(points: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    r"""Subtract each set's centroid (over its real points) from its points.

    Args:
        points (torch.Tensor): :math:`(B, P, D)` point sets.
        mask (torch.Tensor, optional): :math:`(B, P)` bool, True = real point; padded points
            come back as 0. (default: :obj:`None`)

    Returns:
        (torch.Tensor, torch.Tensor): the centred points :math:`(B, P, D)` and the centroids
        :math:`(B, D)`.
    """
    check_points("points", points, None)
    mask = check_point_mask("mask", mask, points)
    if mask is None:
        centroid = points.mean(1)
        return points - centroid.unsqueeze(1), centroid
    keep = mask.unsqueeze(-1)
    points = points.masked_fill(~keep, 0.0)
    centroid = points.sum(1) / mask.sum(1, keepdim=True).to(points.dtype)
    return (points - centroid.unsqueeze(1)).masked_fill(~keep, 0.0), centroid


@register_encoder
class PointNetEncoder(nn.Module):
    r"""The PointNet encoder from `"PointNet: Deep Learning on Point Sets for 3D
    Classification and Segmentation" <https://arxiv.org/abs/1612.00593>`_ (without the input
    and feature transform nets): a shared per-point MLP, a max pool over the points and a
    linear map to the embedding,

    .. math::
        \mathbf{z} = \mathbf{W} \max_{i \in \mathcal{P}} \mathrm{MLP}(\mathbf{p}_i)
            + \mathbf{b},

    so the embedding is invariant to the order of the points, and with a mask it ignores
    padded points. There is no BatchNorm: the embedding of a set never depends on the other
    sets in the batch, in training mode too. Points should be centred by the caller (see
    :func:`center_points`).

    Args:
        in_channels (int, optional): Coordinates (and extra features) per point.
            (default: :obj:`3`)
        embedding_dim (int, optional): Size of the output embedding. (default: :obj:`64`)
        hidden (Sequence[int], optional): Widths of the shared per-point MLP (each layer is
            Linear + ReLU). (default: :obj:`(64, 128, 256)`)

    Shapes:
        - **input:** points :math:`(B, P, \text{in\_channels})`, optional mask
          :math:`(B, P)` bool (True = real point, at least one per set)
        - **output:** embeddings :math:`(B, \text{embedding\_dim})`
    """

    def __init__(
        self,
        in_channels: int = 3,
        embedding_dim: int = 64,
        hidden: Sequence[int] = (64, 128, 256),
    ) -> None:
        super().__init__()
        self.in_channels = check_positive_int("in_channels", in_channels)
        self.embedding_dim = check_positive_int("embedding_dim", embedding_dim)
        self.hidden = check_widths("hidden", hidden)
        self.point_mlp = _mlp(in_channels, self.hidden)
        self.fc = nn.Linear(self.hidden[-1], embedding_dim)

    def reset_parameters(self) -> None:
        r"""Resets all learnable parameters of the module."""
        for module in self.point_mlp:
            if isinstance(module, nn.Linear):
                module.reset_parameters()
        self.fc.reset_parameters()

    def config(self) -> dict[str, Any]:
        r"""The constructor arguments, so :func:`~sir_pyg.encoders.load_encoder` can rebuild it."""
        return {
            "in_channels": self.in_channels,
            "embedding_dim": self.embedding_dim,
            "hidden": list(self.hidden),
        }

    def forward(self, points: Tensor, mask: Tensor | None = None) -> Tensor:
        r"""Embed a batch of point sets.

        Args:
            points (torch.Tensor): ``[B, P, in_channels]``, centred per set.
            mask (torch.Tensor, optional): ``[B, P]`` bool, True = real point. Padded points
                may hold any value. (default: :obj:`None`)

        Returns:
            torch.Tensor: ``[B, embedding_dim]``.
        """
        check_points("points", points, self.in_channels)
        mask = check_point_mask("mask", mask, points)
        if mask is not None:
            points = points.masked_fill(~mask.unsqueeze(-1), 0.0)
        check_finite("points", points)
        h = self.point_mlp(points)  # [B, P, H]
        if mask is not None:
            h = h.masked_fill(~mask.unsqueeze(-1), float("-inf"))
        return self.fc(h.amax(dim=1))

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(in_channels={self.in_channels}, "
            f"embedding_dim={self.embedding_dim}, hidden={self.hidden})"
        )


@register_encoder
class PointNetDecoder(nn.Module):
    r"""Decodes a point-cloud embedding to a fixed number of points with an MLP,

    .. math::
        \hat{P} = \mathrm{reshape}_{(N, D)}\big(\mathbf{W}\,\mathrm{MLP}(\mathbf{z})
            + \mathbf{b}\big),

    the fully connected decoder of point-cloud autoencoders (Achlioptas et al., 2018).

    Args:
        embedding_dim (int): Size of the embedding to decode.
        num_points (int, optional): Number :math:`N` of output points. (default: :obj:`256`)
        hidden (Sequence[int], optional): Hidden widths (Linear + ReLU each).
            (default: :obj:`(256, 256)`)
        out_channels (int, optional): Coordinates :math:`D` per point. (default: :obj:`3`)

    Shapes:
        - **input:** embeddings :math:`(B, \text{embedding\_dim})`
        - **output:** points :math:`(B, N, D)`
    """

    def __init__(
        self,
        embedding_dim: int,
        num_points: int = 256,
        hidden: Sequence[int] = (256, 256),
        out_channels: int = 3,
    ) -> None:
        super().__init__()
        self.embedding_dim = check_positive_int("embedding_dim", embedding_dim)
        self.num_points = check_positive_int("num_points", num_points)
        self.hidden = check_widths("hidden", hidden)
        self.out_channels = check_positive_int("out_channels", out_channels)
        self.mlp = _mlp(embedding_dim, self.hidden)
        self.fc = nn.Linear(self.hidden[-1], num_points * out_channels)

    def reset_parameters(self) -> None:
        r"""Resets all learnable parameters of the module."""
        for module in self.mlp:
            if isinstance(module, nn.Linear):
                module.reset_parameters()
        self.fc.reset_parameters()

    def config(self) -> dict[str, Any]:
        r"""The constructor arguments, so :func:`~sir_pyg.encoders.load_encoder` can rebuild it."""
        return {
            "embedding_dim": self.embedding_dim,
            "num_points": self.num_points,
            "hidden": list(self.hidden),
            "out_channels": self.out_channels,
        }

    def forward(self, embedding: Tensor) -> Tensor:
        r"""Decode embeddings ``[B, embedding_dim]`` to points ``[B, num_points, D]``."""
        check_shape("embedding", embedding, (None, self.embedding_dim))
        out = self.fc(self.mlp(embedding))
        return out.view(-1, self.num_points, self.out_channels)

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(embedding_dim={self.embedding_dim}, "
            f"num_points={self.num_points}, hidden={self.hidden}, "
            f"out_channels={self.out_channels})"
        )


@register_encoder
class PointAutoencoder(nn.Module):
    r"""A :class:`PointNetEncoder` and a :class:`PointNetDecoder` trained together with the
    Chamfer distance between the decoded and the input (centred) point sets,

    .. math::
        \mathcal{L} = \frac{1}{B} \sum_b \mathrm{CD}\big(\mathrm{dec}(\mathrm{enc}(P_b)),
            P_b\big),

    see :func:`~sir_pyg.encoders.chamfer_distance`. Afterwards keep :obj:`encoder`.

    Args:
        encoder (torch.nn.Module): Point encoder with an :obj:`embedding_dim` attribute taking
            ``(points, mask)``, e.g. :class:`PointNetEncoder`.
        decoder (PointNetDecoder): Decoder whose :obj:`embedding_dim` equals the encoder's.

    Shapes:
        - **input:** points :math:`(B, P, D)`, optional mask :math:`(B, P)` bool
        - **output:** :meth:`forward`: reconstructions :math:`(B, N, D)` and embeddings
          :math:`(B, \text{embedding\_dim})`; :meth:`loss`: a scalar
    """

    def __init__(self, encoder: nn.Module, decoder: PointNetDecoder) -> None:
        super().__init__()
        enc_dim = getattr(encoder, "embedding_dim", None)
        if enc_dim is not None and enc_dim != decoder.embedding_dim:
            raise ValueError(
                f"encoder.embedding_dim ({enc_dim}) must equal "
                f"decoder.embedding_dim ({decoder.embedding_dim})"
            )
        self.encoder = encoder
        self.decoder = decoder

    def config(self) -> dict[str, Any]:
        r"""Specs of both parts (rebuilt by :meth:`from_config`)."""
        return {"encoder": module_spec(self.encoder), "decoder": module_spec(self.decoder)}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> PointAutoencoder:
        r"""Rebuild from :meth:`config` (fresh parameters)."""
        config = dict(config)
        decoder = build_module(config.pop("decoder", None))
        if not isinstance(decoder, PointNetDecoder):
            raise ValueError(f"the decoder must be a PointNetDecoder, got {type(decoder).__name__}")
        return cls(build_module(config.pop("encoder", None)), decoder, **config)

    def forward(self, points: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        r"""Encode and decode ``points``; returns ``(reconstruction, embedding)``."""
        embedding = self.encoder(points, mask)
        return self.decoder(embedding), embedding

    def loss(self, points: Tensor, mask: Tensor | None = None) -> Tensor:
        r"""The mean Chamfer distance between the reconstructions and ``points``.

        Args:
            points (torch.Tensor): ``[B, P, D]``, centred per set.
            mask (torch.Tensor, optional): ``[B, P]`` bool, True = real point.
                (default: :obj:`None`)

        Returns:
            torch.Tensor: The scalar loss.
        """
        recon, _ = self(points, mask)
        return chamfer_distance(recon, points, b_mask=mask).mean()

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}(encoder={self.encoder!r}, decoder={self.decoder!r})"
