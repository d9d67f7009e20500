"""Object crops for the reconstruction pre-training of the crop encoders.

Paper, supplementary "Pre-Trained Models": *"We extracted all objects from the scene at every
10th time step to train these vision networks using a reconstruction loss."* The crops are
made exactly as the node features are (:func:`~sir_pyg.data.transforms.extract_crops` on the
masks of :class:`~sir_pyg.data.transforms.ExtractInstances`), so the encoder is pre-trained on
the inputs it later embeds.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
from torch import Tensor

from sir_pyg import constants as c
from sir_pyg.data.transforms.crop_features import extract_crops
from sir_pyg.encoders._utils import check_positive_int
from sir_pyg.pretrain._frames import (
    ObjectDatasetBase,
    check_every,
    is_excluded,
    iter_frames,
    name_filter,
)

__all__ = ["ObjectCropDataset"]


def _to_uint8(images: Tensor) -> Tensor:
    return images.mul(255.0).round_().clamp_(0, 255).to(torch.uint8)


class ObjectCropDataset(ObjectDatasetBase):
    r"""Every object of every view at every :obj:`every`-th step of every demo, as a square
    crop and its crop-space mask, held in memory as ``uint8``.

    Crops come from :func:`~sir_pyg.data.transforms.extract_crops` (batched over the objects
    of a view): the object's mask is dilated by :obj:`dilation` pixels, everything outside it
    is black, and the square around it is resampled to :obj:`crop_size`. The mask of a sample
    is the same dilated mask resampled the same way (``extract_crops`` of a white image), i.e.
    the region of the crop that is *not* blacked out: 1 inside, 0 outside, fractional on the
    resampled border. The crop is therefore black wherever the mask is 0.

    Args:
        path (str or os.PathLike): The demo HDF5 file (:class:`~sir_pyg.data.hdf5.DemoReader`
            layout with depth, instance segmentation and camera matrices).
        cameras (list[str], optional): Cameras to read. (default: :obj:`None`, all)
        every (int, optional): Use steps ``0, every, 2·every, ...`` of each demo.
            (default: :obj:`10`)
        crop_size (int, optional): Side of the square crops. (default: :obj:`64`)
        dilation (int, optional): Mask dilation in pixels before cropping.
            (default: :obj:`2`)
        min_pixels (int, optional): Masks with fewer pixels after cleaning are dropped.
            (default: :obj:`10`)
        opening (int, optional): Side of the opening that cleans the masks (``0``/``1``:
            none). (default: :obj:`3`)
        exclude (tuple[str, ...], optional): Instance names (or :mod:`fnmatch` patterns such
            as ``"wall*"``) to leave out. (default: :obj:`()`)
        progress (bool, optional): Show a tqdm progress bar while reading.
            (default: :obj:`True`)

    Attributes:
        crops: ``[M, 3, S, S]`` uint8.
        masks: ``[M, 1, S, S]`` uint8 (255 = inside).
        (and the sample sources of :class:`~sir_pyg.pretrain._frames.ObjectDatasetBase`)

    Raises:
        FileNotFoundError: :obj:`path` does not exist.
        ValueError: a bad argument, or the file yields no crop at all.

    Shapes:
        - **item:** ``(crop, mask)``: float :math:`(3, S, S)` in :math:`[0, 1]` and float
          :math:`(1, S, S)` in :math:`[0, 1]`
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        cameras: list[str] | None = None,
        every: int = 10,
        crop_size: int = 64,
        dilation: int = 2,
        min_pixels: int = 10,
        opening: int = 3,
        exclude: Sequence[str] = (),
        progress: bool = True,
    ) -> None:
        super().__init__(path)
        self.cameras = list(cameras) if cameras is not None else None
        self.every = check_every(every)
        self.crop_size = check_positive_int("crop_size", crop_size)
        if isinstance(dilation, bool) or not isinstance(dilation, int) or dilation < 0:
            raise ValueError(f"`dilation` must be an int >= 0, got {dilation!r}")
        self.dilation = dilation
        self.min_pixels = check_positive_int("min_pixels", min_pixels)
        self.opening = opening
        self.exclude = name_filter(exclude)

        crops: list[Tensor] = []
        masks: list[Tensor] = []
        demo_index: list[int] = []
        steps: list[int] = []
        cams: list[str] = []
        names: list[str] = []
        frames = iter_frames(
            self.path, self.cameras, every, min_pixels, opening, "object crops", progress
        )
        for frame in frames:
            self.num_frames += 1
            for cam, view in frame.views.items():
                keep = [i for i, n in enumerate(view[c.NAMES]) if not is_excluded(n, self.exclude)]
                if not keep:
                    continue
                mask = view.mask[keep]
                crops.append(_to_uint8(extract_crops(view.rgb, mask, crop_size, dilation)))
                white = torch.full_like(view.rgb, 255)
                inside = extract_crops(white, mask, crop_size, dilation)[:, :1]
                masks.append(_to_uint8(inside))
                demo_index += [frame.demo_index] * len(keep)
                steps += [frame.step] * len(keep)
                cams += [cam] * len(keep)
                names += [view[c.NAMES][i] for i in keep]
        self._set_sources(demo_index, steps, cams, names)
        if not crops:
            raise self._no_sample(
                "object crop",
                f"every={every}, cameras={self.cameras}, min_pixels={min_pixels}, "
                f"exclude={list(self.exclude)}",
            )
        self.crops = torch.cat(crops)
        self.masks = torch.cat(masks)

    def __getitem__(self, index: int) -> tuple[Tensor, Tensor]:
        i = self._check_index(index)
        return self.crops[i].float().div_(255.0), self.masks[i].float().div_(255.0)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}('{self.path}', {len(self)} crops of {self.crop_size}px from "
            f"{self.num_frames} frames, every={self.every})"
        )
