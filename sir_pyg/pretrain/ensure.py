"""Pre-train a missing node-feature encoder (so the main job needs no downloaded assets)."""

from __future__ import annotations

from pathlib import Path

import lightning as L

from sir_pyg.data.datamodule import EncoderPretraining
from sir_pyg.pretrain.crop_autoencoder import CropPretrainModule
from sir_pyg.pretrain.datamodule import ObjectDataModule
from sir_pyg.pretrain.point_autoencoder import PointPretrainModule


def ensure_encoder(
    kind: str,
    path: str | Path,
    data_path: str | Path,
    embedding_dim: int,
    settings: EncoderPretraining,
    cameras: list[str] | None = None,
    log_dir: str | Path | None = None,
) -> Path:
    """Train and export the ``kind`` (``crops`` or ``points``) encoder to ``path`` from the
    demos in ``data_path`` unless ``path`` exists; returns ``path``."""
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
        kind=kind,  # type: ignore[arg-type]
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
