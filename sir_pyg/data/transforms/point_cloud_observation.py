"""Point-cloud baselines' input: every camera's depth back-projected into one world cloud."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor
from torch_geometric.data import Data
from torch_geometric.transforms import BaseTransform

from sir_pyg import constants as c
from sir_pyg.data.observation import Observation, ObservationError, validate_observation
from sir_pyg.data.transforms.image_observation import _camera_list, select_cameras
from sir_pyg.data.transforms.point_features import backproject


def _bounds(bounds: Sequence[Sequence[float]] | None) -> Tensor | None:
    if bounds is None:
        return None
    try:
        b = torch.as_tensor(bounds, dtype=torch.float64)
    except (TypeError, ValueError):
        b = None
    if b is None or b.shape != (2, 3) or not bool(torch.isfinite(b).all()):
        raise ValueError(
            "`bounds` must be [[x_min, y_min, z_min], [x_max, y_max, z_max]] (finite, metres, "
            f"world frame) or None, got {bounds!r}"
        )
    if bool((b[0] > b[1]).any()):
        raise ValueError(f"`bounds` has a minimum above its maximum: {b.tolist()}")
    return b


class PointCloudObservation(BaseTransform):
    r"""An :class:`~sir_pyg.data.observation.Observation` → ``Data(points=[1, P, 6])``
    float32: world ``xyz`` (metres) and ``rgb`` in :math:`[0, 1]` of the depth pixels of all
    :obj:`cameras`, for :class:`~sir_pyg.policies.point_cloud_observation_encoder.
    PointCloudObservationEncoder`. A PyG ``Batch`` of these holds ``points [B, P, 6]``.

    Each pixel :math:`(u, v)` with depth :math:`d` goes to
    :math:`\mathbf{X} = \mathbf{R}\, d\, \mathbf{K}^{-1} [u, v, 1]^{\top} + \mathbf{t}`
    (:func:`~sir_pyg.data.transforms.backproject`; ``K`` and the camera-to-world
    ``[R | t]`` in the OpenCV camera frame, as the observation contract defines them).
    Pixels with invalid depth (``<= 0`` or non-finite) are dropped, and so is the
    background (segmentation id ``0``) unless :obj:`keep_background`; then points outside
    :obj:`bounds` are dropped. The rest is sampled to exactly :obj:`num_points`: a seeded
    random subset without replacement when there are more, every point once plus seeded
    repetitions (each point ``⌊P/n⌋`` or ``⌈P/n⌉`` times) when there are fewer. The same
    observation and seed always give the same cloud; the observation is never modified.

    Args:
        cameras (list[str], optional): Cameras to fuse (default: all).
        num_points (int, optional): Points :math:`P` per cloud. (default: :obj:`1024`)
        bounds (list[list[float]], optional): Workspace crop
            ``[[x_min, y_min, z_min], [x_max, y_max, z_max]]`` in world metres, inclusive
            (default: :obj:`None`, no crop).
        seed (int, optional): Sampling seed. (default: :obj:`0`)
        keep_background (bool, optional): Keep segmentation-0 pixels. (default: :obj:`False`)

    Raises:
        ObservationError: a camera is missing, the observation breaks the contract, or no
            point is left.
    """

    def __init__(
        self,
        cameras: list[str] | None = None,
        num_points: int = 1024,
        bounds: Sequence[Sequence[float]] | None = None,
        seed: int = 0,
        keep_background: bool = False,
    ) -> None:
        if isinstance(num_points, bool) or not isinstance(num_points, int) or num_points < 1:
            raise ValueError(f"`num_points` must be a positive int, got {num_points!r}")
        self.cameras = _camera_list(cameras)
        self.num_points = num_points
        self.bounds = _bounds(bounds)
        self.seed = int(seed)
        self.keep_background = bool(keep_background)

    def world_points(self, obs: Observation, cameras: list[str]) -> Tensor:
        """All kept points ``[n, 6]`` float64 (xyz, rgb), camera by camera, row-major."""
        parts = []
        for cam in cameras:
            frame = obs.cameras[cam]
            depth = torch.as_tensor(frame.depth, dtype=torch.float64)
            keep = torch.isfinite(depth) & (depth > 0)
            if not self.keep_background:
                keep &= torch.as_tensor(frame.segmentation) != 0
            xyz = backproject(
                depth,
                torch.as_tensor(frame.intrinsics, dtype=torch.float64),
                torch.as_tensor(frame.extrinsics, dtype=torch.float64),
            )
            rgb = torch.as_tensor(frame.rgb).to(torch.float64) / 255.0
            parts.append(torch.cat([xyz.to(torch.float64)[keep], rgb[keep]], dim=1))
        points = torch.cat(parts)
        if self.bounds is not None:
            xyz = points[:, :3]
            inside = ((xyz >= self.bounds[0]) & (xyz <= self.bounds[1])).all(dim=1)
            points = points[inside]
        return points

    def forward(self, data: Observation, where: str = "") -> Data:
        obs = validate_observation(data, where, allow_invalid_depth=True)
        cameras = select_cameras(obs, self.cameras, where)
        points = self.world_points(obs, cameras)
        n = points.size(0)
        if n == 0:
            crop = "" if self.bounds is None else f" inside bounds {self.bounds.tolist()}"
            raise ObservationError(
                f"{where + ': ' if where else ''}cameras {cameras} have no valid "
                f"{'' if self.keep_background else 'foreground '}depth pixel{crop}"
            )
        gen = torch.Generator().manual_seed(self.seed)
        perm = torch.randperm(n, generator=gen)
        idx = (
            perm[: self.num_points]
            if n >= self.num_points
            else perm.repeat(math.ceil(self.num_points / n))[: self.num_points]
        )
        return Data(**{c.POINTS: points[idx].to(torch.float32).unsqueeze(0)})

    def __repr__(self) -> str:
        bounds = None if self.bounds is None else self.bounds.tolist()
        return (
            f"{self.__class__.__name__}(cameras={self.cameras}, num_points={self.num_points}, "
            f"bounds={bounds}, seed={self.seed}, keep_background={self.keep_background})"
        )
