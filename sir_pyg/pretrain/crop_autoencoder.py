"""LightningModule that pre-trains a crop encoder (ResNet8 or ResNet18) by reconstruction."""

from __future__ import annotations

from typing import Any, Literal

import torch
from torch import Tensor, nn
from torchvision.utils import make_grid

from sir_pyg.encoders.crop_decoder import CropAutoencoder, CropDecoder
from sir_pyg.encoders.resnet8 import ResNet8
from sir_pyg.encoders.resnet18 import ResNet18Encoder
from sir_pyg.pretrain._base import EncoderPretrainModule

__all__ = ["CropPretrainModule"]

ENCODERS = ("resnet8", "resnet18")


class CropPretrainModule(EncoderPretrainModule):
    r"""Pre-trains a crop encoder with :class:`~sir_pyg.encoders.CropAutoencoder`: the
    encoder's embedding is decoded by a :class:`~sir_pyg.encoders.CropDecoder` back to the
    crop, with the pixel MSE weighted 1 inside the crop's mask and :obj:`background_weight`
    outside it. Paper, supplementary "Pre-Trained Models": ResNet18 with a 256-d embedding
    for Cropped-Image-Features alone, ResNet8 with a 37-d embedding when combined with
    BB-Coordinates.

    Batches are ``(crops [B, 3, S, S], masks [B, 1, S, S])`` as made by
    :class:`~sir_pyg.pretrain.ObjectDataModule` with ``kind="crops"``. When training ends the
    encoder is written with :func:`~sir_pyg.encoders.save_encoder` (see
    :class:`~sir_pyg.pretrain._base.EncoderPretrainModule`); the checkpoint feeds
    :class:`~sir_pyg.data.transforms.AddCropFeatures`. With a logger that has ``add_image``
    (TensorBoard), the first validation batch of each epoch logs a grid ``val/reconstruction``
    (top row crops, bottom row reconstructions).

    Args:
        encoder (str, optional): ``"resnet8"`` (:class:`~sir_pyg.encoders.ResNet8`) or
            ``"resnet18"`` (:class:`~sir_pyg.encoders.ResNet18Encoder`).
            (default: :obj:`"resnet8"`)
        embedding_dim (int, optional): Size of the embedding. (default: :obj:`37`)
        crop_size (int, optional): Side of the crops; a multiple of
            :math:`2^{\text{len(decoder\_widths)} + 1}` (16 by default). Must equal the data
            module's. (default: :obj:`64`)
        lr (float, optional): AdamW learning rate. (default: :obj:`1e-3`)
        weight_decay (float, optional): AdamW weight decay. (default: :obj:`1e-4`)
        background_weight (float, optional): Loss weight of the pixels outside the mask.
            (default: :obj:`0.1`)
        export_path (str, optional): Where to write the frozen encoder.
            (default: :obj:`None`, ``<trainer.log_dir>/encoder.pt``)
        encoder_widths (list[int], optional): Stage widths of the ResNet8 (not for
            ResNet18). (default: :obj:`None`, ResNet8's ``(32, 64, 128)``)
        decoder_widths (list[int], optional): Widths of the decoder stages.
            (default: :obj:`None`, ``(128, 64, 32)``)
        pretrained (bool, optional): Start the ResNet18 from torchvision's ImageNet weights
            (downloads them the first time). (default: :obj:`False`)
        log_images (int, optional): Crops shown in the reconstruction grid; ``0`` disables
            it. (default: :obj:`8`)
    """

    autoencoder: CropAutoencoder

    def __init__(
        self,
        encoder: Literal["resnet8", "resnet18"] = "resnet8",
        embedding_dim: int = 37,
        crop_size: int = 64,
        lr: float = 1e-3,
        weight_decay: float = 1e-4,
        background_weight: float = 0.1,
        export_path: str | None = None,
        encoder_widths: list[int] | None = None,
        decoder_widths: list[int] | None = None,
        pretrained: bool = False,
        log_images: int = 8,
    ) -> None:
        super().__init__(lr, weight_decay, export_path)
        self.save_hyperparameters()
        net: nn.Module
        if encoder == "resnet8":
            if pretrained:
                raise ValueError("`pretrained` weights exist for encoder='resnet18' only")
            net = (
                ResNet8(embedding_dim=embedding_dim)
                if encoder_widths is None
                else ResNet8(embedding_dim=embedding_dim, widths=encoder_widths)
            )
        elif encoder == "resnet18":
            if encoder_widths is not None:
                raise ValueError("`encoder_widths` applies to encoder='resnet8' only")
            net = ResNet18Encoder(embedding_dim=embedding_dim, pretrained=pretrained)
        else:
            raise ValueError(f"`encoder` must be one of {ENCODERS}, got {encoder!r}")
        decoder = (
            CropDecoder(embedding_dim, out_size=crop_size)
            if decoder_widths is None
            else CropDecoder(embedding_dim, out_size=crop_size, widths=decoder_widths)
        )
        self.autoencoder = CropAutoencoder(net, decoder, background_weight)
        self.crop_size = crop_size
        self.log_images = max(int(log_images), 0)

    def forward(self, crops: Tensor) -> Tensor:
        """The embeddings ``[B, embedding_dim]`` of crops ``[B, 3, S, S]``."""
        return self.encoder(crops)

    def batch_loss(self, batch: Any) -> tuple[Tensor, int]:
        crops, masks = batch
        return self.autoencoder.loss(crops, masks), int(crops.size(0))

    def on_fit_start(self) -> None:
        """Refuse a data module whose kind or crop size does not fit the model."""
        datamodule = getattr(self.trainer, "datamodule", None)
        kind = getattr(datamodule, "kind", "crops")
        if kind != "crops":
            raise ValueError(f"{type(self).__name__} needs crops, the data module gives {kind!r}")
        size = getattr(datamodule, "crop_size", self.crop_size)
        if size != self.crop_size:
            raise ValueError(
                f"the data module's crop_size ({size}) differs from the model's "
                f"({self.crop_size}); set --data.init_args.crop_size and "
                "--model.init_args.crop_size to the same value"
            )

    def validation_step(self, batch: Any, batch_idx: int) -> Tensor:
        loss = super().validation_step(batch, batch_idx)
        if batch_idx == 0 and self.log_images and not self.trainer.sanity_checking:
            self._log_reconstructions(batch[0][: self.log_images])
        return loss

    @torch.no_grad()
    def _log_reconstructions(self, crops: Tensor) -> None:
        experiment = getattr(self.logger, "experiment", None) if self.logger else None
        add_image = getattr(experiment, "add_image", None)
        if not callable(add_image) or not self.trainer.is_global_zero:
            return
        recon, _ = self.autoencoder(crops)
        grid = make_grid(torch.cat([crops, recon]).float().cpu(), nrow=crops.size(0), padding=2)
        add_image("val/reconstruction", grid, self.global_step)
