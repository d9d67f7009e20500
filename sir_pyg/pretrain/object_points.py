"""Object point clouds for the reconstruction pre-training of the PointNet encoder.

Paper, supplementary "Pre-Trained Models": objects are extracted *"at every 10th time step"*;
the PointNet is *"trained on an object point cloud reconstruction task, using a Chamfer
distance loss."* The points are made like the node features of
:class:`~sir_pyg.data.transforms.AddPointFeatures`: the object's valid depth pixels
back-projected to world coordinates, sampled with replacement to a fixed count, and centred.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
from torch import Tensor

from sir_pyg import constants as c
from sir_pyg.data.transforms.point_features import backproject
from sir_pyg.encoders._utils import check_positive_int
from sir_pyg.encoders.pointnet import center_points
from sir_pyg.pretrain._frames import (
    ObjectDatasetBase,
    check_every,
    is_excluded,
    iter_frames,
    name_filter,
)

__all__ = ["ObjectPointDataset"]


class ObjectPointDataset(ObjectDatasetBase):
    r"""Every object at every :obj:`every`-th step of every demo as a centred point set of
    :obj:`num_points` world-frame points, held in memory.

    For each view, the pixels of the object's (cleaned) mask with valid depth (finite,
    ``> 0``) are back-projected with :func:`~sir_pyg.data.transforms.backproject`;
    :obj:`num_points` of them are drawn uniformly with replacement (a generator seeded once
    with :obj:`seed`, so the dataset is the same every time), and the set's mean is
    subtracted with :func:`~sir_pyg.encoders.center_points`. Objects without a valid depth
    pixel are skipped (counted in :attr:`skipped_objects`).

    By default every *view* of an object is a sample of its own (:obj:`merge_views=False`):
    that is what :class:`~sir_pyg.data.transforms.AddPointFeatures` embeds, one partial
    single-view cloud per node, in the Split-View and the Fusion layout alike. With
    :obj:`merge_views=True` the points of all views of the same instance in a frame are
    pooled first (the views share the world frame), giving one fuller cloud per object and
    frame; the sample's camera is then e.g. ``"left+right"``.

    Units are those of the depth (metres): the embedding sees shape and extent, not position.
    (:class:`~sir_pyg.data.transforms.AddPointFeatures` subtracts the centroid of all valid
    pixels, this the centroid of the drawn points; the two differ by sampling noise.)

    Args:
        path (str or os.PathLike): The demo HDF5 file.
        cameras (list[str], optional): Cameras to read. (default: :obj:`None`, all)
        every (int, optional): Use steps ``0, every, 2·every, ...`` of each demo.
            (default: :obj:`10`)
        num_points (int, optional): Points per set :math:`P`. (default: :obj:`256`)
        min_pixels (int, optional): Masks with fewer pixels after cleaning are dropped.
            (default: :obj:`10`)
        opening (int, optional): Side of the opening that cleans the masks.
            (default: :obj:`3`)
        seed (int, optional): Seed of the point sampling. (default: :obj:`0`)
        merge_views (bool, optional): Pool the views of an instance (see above).
            (default: :obj:`False`)
        exclude (tuple[str, ...], optional): Instance names or :mod:`fnmatch` patterns to
            leave out. (default: :obj:`()`)
        progress (bool, optional): Show a tqdm progress bar. (default: :obj:`True`)

    Attributes:
        points: ``[M, P, 3]`` float32, centred per set.
        skipped_objects: objects (views) dropped for having no valid depth pixel.

    Raises:
        FileNotFoundError: :obj:`path` does not exist.
        ValueError: a bad argument, or the file yields no point set at all.

    Shapes:
        - **item:** float :math:`(P, 3)`, mean zero
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        cameras: list[str] | None = None,
        every: int = 10,
        num_points: int = 256,
        min_pixels: int = 10,
        opening: int = 3,
        seed: int = 0,
        merge_views: bool = False,
        exclude: Sequence[str] = (),
        progress: bool = True,
    ) -> None:
        super().__init__(path)
        self.cameras = list(cameras) if cameras is not None else None
        self.every = check_every(every)
        self.num_points = check_positive_int("num_points", num_points)
        self.min_pixels = check_positive_int("min_pixels", min_pixels)
        self.opening = opening
        self.seed = seed
        self.merge_views = bool(merge_views)
        self.exclude = name_filter(exclude)
        self.skipped_objects = 0

        gen = torch.Generator().manual_seed(seed)
        sets: list[Tensor] = []
        demo_index: list[int] = []
        steps: list[int] = []
        cams: list[str] = []
        names: list[str] = []
        frames = iter_frames(
            self.path, self.cameras, every, min_pixels, opening, "object points", progress
        )
        for frame in frames:
            self.num_frames += 1
            # instance id -> (name, cameras, point chunks); insertion order = first seen.
            objects: dict[tuple[str, int], tuple[str, list[str], list[Tensor]]] = {}
            for cam, view in frame.views.items():
                depth = view.depth
                finite = (torch.isfinite(depth) & (depth > 0)).view(-1)
                world = backproject(depth, view.intrinsics, view.extrinsics).view(-1, 3)
                for n, name in enumerate(view[c.NAMES]):
                    if is_excluded(name, self.exclude):
                        continue
                    pts = world[view.mask[n].view(-1) & finite]
                    if pts.size(0) == 0:
                        self.skipped_objects += 1
                        continue
                    key = ("", int(view.instance[n])) if self.merge_views else (cam, n)
                    entry = objects.setdefault(key, (name, [], []))
                    entry[1].append(cam)
                    entry[2].append(pts)
            for name, obj_cams, chunks in objects.values():
                pts = torch.cat(chunks)
                pick = torch.randint(pts.size(0), (self.num_points,), generator=gen)
                sets.append(pts[pick])
                demo_index.append(frame.demo_index)
                steps.append(frame.step)
                cams.append("+".join(obj_cams))
                names.append(name)
        self._set_sources(demo_index, steps, cams, names)
        if not sets:
            raise self._no_sample(
                "object point set",
                f"every={every}, cameras={self.cameras}, min_pixels={min_pixels}, "
                f"exclude={list(self.exclude)}; {self.skipped_objects} objects had no valid "
                "depth pixel",
            )
        self.points = center_points(torch.stack(sets))[0].contiguous()

    def __getitem__(self, index: int) -> Tensor:
        return self.points[self._check_index(index)]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}('{self.path}', {len(self)} sets of {self.num_points} "
            f"points from {self.num_frames} frames, every={self.every}, "
            f"merge_views={self.merge_views})"
        )
