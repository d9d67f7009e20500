"""Nodes from masks: one node per instance visible in a camera view."""

from __future__ import annotations

import itertools
from collections.abc import Iterable

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch_geometric.transforms import BaseTransform

from sir_pyg import constants as c
from sir_pyg.data.observation import Observation, ObservationError, validate_observation
from sir_pyg.data.transforms.view_nodes import ViewNodes

#: A sample between transforms: camera name → per-view node set (Split-View layout).
Views = dict[str, ViewNodes]


def camera_jobs(
    samples: list[Observation],
    where: str,
    cameras: list[str] | None,
    allow_invalid_depth: bool,
    require_segmentation: bool = True,
) -> tuple[list[tuple[Observation, str]], list[int]]:
    """Validate ``samples`` and list their views: ``(observation, camera)`` per view of
    ``cameras`` (default: every camera of the observation) and the view count per sample.

    Raises:
        ObservationError: an observation breaks the contract, or lacks one of ``cameras``
            (the message names ``where`` and the cameras).
    """
    prefix = f"{where}: " if where else ""
    jobs: list[tuple[Observation, str]] = []
    per_sample: list[int] = []
    for data in samples:
        obs = validate_observation(
            data,
            where,
            allow_invalid_depth=allow_invalid_depth,
            require_segmentation=require_segmentation,
        )
        names = cameras if cameras is not None else list(obs.cameras)
        unknown = [cam for cam in names if cam not in obs.cameras]
        if unknown:
            raise ObservationError(
                f"{prefix}cameras {unknown} are not in the observation (it has {list(obs.cameras)})"
            )
        jobs += [(obs, cam) for cam in names]
        per_sample.append(len(names))
    return jobs, per_sample


