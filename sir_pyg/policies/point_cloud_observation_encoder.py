"""The point-cloud baselines' observation encoder: patch tokens as in FPV-Net.

Paper, "Baselines": *"Baseline models using point cloud observations input it patch-wise
into the action generation model as described in FPV-Net."* The scene's point cloud is cut
into local patches (farthest point sampling of centres, k nearest neighbours), each patch is
embedded by a mini-PointNet and its centre by an MLP, and every patch becomes one condition
token.

``torch_geometric.nn.fps``/``knn`` need ``pyg-lib`` (or ``torch-cluster``), which this
environment lacks, and take a random start; the batched, deterministic versions below need
only torch.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from sir_pyg import constants as c
from sir_pyg.nn._validation import check_finite, check_shape
from sir_pyg.policies._fields import batch_field
from sir_pyg.policies.base import ObsBatch, ObservationEncoder, ObservationEncoding

__all__ = ["PointCloudObservationEncoder", "farthest_point_sampling", "knn_group"]


def _square_distance(a: Tensor, b: Tensor) -> Tensor:
    """``[B, M, P]`` squared distances between ``a [B, M, 3]`` and ``b [B, P, 3]``, each
    pair computed on its own (no matmul expansion), so the value of a pair does not depend
    on where the points sit in the tensors."""
    return (a.unsqueeze(2) - b.unsqueeze(1)).square().sum(dim=-1)


def farthest_point_sampling(pos: Tensor, num: int) -> Tensor:
    r"""Indices ``[B, num]`` of ``num`` farthest-point samples of each cloud ``pos [B, P, 3]``.

    The first sample is the point farthest from the centre of the cloud's axis-aligned
    bounding box (``(min + max) / 2``, which does not depend on the point order); each
    next sample maximises the distance to the samples so far. The selected *points* (and
    their order) therefore depend only on the set of points, not on their order in the
    tensor, as long as the cloud has at least ``num`` distinct points (exact ties between
    duplicates pick equal coordinates either way). Translating the cloud translates the
    samples.
    """
    b, p, _ = pos.shape
    centre = (pos.amin(dim=1) + pos.amax(dim=1)) / 2
    dist = (pos - centre.unsqueeze(1)).square().sum(dim=-1)  # [B, P]
    rows = torch.arange(b, device=pos.device)
    idx = pos.new_zeros(b, num, dtype=torch.long)
    nearest = torch.full((b, p), float("inf"), dtype=pos.dtype, device=pos.device)
    current = dist.argmax(dim=1)
    for i in range(num):
        idx[:, i] = current
        d = (pos - pos[rows, current].unsqueeze(1)).square().sum(dim=-1)
        nearest = torch.minimum(nearest, d)
        current = nearest.argmax(dim=1)
    return idx


def knn_group(pos: Tensor, centres: Tensor, k: int) -> Tensor:
    """Indices ``[B, M, k]`` of the ``k`` points of ``pos [B, P, 3]`` nearest to each of
    ``centres [B, M, 3]``, nearest first."""
    return _square_distance(centres, pos).topk(k, dim=-1, largest=False, sorted=True).indices


def _gather(values: Tensor, idx: Tensor) -> Tensor:
    """``values [B, P, C]`` at ``idx [B, *S]`` → ``[B, *S, C]``."""
    b, ch = values.size(0), values.size(-1)
    flat = idx.reshape(b, -1, 1).expand(-1, -1, ch)
    return values.gather(1, flat).view(*idx.shape, ch)


def _mlp(*widths: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            layers.append(nn.LayerNorm(widths[i + 1]))
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class PointCloudObservationEncoder(ObservationEncoder):
    r"""Patch tokens of a scene point cloud (FPV-Net / Point-MAE style).

    :obj:`num_patches` centres :math:`\mathbf{c}_m` are picked by farthest point sampling
    (:func:`farthest_point_sampling`), each groups its :obj:`patch_size` nearest points
    :math:`\mathcal{N}_m` (:func:`knn_group`), and a two-stage mini-PointNet embeds the
    points relative to the centre (with their colours):

    .. math::
        \mathbf{f}_j &= \mathrm{MLP}_1([\mathbf{x}_j - \mathbf{c}_m, \mathbf{r}_j]),
        \qquad \mathbf{g}_m = \max_{j \in \mathcal{N}_m} \mathbf{f}_j

        \mathbf{z}_m &= \max_{j \in \mathcal{N}_m} \mathrm{MLP}_2([\mathbf{f}_j,
            \mathbf{g}_m]) + \mathrm{MLP}_{pos}(\mathbf{c}_m)

    Properties: the tokens do not depend on the order of the input points (given at least
    :obj:`num_patches` distinct points; see :func:`farthest_point_sampling`); translating
    all points changes only the positional part :math:`\mathrm{MLP}_{pos}(\mathbf{c}_m)`
    (the patch part :math:`\mathbf{z}_m - \mathrm{MLP}_{pos}(\mathbf{c}_m)` sees only
    relative positions). The goal is not used (the policy adds it as its own token).

    Args:
        out_channels (int, optional): Token width. (default: :obj:`256`)
        num_patches (int, optional): Patches (tokens) per cloud. (default: :obj:`64`)
        patch_size (int, optional): Points per patch. (default: :obj:`32`)
        hidden_channels (int, optional): Width of the PointNet's first stage.
            (default: :obj:`128`)
        in_channels (int, optional): Channels per point: xyz first, then features
            (rgb). (default: :obj:`6`)

    Shapes:
        - **input:** batch field ``points`` :math:`(B, P, 6)` float, world xyz then rgb in
          :math:`[0, 1]` (see :class:`~sir_pyg.data.transforms.PointCloudObservation`),
          :math:`P \geq` :obj:`patch_size` and :obj:`num_patches`
        - **output:** tokens :math:`(B, \text{num\_patches}, \text{out\_channels})`,
          ``aux_loss`` 0
    """

    def __init__(
        self,
        out_channels: int = 256,
        num_patches: int = 64,
        patch_size: int = 32,
        hidden_channels: int = 128,
        in_channels: int = 6,
    ) -> None:
        super().__init__()
        for name, value in (
            ("out_channels", out_channels),
            ("num_patches", num_patches),
            ("patch_size", patch_size),
            ("hidden_channels", hidden_channels),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`{name}` must be a positive int, got {value!r}")
        if isinstance(in_channels, bool) or not isinstance(in_channels, int) or in_channels < 3:
            raise ValueError(f"`in_channels` must be an int >= 3 (xyz first), got {in_channels!r}")
        self.out_channels = out_channels
        self.num_tokens = num_patches
        self.num_patches = num_patches
        self.patch_size = patch_size
        self.hidden_channels = hidden_channels
        self.in_channels = in_channels
        h = hidden_channels
        self.mlp1 = _mlp(in_channels, h, h)
        self.mlp2 = _mlp(2 * h, 2 * h, out_channels)
        self.pos_mlp = _mlp(3, h, out_channels)

    def patches(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(patch_part [B, M, out], pos_part [B, M, out], centres [B, M, 3])``; the
        tokens are ``patch_part + pos_part``."""
        check_shape(c.POINTS, points, (None, None, self.in_channels))
        if not points.is_floating_point():
            raise ValueError(f"the `{c.POINTS}` batch field must be float, got {points.dtype}")
        need = max(self.num_patches, self.patch_size)
        if points.size(1) < need:
            raise ValueError(
                f"the `{c.POINTS}` batch field has {points.size(1)} points per cloud; "
                f"num_patches={self.num_patches} and patch_size={self.patch_size} need >= {need}"
            )
        check_finite(c.POINTS, points)
        xyz = points[..., :3]
        with torch.no_grad():
            centre_idx = farthest_point_sampling(xyz, self.num_patches)  # [B, M]
        centres = _gather(xyz, centre_idx)  # [B, M, 3]
        with torch.no_grad():
            group = knn_group(xyz, centres, self.patch_size)  # [B, M, k]
        local = _gather(points, group)  # [B, M, k, C]
        local = torch.cat([local[..., :3] - centres.unsqueeze(2), local[..., 3:]], dim=-1)
        f = self.mlp1(local)
        g = f.amax(dim=2, keepdim=True).expand_as(f)
        patch = self.mlp2(torch.cat([f, g], dim=-1)).amax(dim=2)
        return patch, self.pos_mlp(centres), centres

    def forward(
        self, obs: ObsBatch | dict[str, Any], goal: Tensor, losses: bool = True
    ) -> ObservationEncoding:
        """Tokens of a batch (no auxiliary losses, whatever ``losses`` says)."""
        points = batch_field(obs, c.POINTS, type(self).__name__)
        patch, pos, _ = self.patches(points)
        tokens = patch + pos
        return ObservationEncoding(tokens=tokens, aux_loss=tokens.new_zeros(()))

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(out_channels={self.out_channels}, "
            f"num_patches={self.num_patches}, patch_size={self.patch_size}, "
            f"hidden_channels={self.hidden_channels}, in_channels={self.in_channels})"
        )
