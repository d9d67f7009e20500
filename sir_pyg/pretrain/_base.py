"""What the encoder pre-training modules share: AdamW, loss logging and the export of the
frozen encoder when training ends."""

from __future__ import annotations

import abc
import math
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor, nn

from sir_pyg.encoders.checkpoint import save_encoder

__all__ = ["EncoderPretrainModule"]


def _plain(value: Any) -> Any:
    """``value`` reduced to checkpoint-safe plain data (unknown objects become ``str``)."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Tensor) and value.numel() == 1:
        return _plain(value.item())
    return str(value)


class EncoderPretrainModule(L.LightningModule, abc.ABC):
    """Base of :class:`CropPretrainModule` and :class:`PointPretrainModule`.

    Subclasses set :attr:`autoencoder` (with an ``encoder`` and a ``loss(batch...)``) and
    implement :meth:`batch_loss`. The training step logs ``train/loss`` (per step), the
    validation step ``val/loss`` (per epoch), both with the batch size. When training ends,
    the (last) encoder is written with :func:`~sir_pyg.encoders.save_encoder` to
    :obj:`export_path`, or to ``<trainer.log_dir>/encoder.pt`` when that is ``None``; the
    path is logged and kept in :attr:`exported_path`.

    Args:
        lr (float): AdamW learning rate.
        weight_decay (float): AdamW weight decay.
        export_path (str, optional): Where to write the frozen encoder.
    """

    autoencoder: nn.Module

    def __init__(self, lr: float, weight_decay: float, export_path: str | None) -> None:
        super().__init__()
        if not (isinstance(lr, (int, float)) and lr > 0):
            raise ValueError(f"`lr` must be a positive number, got {lr!r}")
        if not (isinstance(weight_decay, (int, float)) and weight_decay >= 0):
            raise ValueError(f"`weight_decay` must be a number >= 0, got {weight_decay!r}")
        self.lr = float(lr)
        self.weight_decay = float(weight_decay)
        self.export_path = export_path
        self.exported_path: Path | None = None

    @property
    def encoder(self) -> nn.Module:
        """The encoder being pre-trained (the module that is exported)."""
        encoder = self.autoencoder.encoder
        assert isinstance(encoder, nn.Module)
        return encoder

    @abc.abstractmethod
    def batch_loss(self, batch: Any) -> tuple[Tensor, int]:
        """The loss of ``batch`` and its batch size."""

    def training_step(self, batch: Any, batch_idx: int) -> Tensor:
        loss, size = self.batch_loss(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=size)
        return loss

    def validation_step(self, batch: Any, batch_idx: int) -> Tensor:
        loss, size = self.batch_loss(batch)
        self.log("val/loss", loss, prog_bar=True, batch_size=size)
        return loss

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.AdamW(self.parameters(), lr=self.lr, weight_decay=self.weight_decay)

    def export_target(self) -> Path:
        """Where :meth:`on_train_end` writes the encoder."""
        if self.export_path is not None:
            return Path(self.export_path)
        trainer = self.trainer
        log_dir = trainer.log_dir or trainer.default_root_dir
        return Path(log_dir) / "encoder.pt"

    def export_meta(self) -> dict[str, Any]:
        """Plain-data training record stored in the encoder checkpoint's ``meta``."""
        trainer = self.trainer
        metrics = trainer.callback_metrics
        meta: dict[str, Any] = {
            "pretrained_by": type(self).__name__,
            "hparams": _plain(dict(self.hparams)),
            "epochs": int(trainer.current_epoch),
            "global_step": int(trainer.global_step),
            "train_loss": _plain(metrics.get("train/loss")),
            "val_loss": _plain(metrics.get("val/loss")),
        }
        describe = getattr(getattr(trainer, "datamodule", None), "describe", None)
        if callable(describe):
            meta["data"] = _plain(describe())
        return meta

    def on_train_end(self) -> None:
        """Write the frozen encoder (global rank 0 only) and log where."""
        path = self.export_target()
        if self.trainer.is_global_zero:
            save_encoder(self.encoder, path, meta=self.export_meta())
            rank_zero_info(
                f"{type(self).__name__}: saved the {type(self.encoder).__name__} encoder to {path}"
            )
        self.exported_path = path
