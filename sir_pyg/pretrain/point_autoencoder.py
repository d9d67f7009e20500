"""LightningModule that pre-trains the PointNet encoder by Chamfer reconstruction."""

from __future__ import annotations

from typing import Any

from torch import Tensor

from sir_pyg.encoders.pointnet import PointAutoencoder, PointNetDecoder, PointNetEncoder
from sir_pyg.pretrain._base import EncoderPretrainModule

__all__ = ["PointPretrainModule"]


class PointPretrainModule(EncoderPretrainModule):
    r"""Pre-trains a :class:`~sir_pyg.encoders.PointNetEncoder` with
    :class:`~sir_pyg.encoders.PointAutoencoder`: the embedding is decoded by a
    :class:`~sir_pyg.encoders.PointNetDecoder` to :obj:`num_points` points and compared with
    the input set by the Chamfer distance (paper: *"trained on an object point cloud
    reconstruction task, using a Chamfer distance loss"*).

    Batches are centred point sets ``[B, P, 3]`` as made by
    :class:`~sir_pyg.pretrain.ObjectDataModule` with ``kind="points"``. When training ends the
    encoder is written with :func:`~sir_pyg.encoders.save_encoder`; the checkpoint feeds
    :class:`~sir_pyg.data.transforms.AddPointFeatures`.

    Args:
        embedding_dim (int, optional): Size of the embedding. (default: :obj:`64`)
        num_points (int, optional): Points the decoder outputs; best equal to the data's
            points per set. (default: :obj:`256`)
        lr (float, optional): AdamW learning rate. (default: :obj:`1e-3`)
        weight_decay (float, optional): AdamW weight decay. (default: :obj:`1e-4`)
        export_path (str, optional): Where to write the frozen encoder.
            (default: :obj:`None`, ``<trainer.log_dir>/encoder.pt``)
        encoder_hidden (list[int], optional): Widths of the encoder's per-point MLP.
            (default: :obj:`None`, ``(64, 128, 256)``)
        decoder_hidden (list[int], optional): Hidden widths of the decoder MLP.
            (default: :obj:`None`, ``(256, 256)``)
    """

    autoencoder: PointAutoencoder

    def __init__(
        self,
        embedding_dim: int = 64,
        num_points: int = 256,
        lr: float = 1e-3,
        weight_decay: float = 1e-4,
        export_path: str | None = None,
        encoder_hidden: list[int] | None = None,
        decoder_hidden: list[int] | None = None,
    ) -> None:
        super().__init__(lr, weight_decay, export_path)
        self.save_hyperparameters()
        encoder = (
            PointNetEncoder(embedding_dim=embedding_dim)
            if encoder_hidden is None
            else PointNetEncoder(embedding_dim=embedding_dim, hidden=encoder_hidden)
        )
        decoder = (
            PointNetDecoder(embedding_dim, num_points=num_points)
            if decoder_hidden is None
            else PointNetDecoder(embedding_dim, num_points=num_points, hidden=decoder_hidden)
        )
        self.autoencoder = PointAutoencoder(encoder, decoder)
        self.num_points = num_points

    def forward(self, points: Tensor) -> Tensor:
        """The embeddings ``[B, embedding_dim]`` of centred point sets ``[B, P, 3]``."""
        return self.encoder(points)

    def batch_loss(self, batch: Any) -> tuple[Tensor, int]:
        return self.autoencoder.loss(batch), int(batch.size(0))

    def on_fit_start(self) -> None:
        """Refuse a data module that gives crops."""
        kind = getattr(getattr(self.trainer, "datamodule", None), "kind", "points")
        if kind != "points":
            raise ValueError(
                f"{type(self).__name__} needs point sets, the data module gives {kind!r}"
            )
