"""Scene-graph transforms: observations → per-view node sets → Split-View / Fusion graphs.

Each is a :class:`torch_geometric.transforms.BaseTransform` that never mutates its input;
chain them with :class:`torch_geometric.transforms.Compose` or use
:func:`scene_graph_transform`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torch import nn
from torch_geometric.transforms import BaseTransform, Compose

from sir_pyg.data.transforms.box_features import AddBoxFeatures, box_features, mask_boxes
from sir_pyg.data.transforms.build_graph import (
    BuildFusionGraph,
    BuildSplitViewGraphs,
    edge_feature_dim,
    node_feature_dim,
)
from sir_pyg.data.transforms.crop_features import (
    AddCropFeatures,
    extract_crops,
    extract_crops_many,
)
from sir_pyg.data.transforms.extract_instances import (
    ExtractInstances,
    Views,
    binary_dilation,
    binary_opening,
)
from sir_pyg.data.transforms.image_observation import ImageObservation
from sir_pyg.data.transforms.label_features import AddLabelFeatures
from sir_pyg.data.transforms.merge_observations import MergeObservations
from sir_pyg.data.transforms.point_cloud_observation import PointCloudObservation
from sir_pyg.data.transforms.point_features import AddPointFeatures, backproject
from sir_pyg.data.transforms.view_nodes import ViewNodes
from sir_pyg.data.transforms.view_transform import EncodedViewTransform, ViewTransform
from sir_pyg.data.vocabulary import LabelVocabulary


def scene_graph_transform(
    modalities: Sequence[str],
    vocabulary: LabelVocabulary | None = None,
    crop_encoder: nn.Module | str | Path | None = None,
    point_encoder: nn.Module | str | Path | None = None,
    views: str = "split",
    cameras: list[str] | None = None,
    min_pixels: int = 10,
    opening: int = 3,
    num_points: int = 256,
    encoder_precision: str = "float32",
    segmenter: str | None = None,
    min_confidence: float = 0.5,
) -> Compose:
    """The standard chain: :class:`ExtractInstances` → the modality transforms → a builder.

    Args:
        modalities: subset of ``("label", "box", "crop", "points")``.
        vocabulary: needed for ``label``. (default: ``None``)
        crop_encoder: needed for ``crop``. (default: ``None``)
        point_encoder: needed for ``points``. (default: ``None``)
        views: ``"split"`` (dict of per-camera graphs) or ``"fusion"`` (one graph).
            (default: ``"split"``)
        cameras: cameras to use (default: all).
        min_pixels: minimum mask size after cleaning. (default: ``10``)
        opening: opening kernel size. (default: ``3``)
        num_points: points per object for ``points``. (default: ``256``)
        segmenter: an :class:`~sir_pyg.encoders.instance_segmenter.InstanceSegmenter`
            checkpoint: nodes come from its predicted masks
            (:class:`~sir_pyg.data.transforms.predicted_instances.PredictedInstances`)
            instead of the observation's segmentation. (default: ``None``)
        min_confidence: with ``segmenter``, predicted instances below this mean
            probability are dropped. (default: ``0.5``)
        encoder_precision: dtype of the encoders' inference copies when given as
            checkpoint paths: ``"float32"``, ``"bfloat16"`` or ``"auto"``
            (:func:`~sir_pyg.encoders.inference.resolve_precision`). (default: ``"float32"``)
    """
    mods = set(modalities)
    chain: list[BaseTransform]
    if segmenter is not None:
        from sir_pyg.data.transforms.predicted_instances import PredictedInstances

        chain = [
            PredictedInstances(
                segmenter, cameras, min_pixels, opening, min_confidence=min_confidence
            )
        ]
    else:
        chain = [ExtractInstances(cameras, min_pixels, opening)]
    if "label" in mods:
        if vocabulary is None:
            raise ValueError("the 'label' modality needs a `vocabulary`")
        chain.append(AddLabelFeatures(vocabulary))
    if "box" in mods:
        chain.append(AddBoxFeatures())
    if "crop" in mods:
        if crop_encoder is None:
            raise ValueError("the 'crop' modality needs a `crop_encoder`")
        chain.append(AddCropFeatures(crop_encoder, precision=encoder_precision))
    if "points" in mods:
        if point_encoder is None:
            raise ValueError("the 'points' modality needs a `point_encoder`")
        chain.append(AddPointFeatures(point_encoder, num_points, precision=encoder_precision))
    if views == "split":
        chain.append(BuildSplitViewGraphs(modalities))
    elif views == "fusion":
        chain.append(BuildFusionGraph(modalities))
    else:
        raise ValueError(f"`views` must be 'split' or 'fusion', got {views!r}")
    return Compose(chain)


def apply_many(transform: BaseTransform, samples: list[Any]) -> list[Any]:
    """Apply ``transform`` (a transform or a ``Compose``) to many samples, letting stages
    with a ``forward_many`` batch across all of them (the instance extraction, label,
    box and encoder modalities, the Split-View and Fusion builders). Equals
    ``[transform(s) for s in samples]``."""
    stages = transform.transforms if isinstance(transform, Compose) else [transform]
    for stage in stages:
        many = getattr(stage, "forward_many", None)
        samples = many(samples) if many is not None else [stage(s) for s in samples]
    return samples


__all__ = [
    "AddBoxFeatures",
    "AddCropFeatures",
    "AddLabelFeatures",
    "AddPointFeatures",
    "BuildFusionGraph",
    "BuildSplitViewGraphs",
    "EncodedViewTransform",
    "ExtractInstances",
    "ImageObservation",
    "LabelVocabulary",
    "MergeObservations",
    "PointCloudObservation",
    "ViewNodes",
    "ViewTransform",
    "Views",
    "apply_many",
    "backproject",
    "binary_dilation",
    "binary_opening",
    "box_features",
    "edge_feature_dim",
    "extract_crops",
    "extract_crops_many",
    "mask_boxes",
    "node_feature_dim",
    "scene_graph_transform",
]
