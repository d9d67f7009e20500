"""A serialisable description of how observations become scene graphs (cache key, CLI)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from torch_geometric.transforms import Compose

from sir_pyg.data.transforms import edge_feature_dim, node_feature_dim, scene_graph_transform
from sir_pyg.data.vocabulary import LabelVocabulary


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

    def vocabulary(self) -> LabelVocabulary | None:
        if not self.labels:
            return None
        return LabelVocabulary(self.labels, self.aliases, self.other_label)

    def build_transform(self) -> Compose:
        """The transform chain (loads encoder checkpoints)."""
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
        )

    @property
    def node_dim(self) -> int:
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
        return edge_feature_dim(self.modalities, len(self.cameras), self.views == "fusion")

    def digest(self) -> str:
        """Hash of the configuration and the contents of the encoder checkpoints it uses."""
        payload = asdict(self)
        for key in ("crop_encoder", "point_encoder"):
            path = payload[key]
            if path is not None:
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
