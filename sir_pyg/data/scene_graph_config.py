"""A serialisable description of how observations become scene graphs (cache key, CLI)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from torch_geometric.transforms import BaseTransform, Compose

from sir_pyg.data.transforms import edge_feature_dim, node_feature_dim, scene_graph_transform
from sir_pyg.data.vocabulary import LabelVocabulary
from sir_pyg.encoders.inference import ENCODER_PRECISIONS, resolve_precision

REPRESENTATIONS = ("graph", "image", "pointcloud", "image_pointcloud")


@dataclass(frozen=True)
class SceneGraphConfig:
    """Everything that decides a processed scene graph; its :meth:`digest` keys the cache.

    Args:
        modalities: subset of ``("label", "box", "crop", "points")``.
        views: ``"split"`` or ``"fusion"``.
        cameras: cameras to use, in order.
        labels: label vocabulary (one-hot order) for the ``label`` modality.
        aliases: instance name → label name.
        other_label: catch-all label for unknown instances (``None``: unknown is an error).
        crop_encoder: checkpoint path of the frozen crop encoder (``crop`` modality).
        point_encoder: checkpoint path of the frozen PointNet (``points`` modality).
        crop_dim: width of the crop encoder's output (sizes the model).
        point_dim: width of the point encoder's output.
        min_pixels: minimum cleaned mask size.
        opening: opening kernel side.
        num_points: points sampled per object.
        representation: ``graph`` (scene graphs, the default) or the baselines' raw
            observations ``image`` (``image [1, V, 3, H, W]``), ``pointcloud``
            (``points [1, P, 6]``) or ``image_pointcloud`` (both).
        cloud_points: points of the baselines' scene point cloud.
        workspace_bounds: ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` crop of that cloud.
        encoder_precision: dtype the frozen node encoders run in, ``"float32"``,
            ``"bfloat16"`` or ``"auto"`` (bfloat16 where the CPU has native bfloat16
            units, e.g. AMX: ~3× faster crop features, embeddings within 0.3 %); the
            cache key uses the resolved dtype, so a cache is never reused across them.
        segmenter: checkpoint of the learned instance segmenter
            (:mod:`sir_pyg.encoders.instance_segmenter`): nodes come from its predicted
            masks, not the observation's segmentation (RGB-D alone); ``None`` uses the
            simulator's masks. Trained by the ``pretrain`` stage when missing.
        min_confidence: predicted instances below this mean probability are dropped.
    """

    modalities: tuple[str, ...] = ("label", "box")
    views: str = "split"
    cameras: tuple[str, ...] = ("agentview_left", "agentview_right")
    labels: tuple[str, ...] = ()
    aliases: dict[str, str] = field(default_factory=dict)
    other_label: str | None = None
    crop_encoder: str | None = None
    point_encoder: str | None = None
    crop_dim: int = 0
    point_dim: int = 0
    min_pixels: int = 10
    opening: int = 3
    num_points: int = 256
    representation: str = "graph"
    cloud_points: int = 1024
    workspace_bounds: tuple[tuple[float, float, float], ...] | None = None
    encoder_precision: str = "auto"
    segmenter: str | None = None
    min_confidence: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.min_confidence, bool) or not (
            isinstance(self.min_confidence, (int, float)) and 0.0 <= self.min_confidence <= 1.0
        ):
            raise ValueError(
                f"scene_graph.min_confidence must be a number in [0, 1], got "
                f"{self.min_confidence!r}"
            )
        if self.encoder_precision not in ENCODER_PRECISIONS:
            raise ValueError(
                f"scene_graph.encoder_precision must be one of {ENCODER_PRECISIONS}, "
                f"got {self.encoder_precision!r}"
            )
        if self.representation not in REPRESENTATIONS:
            raise ValueError(
                f"scene_graph.representation must be one of {REPRESENTATIONS}, "
                f"got {self.representation!r}"
            )
        if self.views not in ("split", "fusion"):
            raise ValueError(f"scene_graph.views must be 'split' or 'fusion', got {self.views!r}")

    @classmethod
    def from_dict(cls, settings: dict[str, Any]) -> SceneGraphConfig:
        """The config of plain settings (a checkpoint's ``scene_graph`` hyperparameters:
        lists where the fields hold tuples).

        Raises:
            ValueError: an unknown setting (named), or an invalid value.
        """
        unknown = sorted(set(settings) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"scene_graph: unknown settings {unknown}")

        def conv(v: Any) -> Any:
            return tuple(conv(x) for x in v) if isinstance(v, list) else v

        return cls(**{k: conv(v) for k, v in settings.items()})

    @property
    def single(self) -> bool:
        """Whether a sample is one ``Data`` (Fusion Graph, baselines) rather than a dict of
        per-view graphs."""
        return self.views == "fusion" or self.representation != "graph"

    def vocabulary(self) -> LabelVocabulary | None:
        if not self.labels:
            return None
        return LabelVocabulary(self.labels, self.aliases, self.other_label)

    def build_transform(self) -> Compose:
        """The transform chain (loads encoder checkpoints)."""
        if self.representation != "graph":
            return Compose([self._raw_transform()])
        return scene_graph_transform(
            self.modalities,
            vocabulary=self.vocabulary(),
            crop_encoder=self.crop_encoder,
            point_encoder=self.point_encoder,
            views=self.views,
            cameras=list(self.cameras),
            min_pixels=self.min_pixels,
            opening=self.opening,
            num_points=self.num_points,
            encoder_precision=self.encoder_precision,
            segmenter=self.segmenter,
            min_confidence=self.min_confidence,
        )

    def uses(self, encoder: str) -> bool:
        """Whether ``crop_encoder`` / ``point_encoder`` / ``segmenter`` is used by these
        settings."""
        if encoder == "segmenter":
            return self.representation == "graph" and self.segmenter is not None
        modality = {"crop_encoder": "crop", "point_encoder": "points"}[encoder]
        return self.representation == "graph" and modality in self.modalities

    def _raw_transform(self) -> BaseTransform:
        from sir_pyg.data.transforms.image_observation import ImageObservation
        from sir_pyg.data.transforms.merge_observations import MergeObservations
        from sir_pyg.data.transforms.point_cloud_observation import PointCloudObservation

        cams = list(self.cameras)
        image = ImageObservation(cams)
        cloud = PointCloudObservation(
            cams,
            num_points=self.cloud_points,
            bounds=self.workspace_bounds,
        )
        if self.representation == "image":
            return image
        if self.representation == "pointcloud":
            return cloud
        return MergeObservations([image, cloud])

    @property
    def node_dim(self) -> int:
        if self.representation != "graph":
            return 0
        return node_feature_dim(
            self.modalities,
            num_labels=len(self.labels),
            crop_dim=self.crop_dim,
            point_dim=self.point_dim,
            num_views=len(self.cameras),
            fusion=self.views == "fusion",
        )

    @property
    def edge_dim(self) -> int:
        if self.representation != "graph":
            return 0
        return edge_feature_dim(self.modalities, len(self.cameras), self.views == "fusion")

    def digest(self) -> str:
        """Hash of the configuration and the contents of the encoder checkpoints it uses."""
        payload = asdict(self)
        if self.uses("crop_encoder") or self.uses("point_encoder"):
            payload["encoder_precision"] = str(resolve_precision(self.encoder_precision))
        else:  # no encoder runs: the setting changes nothing (and old keys stay valid)
            del payload["encoder_precision"]
        if self.segmenter is None:  # the simulator's masks: keys of older caches stay valid
            del payload["segmenter"], payload["min_confidence"]
        for key in ("crop_encoder", "point_encoder", "segmenter"):
            path = payload.get(key)
            if path is not None and self.uses(key):
                payload[key + "_sha256"] = _file_sha256(Path(path))
        blob = json.dumps(payload, sort_keys=True, default=list).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _file_sha256(path: Path) -> str:
    if not path.is_file():
        raise FileNotFoundError(f"encoder checkpoint {str(path)!r} does not exist")
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def source_fingerprint(path: str | Path) -> str:
    """Identity of a source file for cache keys: resolved path, size and mtime."""
    p = Path(path).resolve()
    st = p.stat()
    return f"{p}:{st.st_size}:{st.st_mtime_ns}"