def view_nodes(
    obs: Observation, cam: str, masks: Tensor, ids: Tensor, boxes: Tensor, names: list[str]
) -> ViewNodes:
    """The node set of camera ``cam`` of ``obs``: its instances' ``masks [N, H, W]``,
    ``ids [N]``, ``boxes [N, 4]`` and ``names``, with the frame's images and matrices."""
    frame = obs.cameras[cam]
    view = ViewNodes(
        mask=masks,
        instance=ids,
        box=boxes,
        relevant=torch.from_numpy(
            np.fromiter((n in obs.relevant for n in names), bool, len(names))
        ),
        rgb=torch.from_numpy(np.ascontiguousarray(frame.rgb)),
        depth=torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32)),
        # Shared with the observation, as torch.as_tensor would (2× cheaper).
        intrinsics=torch.from_numpy(np.asarray(frame.intrinsics, dtype=np.float64)),
        extrinsics=torch.from_numpy(np.asarray(frame.extrinsics, dtype=np.float64)),
        instruction=obs.instruction,
        task=obs.task,
    )
    view[c.NAMES] = names
    return view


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
    instance id. The output maps camera name →
    :class:`~sir_pyg.data.transforms.ViewNodes` with ``mask [N, H, W]`` bool,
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
        return self._extract([data], where)[0]

    def forward_many(self, samples: list[Observation]) -> list[Views]:
        """:meth:`forward` of many observations, the per-pixel work batched over all their
        views (one opening, one count and one mask comparison per image size)."""
        return self._extract(samples, "")

    def masks_of(
        self, data: Observation, names: Iterable[str], where: str = ""
    ) -> dict[str, np.ndarray]:
        """Per camera (:attr:`cameras`), the pixels ``[H, W]`` bool of the nodes named
        ``names``: the union of the cleaned masks :meth:`forward` gives those instances
        (same opening, same :attr:`min_pixels`), so a pixel is in it exactly when it is in
        one of those nodes' ``mask``. All ``False`` where none of them is a node; unlike
        :meth:`forward`, a view without any node is no error.

        Raises:
            ObservationError: the observation breaks the contract or lacks a camera.
        """
        wanted = set(names)
        jobs, _ = camera_jobs([data], where, self.cameras, self.allow_invalid_depth)
        found = self._instances_many(
            [np.asarray(o.cameras[cam].segmentation) for o, cam in jobs],
            [max(o.id_to_name, default=0) for o, _ in jobs],
        )
        out: dict[str, np.ndarray] = {}
        for (obs, cam), (masks, ids, _) in zip(jobs, found):
            keep = np.fromiter((obs.id_to_name[i] in wanted for i in ids.tolist()), bool, len(ids))
            out[cam] = masks[keep].any(axis=0) if keep.any() else np.zeros(masks.shape[1:], bool)
        return out

    def _extract(self, samples: list[Observation], where: str) -> list[Views]:
        prefix = f"{where}: " if where else ""
        jobs, per_sample = camera_jobs(samples, where, self.cameras, self.allow_invalid_depth)
        found = self._instances_many(
            [np.asarray(o.cameras[cam].segmentation) for o, cam in jobs],
            # validated: every id of a segmentation is a key of its `id_to_name`
            [max(o.id_to_name, default=0) for o, _ in jobs],
        )
        out: list[Views] = []
        it = iter(zip(jobs, found))
        for count in per_sample:
            views: Views = {}
            for (obs, cam), (masks, ids, boxes) in itertools.islice(it, count):
                names = [obs.id_to_name[i] for i in ids.tolist()]
                views[cam] = view_nodes(
                    obs,
                    cam,
                    torch.from_numpy(masks),
                    torch.from_numpy(ids),
                    torch.from_numpy(boxes),
                    names,
                )
            if all(v.num_nodes == 0 for v in views.values()):
                raise ObservationError(
                    f"{prefix}no instance is visible in any of the cameras {list(views)} "
                    f"(after dropping masks under {self.min_pixels} pixels)"
                )
            out.append(views)
        return out

    def _open_labels(self, work: np.ndarray, height: int) -> np.ndarray:
        """Per-instance morphological opening, in place, of label images stacked in
        ``work [V, height + opening // 2, W]`` (uint8, uint16, or a float dtype that holds
        the ids exactly; rows past ``height`` are 0); returns the ``[V, height, W]`` view.
        Four C passes over all images.

        A pixel survives the erosion of its instance iff the min and max of the labels
        in its window agree (the window lies inside one instance). A nonzero eroded pixel
        ``q`` implies its whole window carries ``q``'s label, so a pixel ``p`` is in the
        opening of its own instance iff some eroded pixel lies in ``p``'s (reflected)
        window: a binary dilation of the eroded support. Exact, no per-instance loop.
        The ``opening // 2`` separator rows under each image are neutral for each pass
        (the dtype's max for the erosion, 0 otherwise), so no window reaches a
        neighbouring image and the image borders act as OpenCV's default border does for
        a single image.
        """
        if self._kernel is None:
            return work[:, :height]
        w = work.shape[2]
        a = self.opening // 2
        anchor, reflected = (a, a), (self.opening - 1 - a,) * 2
        integer = np.issubdtype(work.dtype, np.integer)
        flat = work.reshape(-1, w)
        # The separator rows hold the dtype's max for the erosion only.
        work[:, height:] = np.iinfo(work.dtype).max if integer else np.finfo(work.dtype).max
        low = cv2.erode(flat, self._kernel, anchor=anchor)
        work[:, height:] = 0
        high = cv2.dilate(flat, self._kernel, anchor=anchor)
        if work.dtype == np.uint8:  # OpenCV's comparisons and masks: 0 / 255
            # low <= label <= high, so low == high != 0 is "window inside one instance".
            nonzero = cv2.threshold(low, 0, 255, cv2.THRESH_BINARY)[1]
            core = cv2.bitwise_and(cv2.compare(low, high, cv2.CMP_EQ), nonzero)
            keep = cv2.dilate(core, self._kernel, anchor=reflected)
            np.bitwise_and(flat, keep, out=flat)  # zero the removed pixels
        else:
            core = ((low == high) & (flat != 0)).view(np.uint8)
            flat *= cv2.dilate(core, self._kernel, anchor=reflected).view(bool)
        return work[:, :height]

    def _instances_many(
        self, segs: list[np.ndarray], bounds: list[int]
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per label image: cleaned masks ``[N, H, W]`` bool, ids ``[N]`` int64 (ascending)
        and tight boxes ``[N, 4]`` int64 (x0, y0, x1, y1; max exclusive); images of one
        size are processed together. ``bounds``: an upper bound of each image's ids (its
        largest known id), which spares a scan of the images when it is below 256."""
        out: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = [None] * len(segs)  # type: ignore[list-item]
        by_shape: dict[tuple[int, ...], list[int]] = {}
        for i, seg in enumerate(segs):
            by_shape.setdefault(seg.shape, []).append(i)
        for members in by_shape.values():
            bound = max(bounds[i] for i in members)
            top = bound if bound < 2**8 else max(int(segs[i].max(initial=0)) for i in members)
            # OpenCV's morphology takes uint8, uint16 or floats; float32 holds ids exactly
            # up to 2**24, float64 up to 2**53 (validated ids are >= 0).
            dtype: type[np.generic]
            if top < 2**8:
                dtype = np.uint8
            elif top < 2**16:
                dtype = np.uint16
            else:
                dtype = np.float32 if top < 2**24 else np.float64
            h, w = segs[members[0]].shape
            work = np.zeros((len(members), h + self.opening // 2, w), dtype)
            for j, i in enumerate(members):
                work[j, :h] = segs[i]  # one cast per image, into the opening's buffer
            opened = self._open_labels(work, h)
            v, size = len(members), top + 1
            counts = self._counts(opened, size)
            counts[:, 0] = 0
            view_of, ids = np.nonzero(counts >= self.min_pixels)
            per_view = np.bincount(view_of, minlength=v)
            ends = np.cumsum(per_view)
            starts = ends - per_view
            # Per image, its masks compared straight into the stack: ~4× cheaper than one
            # comparison of a gathered `opened[view_of]` copy.
            masks = np.empty((ids.size, h, w), bool)
            typed = ids.astype(dtype)[:, None, None]
            for j in np.flatnonzero(per_view).tolist():
                lo, hi = starts[j], ends[j]
                np.equal(opened[j], typed[lo:hi], out=masks[lo:hi])
            # One C call per mask is cheaper here than reductions over the [N, H, W] stack.
            boxes = np.array(
                [cv2.boundingRect(m) for m in masks.view(np.uint8)], dtype=np.int64
            ).reshape(-1, 4)
            boxes[:, 2:] += boxes[:, :2]  # (x, y, w, h) -> (x0, y0, x1, y1), max exclusive
            ids = ids.astype(np.int64)
            for j, i in enumerate(members):
                lo, hi = starts[j], ends[j]
                out[i] = (masks[lo:hi], ids[lo:hi], boxes[lo:hi])
        return out

    @staticmethod
    def _counts(opened: np.ndarray, size: int) -> np.ndarray:
        """Pixels per id ``[V, size]`` int64 of label images ``[V, H, W]``."""
        h, w = opened.shape[1:]
        if opened.dtype == np.uint8 and h * w < 2**24:  # float32 bins count exactly
            # OpenCV's histogram of a uint8 image is ~4× faster than np.bincount here.
            hist = [cv2.calcHist([img], [0], None, [size], [0, size]) for img in opened]
            return np.concatenate(hist, axis=1).T.astype(np.int64)
        if not np.issubdtype(opened.dtype, np.integer):
            opened = opened.astype(np.intp)
        return np.stack([np.bincount(img.ravel(), minlength=size) for img in opened])

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(cameras={self.cameras}, min_pixels={self.min_pixels}, "
            f"opening={self.opening})"
        )
