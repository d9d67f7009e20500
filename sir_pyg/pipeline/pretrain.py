"""Stage 2 of the main job: the node-feature encoders the scene graphs need (crop ResNet,
PointNet), pre-trained as autoencoders on the demo file's object crops / points, so the main
job needs no downloaded weights; also the crop encoder an image policy starts from
(``model.image.backbone: crop_encoder``, the "own pre-trained image" row)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import lightning as L
from lightning.pytorch.utilities import rank_zero_info

from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.pretrain.crop_autoencoder import ENCODERS, CropPretrainModule
from sir_pyg.pretrain.datamodule import ObjectDataModule
from sir_pyg.pretrain.point_autoencoder import PointPretrainModule
from sir_pyg.pretrain.segmenter import SegmenterTraining, train_segmenter

#: The config key of the settings (``pretrain:`` beside ``data:`` in ``conf/sir.yaml``).
KEY = "pretrain"

EncoderKind = Literal["crops", "points"]

#: Embedding size of a crop encoder trained for an image policy's backbone: the paper's
#: ResNet8 crop encoder (37, the length of the label vectors it stands in for).
IMAGE_BACKBONE_DIM = 37


@dataclass(frozen=True)
class EncoderPretraining:
    """How the pre-training stage trains a missing encoder. Checked when built.

    Args:
        max_epochs: training epochs. (default: ``5``)
        batch_size: objects per batch. (default: ``128``)
        every: use every ``every``-th demo step (the paper: 10). (default: ``10``)
        crop_encoder: ``resnet8`` or ``resnet18``. (default: ``"resnet8"``)
        seed: training seed. (default: ``0``)
    """

    max_epochs: int = 5
    batch_size: int = 128
    every: int = 10
    crop_encoder: str = "resnet8"
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("max_epochs", "batch_size", "every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{KEY}.{name} must be an int >= 1, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"{KEY}.seed must be an int >= 0, got {self.seed!r}")
        if self.crop_encoder not in ENCODERS:
            raise ValueError(
                f"{KEY}.crop_encoder must be one of {ENCODERS}, got {self.crop_encoder!r}"
            )


def ensure_encoder(
    kind: EncoderKind,
    path: str | Path,
    data_path: str | Path,
    embedding_dim: int,
    settings: EncoderPretraining,
    cameras: list[str] | None = None,
    log_dir: str | Path | None = None,
) -> Path:
    """Train and export the ``kind`` (``crops`` or ``points``) encoder to ``path`` from the
    demos in ``data_path`` unless ``path`` exists; returns ``path``.

    The checkpoint is written once training has finished, and replaced whole
    (:func:`~sir_pyg.encoders.checkpoint.save_encoder`), so a killed run leaves no
    checkpoint and the next one trains again from the start.
    """
    target = Path(path)
    if target.is_file():
        return target
    if kind not in ("crops", "points"):
        raise ValueError(f"encoder kind must be 'crops' or 'points', got {kind!r}")
    L.seed_everything(settings.seed, workers=True, verbose=False)
    module: L.LightningModule
    if kind == "crops":
        module = CropPretrainModule(
            encoder=settings.crop_encoder,  # type: ignore[arg-type]
            embedding_dim=embedding_dim,
            export_path=str(target),
            log_images=0,
        )
    else:
        module = PointPretrainModule(embedding_dim=embedding_dim, export_path=str(target))
    data = ObjectDataModule(
        str(data_path),
        kind=kind,
        batch_size=settings.batch_size,
        every=settings.every,
        cameras=cameras,
    )
    trainer = L.Trainer(
        max_epochs=settings.max_epochs,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        default_root_dir=str(log_dir or target.parent),
    )
    trainer.fit(module, datamodule=data)
    if not target.is_file():
        raise RuntimeError(f"encoder pre-training finished but wrote no {target}")
    return target


def pretrain_encoders(
    data_path: str | Path,
    scene_graph: SceneGraphConfig,
    settings: EncoderPretraining | None = None,
    segmenter: SegmenterTraining | None = None,
    image_backbone: str | Path | None = None,
) -> dict[str, Path]:
    """Make sure every encoder checkpoint that ``scene_graph`` names exists, and the one
    ``image_backbone`` names, training the missing ones from ``data_path`` with
    ``settings``. Idempotent: existing checkpoints are kept as they are.

    Args:
        data_path: the demo file.
        scene_graph: the scene-graph settings (which modalities, which checkpoint paths).
        settings: how to train a missing one; ``None``: a missing one is an error.
            (default: ``None``)
        segmenter: how to train a missing instance segmenter
            (``scene_graph.segmenter``, :func:`~sir_pyg.pretrain.segmenter.train_segmenter`,
            on the demo file's renders and segmentation); ``None``: a missing one is an
            error. (default: ``None``)
        image_backbone: the crop-encoder checkpoint an image policy starts from
            (``model.image.pretrained`` with ``backbone: crop_encoder``); a missing one is
            trained as the scene graphs' crop encoder is, a ResNet8 with a
            :data:`IMAGE_BACKBONE_DIM`-d embedding, on the object crops of the scene
            graphs' cameras. ``lightning fit`` runs this before it builds the model, which
            reads the file (:class:`sir_pyg.cli.SirCLI`). (default: ``None``)

    Returns:
        ``{"crop_encoder": path, "point_encoder": path, "segmenter": path,
        "image_backbone": path}`` for the checkpoints used.

    Raises:
        FileNotFoundError: a checkpoint is missing and its settings are ``None``, or the
            demo file is missing.
        ValueError: ``image_backbone`` is missing and ``settings`` train another crop
            encoder than a ResNet8.
    """
    done: dict[str, Path] = {}
    for kind, key, path, dim in (
        ("crops", "crop_encoder", scene_graph.crop_encoder, scene_graph.crop_dim),
        ("points", "point_encoder", scene_graph.point_encoder, scene_graph.point_dim),
    ):
        if path is None or not scene_graph.uses(key):
            continue
        if Path(path).is_file():
            done[key] = Path(path)
            continue
        if settings is None:
            raise FileNotFoundError(
                f"encoder checkpoint {path!r} (data.scene_graph.{key}) does not exist; "
                f"pre-train it (conf/pretrain/) or set {KEY}"
            )
        if not Path(data_path).is_file():
            raise FileNotFoundError(
                f"demo file {str(data_path)!r} does not exist: the {kind} encoder is "
                "pre-trained from it (run the collection stage first)"
            )
        rank_zero_info(f"pre-training the {kind} encoder -> {path}")
        kind_: EncoderKind = "crops" if kind == "crops" else "points"
        done[key] = ensure_encoder(kind_, path, data_path, dim, settings, list(scene_graph.cameras))
    if scene_graph.uses("segmenter"):
        assert scene_graph.segmenter is not None
        seg_path = Path(scene_graph.segmenter)
        if not seg_path.is_file():
            if segmenter is None:
                raise FileNotFoundError(
                    f"segmenter checkpoint {str(seg_path)!r} (data.scene_graph.segmenter) does "
                    "not exist; train it (python -m sir_pyg.pipeline pretrain) or set "
                    "segmenter: (its training settings)"
                )
            if not Path(data_path).is_file():
                raise FileNotFoundError(
                    f"demo file {str(data_path)!r} does not exist: the segmenter is trained "
                    "from it (run the collection stage first)"
                )
            rank_zero_info(f"training the instance segmenter -> {seg_path}")
            train_segmenter(data_path, seg_path, segmenter, list(scene_graph.cameras))
        done["segmenter"] = seg_path
    if image_backbone is not None:
        done["image_backbone"] = _image_backbone(
            data_path, Path(image_backbone), settings, scene_graph
        )
    return done


def _image_backbone(
    data_path: str | Path,
    path: Path,
    settings: EncoderPretraining | None,
    scene_graph: SceneGraphConfig,
) -> Path:
    """``path``, the crop encoder of an image policy, trained when missing."""
    if path.is_file():
        return path
    if settings is None:
        raise FileNotFoundError(
            f"crop-encoder checkpoint {str(path)!r} (model.image.pretrained) does not exist; "
            f"set {KEY}: (its training settings, as in conf/sir.yaml) and `lightning fit` or "
            "`python -m sir_pyg.pipeline pretrain` with the same configs trains it"
        )
    if settings.crop_encoder != "resnet8":
        raise ValueError(
            f"{KEY}.crop_encoder must be 'resnet8' to train {str(path)!r} "
            f"(model.image.pretrained: backbone crop_encoder fine-tunes a ResNet8), got "
            f"{settings.crop_encoder!r}"
        )
    if not Path(data_path).is_file():
        raise FileNotFoundError(
            f"demo file {str(data_path)!r} does not exist: the image policy's crop encoder is "
            "pre-trained from it (run the collection stage first)"
        )
    rank_zero_info(f"pre-training the image policy's crop encoder -> {path}")
    cameras = list(scene_graph.cameras)
    return ensure_encoder("crops", path, data_path, IMAGE_BACKBONE_DIM, settings, cameras)
