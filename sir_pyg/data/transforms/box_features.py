"""Bounding-box modality: 4 corners and the centre of each mask, normalised by image size."""

from __future__ import annotations

import torch
from torch import Tensor

from sir_pyg.data.transforms.extract_instances import Views
from sir_pyg.data.transforms.view_nodes import ViewNodes
from sir_pyg.data.transforms.view_transform import ViewTransform


def mask_boxes(masks: Tensor) -> Tensor:
    """Tight pixel boxes ``[N, 4]`` (x0, y0, x1, y1), ``x1``/``y1`` exclusive, of
    ``[N, H, W]`` non-empty bool masks; batched."""
    n, h, w = masks.shape
    cols = masks.any(dim=1)  # [N, W]
    rows = masks.any(dim=2)  # [N, H]
    ar_w = torch.arange(w, device=masks.device)
    ar_h = torch.arange(h, device=masks.device)
    x0 = torch.where(cols, ar_w, w).amin(dim=1)
    x1 = torch.where(cols, ar_w, -1).amax(dim=1) + 1
    y0 = torch.where(rows, ar_h, h).amin(dim=1)
    y1 = torch.where(rows, ar_h, -1).amax(dim=1) + 1
    return torch.stack([x0, y0, x1, y1], dim=1).view(n, 4)


#: Columns of the normalised (x0, y0, x1, y1) box that make the four corners.
_CORNERS = torch.tensor([0, 1, 2, 1, 0, 3, 2, 3])


def box_features(boxes: Tensor, height: int, width: int) -> Tensor:
    """``[N, 10]`` float32: corners (x0,y0), (x1,y0), (x0,y1), (x1,y1) and the centre,
    each divided by (W, H) so values lie in [0, 1]."""
    scale = torch.tensor([width, height, width, height], dtype=torch.float32)
    b = boxes.float() / scale.to(boxes.device)
    centre = (b[:, :2] + b[:, 2:]) / 2
    return torch.cat([b[:, _CORNERS.to(boxes.device)], centre], dim=1)


class AddBoxFeatures(ViewTransform):
    """Adds ``box [N, 4]`` (pixels, exclusive max), ``x_box [N, 10]`` (normalised corners
    and centre) and ``box_centre [N, 2]`` (normalised, used for edge distances)."""

    def transform_view(self, view: ViewNodes, camera: str) -> ViewNodes:
        masks = view.mask
        h, w = masks.shape[-2:]
        if "box" not in view:  # ExtractInstances already stores the cleaned masks' boxes
            view.box = mask_boxes(masks)
        view.x_box = box_features(view.box, h, w)
        view.box_centre = view.x_box[:, 8:10]
        return view

    def forward_many(self, samples: list[Views]) -> list[Views]:
        """All views of many samples with one :func:`box_features` call per image size."""
        copies = [self._copies(sample) for sample in samples]
        by_size: dict[tuple[int, int], list[ViewNodes]] = {}
        for sample in copies:
            for view in sample.values():
                if "box" not in view:
                    view.box = mask_boxes(view.mask)
                h, w = view.mask.shape[-2:]
                by_size.setdefault((int(h), int(w)), []).append(view)
        for (h, w), views in by_size.items():
            feats = box_features(torch.cat([view.box for view in views]), h, w)
            for view, f in zip(views, feats.split([len(view.box) for view in views])):
                view.x_box = f
                view.box_centre = f[:, 8:10]
        return copies

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}()"
