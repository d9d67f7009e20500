"""Point-cloud modality: masked depth back-projected to world points, encoded by PointNet."""

from __future__ import annotations

import functools
from pathlib import Path

import torch
from torch import Tensor, nn

from sir_pyg import constants as c
from sir_pyg.data.transforms.crop_features import _resolve_encoder
from sir_pyg.data.transforms.extract_instances import Views
from sir_pyg.data.transforms.view_nodes import ViewNodes
from sir_pyg.data.transforms.view_transform import EncodedViewTransform


def backproject(depth: Tensor, intrinsics: Tensor, extrinsics: Tensor) -> Tensor:
    r"""World coordinates ``[H, W, 3]`` of every pixel of a metric z-depth image.

    .. math::
        \mathbf{X}_{world} = \mathbf{R}\, d\, \mathbf{K}^{-1} [u, v, 1]^{\top} + \mathbf{t}

    with ``(u, v)`` = (column, row) and ``[R | t]`` the camera-to-world transform in the
    OpenCV camera frame (x right, y down, z forward).
    """
    h, w = depth.shape
    rays = _camera_rays(h, w, tuple(intrinsics.to(torch.float64).flatten().tolist()))
    cam = rays * depth.to(torch.float64).unsqueeze(-1)
    t = extrinsics.to(torch.float64)
    return (cam @ t[:3, :3].T + t[:3, 3]).float()


@functools.lru_cache(maxsize=32)
def _camera_rays(h: int, w: int, k: tuple[float, ...]) -> Tensor:
    """``K⁻¹ [u, v, 1]ᵀ`` per pixel, ``[H, W, 3]`` float64; cached per camera (fixed cameras
    reuse it every frame)."""
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)
    return pix @ torch.linalg.inv(torch.tensor(k, dtype=torch.float64).view(3, 3)).T


class AddPointFeatures(EncodedViewTransform):
    """Adds ``pos [N, 3]`` (3D centroid of each object's valid depth pixels) and, with an
    encoder, ``x_points [N, D]`` from ``num_points`` sampled points (centroid subtracted).

    Pixels with depth ``<= 0`` or non-finite are skipped; an object with no valid pixel in
    a view raises (its position would be unknown). Sampling is seeded, so the same frame
    gives the same features every time.

    Args:
        encoder: ``[B, P, 3] -> [B, D]`` module, a checkpoint path, or ``None`` (positions
            only). (default: ``None``)
        num_points: points sampled per object (with replacement). (default: ``256``)
        seed: sampling seed. (default: ``0``)
        precision: dtype of a checkpoint's inference copy (as in
            :class:`~sir_pyg.data.transforms.AddCropFeatures`). (default: ``"float32"``)
    """

    requires = ("mask", "depth", "intrinsics", "extrinsics")
    field = "x_points"

    def __init__(
        self,
        encoder: nn.Module | str | Path | None = None,
        num_points: int = 256,
        seed: int = 0,
        precision: str = "float32",
    ) -> None:
        if num_points < 1:
            raise ValueError(f"`num_points` must be >= 1, got {num_points}")
        self.encoder = None if encoder is None else _resolve_encoder(encoder, precision)
        self.num_points = num_points
        self.seed = seed

    @torch.no_grad()
    def inputs(self, view: ViewNodes, camera: str) -> Tensor:
        """Sets ``pos``; returns the centred sampled points ``[N, P, 3]``."""
        depth = view.depth
        world = backproject(depth, view.intrinsics, view.extrinsics).view(-1, 3)
        finite = (torch.isfinite(depth) & (depth > 0)).view(-1)
        # Zero the invalid pixels' points: 0 · NaN in the weighted sum below would otherwise
        # turn every object's centroid into NaN as soon as one pixel of the frame is NaN/inf.
        world = torch.where(finite.unsqueeze(1), world, torch.zeros_like(world))
        valid = view.mask.flatten(1) & finite.view(1, -1)
        count = valid.sum(dim=1)
        if bool((count == 0).any()):
            bad = [view[c.NAMES][i] for i in (count == 0).nonzero().view(-1).tolist()]
            raise ValueError(f"camera {camera!r}: objects {bad} have no valid depth pixel")
        weights = valid.float()
        view[c.POS] = (weights @ world) / count.unsqueeze(1)
        if weights.size(0) == 0:
            return world.new_zeros(0, self.num_points, 3)
        gen = torch.Generator().manual_seed(self.seed)
        pick = torch.multinomial(weights, self.num_points, replacement=True, generator=gen)
        return world[pick] - view[c.POS].unsqueeze(1)  # [N, P, 3]

    def transform_view(self, view: ViewNodes, camera: str) -> ViewNodes:
        points = self.inputs(view, camera)
        if self.encoder is not None:
            view[self.field] = self._encode(points)
        return view

    def forward_many(self, samples: list[Views]) -> list[Views]:
        if self.encoder is None:  # positions only: nothing to batch
            return [self(sample) for sample in samples]
        return super().forward_many(samples)

    def __repr__(self) -> str:
        enc = None if self.encoder is None else self.encoder.__class__.__name__
        return f"{self.__class__.__name__}({enc}, num_points={self.num_points})"
