"""Nodes from masks: one node per instance visible in a camera view."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch_geometric.data import Data
from torch_geometric.transforms import BaseTransform

from sir_pyg import constants as c
from sir_pyg.data.observation import Observation, ObservationError, validate_observation

#: A sample between transforms: camera name → per-view ``Data`` (Split-View layout).
Views = dict[str, Data]


def binary_opening(masks: Tensor, size: int) -> Tensor:
    """Morphological opening (erosion then dilation) of ``[N, H, W]`` bool masks with a
    ``size × size`` square, batched over masks; removes specks thinner than ``size``."""
    if size <= 1 or masks.numel() == 0:
        return masks
    pad = size // 2
    rest = size - 1 - pad  # == pad for odd sizes
    m = masks.unsqueeze(1).float()
    eroded = -F.max_pool2d(-F.pad(m, (pad, rest, pad, rest), value=1.0), size, 1)
    # The dilation uses the reflected window, so an even size does not shift the mask (the
    # opening stays a subset of its input).
    opened = F.max_pool2d(F.pad(eroded, (rest, pad, rest, pad)), size, 1)
    return opened.squeeze(1) > 0.5


def binary_dilation(masks: Tensor, pixels: int) -> Tensor:
    """Dilate ``[N, H, W]`` bool masks by ``pixels`` (a ``2p+1`` square), batched."""
    if pixels <= 0 or masks.numel() == 0:
        return masks
    k = 2 * pixels + 1
    if masks.device.type != "cpu":
        return F.max_pool2d(masks.unsqueeze(1).float(), k, 1, pixels).squeeze(1) > 0.5
    # One OpenCV pass over the masks stacked vertically, `pixels` empty rows apart (so no
    # mask grows into its neighbour); ~40× faster than max_pool2d on float copies.
    n, h, w = masks.shape
    stacked = np.zeros((n, h + 2 * pixels, w), np.uint8)
    stacked[:, pixels : pixels + h] = masks.numpy()
    grown = cv2.dilate(stacked.reshape(-1, w), np.ones((k, k), np.uint8))
    out = grown.reshape(n, h + 2 * pixels, w)[:, pixels : pixels + h].view(bool)
    return torch.from_numpy(np.ascontiguousarray(out))


class ExtractInstances(BaseTransform):
    r"""Turn an :class:`~sir_pyg.data.observation.Observation` into per-view node sets.

    For each camera, every instance id in the segmentation (except background 0) becomes a
    node: its mask is cleaned with a morphological opening (as in the authors' rollouts)
    and dropped if fewer than :obj:`min_pixels` pixels remain. Nodes are ordered by
    instance id. The output maps camera name → ``Data`` with ``mask [N, H, W]`` bool,
    ``instance [N]`` long, ``box [N, 4]`` (tight pixel box of the cleaned mask, x0, y0,
    x1, y1 with exclusive max), ``names``, ``relevant [N]`` bool, the camera's ``rgb``,
    ``depth``, ``intrinsics``, ``extrinsics`` as tensors, and ``instruction``/``task``;
    the feature transforms read these and the graph builders drop them.

    Args:
        cameras: cameras to use, in order (default: all, in the observation's order).
        min_pixels: masks with fewer pixels after cleaning are dropped. (default: ``10``)
        opening: side of the square structuring element of the opening; ``0`` or ``1``
            disables it. (default: ``3``)
        allow_invalid_depth: pass invalid depth through (the point-cloud transform skips
            those pixels) instead of rejecting the observation. (default: ``True``)
    """

    def __init__(
        self,
        cameras: list[str] | None = None,
        min_pixels: int = 10,
        opening: int = 3,
        allow_invalid_depth: bool = True,
    ) -> None:
        if min_pixels < 1:
            raise ValueError(f"`min_pixels` must be >= 1, got {min_pixels}")
        if opening < 0:
            raise ValueError(f"`opening` must be >= 0, got {opening}")
        self.cameras = list(cameras) if cameras is not None else None
        self.min_pixels = min_pixels
        self.opening = opening
        self.allow_invalid_depth = allow_invalid_depth
        self._kernel = np.ones((opening, opening), np.uint8) if opening > 1 else None

    def forward(self, data: Observation, where: str = "") -> Views:
        obs = validate_observation(data, where, allow_invalid_depth=self.allow_invalid_depth)
        cameras = self.cameras if self.cameras is not None else list(obs.cameras)
        unknown = [cam for cam in cameras if cam not in obs.cameras]
        if unknown:
            raise ObservationError(
                f"{where + ': ' if where else ''}cameras {unknown} are not in the observation "
                f"(it has {list(obs.cameras)})"
            )
        views: Views = {}
        for cam in cameras:
            frame = obs.cameras[cam]
            masks, ids, boxes = self._instances(np.asarray(frame.segmentation))
            names = [obs.id_to_name[int(i)] for i in ids]
            view = Data(
                mask=torch.from_numpy(masks),
                instance=torch.from_numpy(ids.astype(np.int64)),
                box=torch.from_numpy(boxes.astype(np.int64)),
                relevant=torch.tensor([n in obs.relevant for n in names], dtype=torch.bool),
                rgb=torch.from_numpy(np.ascontiguousarray(frame.rgb)),
                depth=torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32)),
                intrinsics=torch.as_tensor(frame.intrinsics, dtype=torch.float64),
                extrinsics=torch.as_tensor(frame.extrinsics, dtype=torch.float64),
            )
            view[c.NAMES] = names
            view.instruction = obs.instruction
            view.task = obs.task
            view.num_nodes = len(names)
            views[cam] = view
        if all(v.num_nodes == 0 for v in views.values()):
            raise ObservationError(
                f"{where + ': ' if where else ''}no instance is visible in any of the cameras "
                f"{cameras} (after dropping masks under {self.min_pixels} pixels)"
            )
        return views

    def _open_labels(self, seg: np.ndarray) -> np.ndarray:
        """Per-instance morphological opening of a whole label image in four C passes.

        A pixel survives the erosion of its instance iff the min and max of the labels
        in its window agree (the window lies inside one instance). A nonzero eroded pixel
        ``q`` implies its whole window carries ``q``'s label, so a pixel ``p`` is in the
        opening of its own instance iff some eroded pixel lies in ``p``'s (reflected)
        window: a binary dilation of the eroded support. Exact, no per-instance loop.
        """
        if self._kernel is None:
            return seg
        top = int(seg.max(initial=0))
        work: np.ndarray[Any, np.dtype[np.uint16 | np.float32]]
        if top < 65536:
            work = seg.astype(np.uint16, copy=False)
        else:  # float32 holds ids exactly up to 2**24
            work = seg.astype(np.float32, copy=False)
        a = self.opening // 2
        anchor, reflected = (a, a), (self.opening - 1 - a,) * 2
        low = cv2.erode(work, self._kernel, anchor=anchor)
        high = cv2.dilate(work, self._kernel, anchor=anchor)
        core = ((low == high) & (work != 0)).view(np.uint8)
        keep = cv2.dilate(core, self._kernel, anchor=reflected).view(bool)
        return np.where(keep, seg, 0)

    def _instances(self, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cleaned masks ``[N, H, W]`` bool, ids ``[N]`` and tight boxes ``[N, 4]`` (x0, y0,
        x1, y1; max exclusive), vectorised over instances."""
        h, w = seg.shape
        opened = self._open_labels(seg)
        flat = opened.ravel()  # validated: ids >= 0
        if not np.can_cast(flat.dtype, np.intp):  # float32 work image (ids >= 2**16), uint64
            flat = flat.astype(np.intp)
        counts = np.bincount(flat)
        counts[0] = 0
        ids = np.flatnonzero(counts >= self.min_pixels).astype(np.int64)
        if ids.size == 0:
            return np.zeros((0, h, w), bool), ids, np.zeros((0, 4), np.int64)
        masks = opened[None] == ids.astype(opened.dtype)[:, None, None]
        # One C call per mask is cheaper here than reductions over the [N, H, W] stack.
        boxes = np.array([cv2.boundingRect(m) for m in masks.view(np.uint8)], dtype=np.int64)
        boxes[:, 2:] += boxes[:, :2]  # (x, y, w, h) -> (x0, y0, x1, y1), max exclusive
        return masks, ids, boxes

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(cameras={self.cameras}, min_pixels={self.min_pixels}, "
            f"opening={self.opening})"
        )
