"""Reconstruction pre-training of the crop encoders: a transposed-conv decoder and the
autoencoder that couples it to :class:`~sir_pyg.encoders.ResNet8` or
:class:`~sir_pyg.encoders.ResNet18Encoder`.

Paper, supplementary "Pre-Trained Models": the crop encoders are *"trained ... using a
reconstruction loss"* on object crops (one crop per object every 10th step of the demos).
Only the encoder is kept (frozen) afterwards; the decoder exists for pre-training.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from sir_pyg.encoders._registry import build_module, module_spec, register_encoder
from sir_pyg.encoders._utils import check_images, check_positive_int, check_widths
from sir_pyg.nn._validation import check_finite, check_range, check_shape

__all__ = ["CropAutoencoder", "CropDecoder"]


@register_encoder
class CropDecoder(nn.Module):
    r"""Decodes a crop embedding back to an image: a linear map to a
    :math:`(\text{widths}[0], s, s)` feature map, one stride-2 transposed convolution
    (4×4 kernel, BatchNorm, ReLU) per entry of :obj:`widths`, and a last stride-2 transposed
    convolution to :obj:`out_channels` with a sigmoid, so each of the
    :math:`\text{len(widths)} + 1` stages doubles the resolution and

    .. math::
        s = \text{out\_size} / 2^{\text{len(widths)} + 1}

    (4 for the defaults: 4 → 8 → 16 → 32 → 64).

    Args:
        embedding_dim (int): Size of the embedding to decode.
        out_size (int, optional): Height and width of the output image; must be a multiple of
            :math:`2^{\text{len(widths)} + 1}`. (default: :obj:`64`)
        widths (Sequence[int], optional): Channels of the starting feature map and of each
            upsampling stage. (default: :obj:`(128, 64, 32)`)
        out_channels (int, optional): Channels of the output image. (default: :obj:`3`)

    Shapes:
        - **input:** embeddings :math:`(B, \text{embedding\_dim})`
        - **output:** images :math:`(B, \text{out\_channels}, \text{out\_size},
          \text{out\_size})` in :math:`(0, 1)`
    """

    def __init__(
        self,
        embedding_dim: int,
        out_size: int = 64,
        widths: Sequence[int] = (128, 64, 32),
        out_channels: int = 3,
    ) -> None:
        super().__init__()
        self.embedding_dim = check_positive_int("embedding_dim", embedding_dim)
        self.out_size = check_positive_int("out_size", out_size)
        self.widths = check_widths("widths", widths)
        self.out_channels = check_positive_int("out_channels", out_channels)
        factor = 2 ** (len(self.widths) + 1)
        if out_size % factor != 0:
            raise ValueError(
                f"`out_size` ({out_size}) must be a multiple of 2 ** (len(widths) + 1) = {factor}"
            )
        self.start_size = out_size // factor

        self.fc = nn.Linear(embedding_dim, self.widths[0] * self.start_size**2)
        stages: list[nn.Module] = []
        channels = self.widths[0]
        for width in self.widths:
            stages += [
                nn.ConvTranspose2d(channels, width, 4, stride=2, padding=1, bias=False),
                nn.BatchNorm2d(width),
                nn.ReLU(inplace=True),
            ]
            channels = width
        stages.append(nn.ConvTranspose2d(channels, out_channels, 4, stride=2, padding=1))
        self.stages = nn.Sequential(*stages)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        r"""Resets all learnable parameters of the module."""
        self.fc.reset_parameters()
        for module in self.stages:
            if isinstance(module, nn.BatchNorm2d):
                module.reset_parameters()
                module.reset_running_stats()
            elif isinstance(module, nn.ConvTranspose2d):
                module.reset_parameters()

    def config(self) -> dict[str, Any]:
        r"""The constructor arguments, so :func:`~sir_pyg.encoders.load_encoder` can rebuild it."""
        return {
            "embedding_dim": self.embedding_dim,
            "out_size": self.out_size,
            "widths": list(self.widths),
            "out_channels": self.out_channels,
        }

    def forward(self, embedding: Tensor) -> Tensor:
        r"""Decode embeddings ``[B, embedding_dim]`` to images ``[B, C, out_size, out_size]``."""
        check_shape("embedding", embedding, (None, self.embedding_dim))
        h = torch.relu(self.fc(embedding))
        h = h.view(-1, self.widths[0], self.start_size, self.start_size)
        return torch.sigmoid(self.stages(h))

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(embedding_dim={self.embedding_dim}, "
            f"out_size={self.out_size}, widths={self.widths}, out_channels={self.out_channels})"
        )


@register_encoder
class CropAutoencoder(nn.Module):
    r"""A crop encoder and a :class:`CropDecoder`, trained together with a (masked) pixel
    MSE; afterwards keep :obj:`encoder` (e.g. ``save_encoder(autoencoder.encoder, ...)``).

    With an object mask :math:`m \in [0, 1]^{H \times W}` (1 = object pixel) the loss weighs
    every pixel by :math:`w = m + \lambda (1 - m)`, :math:`\lambda` = :obj:`background_weight`:

    .. math::
        \mathcal{L} = \frac{\sum_{b, c, i, j} w_{b i j}\,
            (\hat{I}_{b c i j} - I_{b c i j})^2}{C \sum_{b, i, j} w_{b i j}}

    and without a mask it is the plain mean squared error.

    Args:
        encoder (torch.nn.Module): Crop encoder with an :obj:`embedding_dim` attribute, e.g.
            :class:`~sir_pyg.encoders.ResNet8`.
        decoder (CropDecoder): Decoder whose :obj:`embedding_dim` equals the encoder's.
        background_weight (float, optional): Weight :math:`\lambda` of pixels outside the
            object mask. (default: :obj:`0.1`)

    Shapes:
        - **input:** crops :math:`(B, C, S, S)` in :math:`[0, 1]` with
          :math:`S` = :obj:`decoder.out_size`; mask :math:`(B, S, S)` or :math:`(B, 1, S, S)`
        - **output:** :meth:`forward`: reconstructions :math:`(B, C, S, S)` and embeddings
          :math:`(B, \text{embedding\_dim})`; :meth:`loss`: a scalar
    """

    def __init__(
        self, encoder: nn.Module, decoder: CropDecoder, background_weight: float = 0.1
    ) -> None:
        super().__init__()
        enc_dim = getattr(encoder, "embedding_dim", None)
        if enc_dim is not None and enc_dim != decoder.embedding_dim:
            raise ValueError(
                f"encoder.embedding_dim ({enc_dim}) must equal "
                f"decoder.embedding_dim ({decoder.embedding_dim})"
            )
        if isinstance(background_weight, bool) or not (
            isinstance(background_weight, (int, float)) and 0.0 <= background_weight <= 1.0
        ):
            raise ValueError(f"`background_weight` must be in [0, 1], got {background_weight!r}")
        self.encoder = encoder
        self.decoder = decoder
        self.background_weight = float(background_weight)

    def config(self) -> dict[str, Any]:
        r"""Specs of both parts and the loss weight (rebuilt by :meth:`from_config`)."""
        return {
            "encoder": module_spec(self.encoder),
            "decoder": module_spec(self.decoder),
            "background_weight": self.background_weight,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> CropAutoencoder:
        r"""Rebuild from :meth:`config` (fresh parameters)."""
        config = dict(config)
        decoder = build_module(config.pop("decoder", None))
        if not isinstance(decoder, CropDecoder):
            raise ValueError(f"the decoder must be a CropDecoder, got {type(decoder).__name__}")
        return cls(build_module(config.pop("encoder", None)), decoder, **config)

    def forward(self, crops: Tensor) -> tuple[Tensor, Tensor]:
        r"""Encode and decode ``crops``; returns ``(reconstruction, embedding)``."""
        size = self.decoder.out_size
        check_shape("crops", crops, (None, self.decoder.out_channels, size, size))
        embedding = self.encoder(crops)
        return self.decoder(embedding), embedding

    def loss(self, crops: Tensor, mask: Tensor | None = None) -> Tensor:
        r"""The reconstruction loss of ``crops``, weighted by the object ``mask`` if given.

        Args:
            crops (torch.Tensor): ``[B, C, S, S]`` float in ``[0, 1]``.
            mask (torch.Tensor, optional): Object mask ``[B, S, S]`` or ``[B, 1, S, S]``,
                bool or float in ``[0, 1]`` (1 = object). (default: :obj:`None`)

        Returns:
            torch.Tensor: The scalar loss.
        """
        check_images("crops", crops, self.decoder.out_channels)
        recon, _ = self(crops)
        err = (recon - crops).pow(2)
        if mask is None:
            return err.mean()
        b, _, h, w = crops.shape
        if mask.dim() == 3:
            mask = mask.unsqueeze(1)
        check_shape("mask", mask, (b, 1, h, w))
        mask = mask.to(crops.dtype)
        check_finite("mask", mask)
        check_range("mask", mask, 0.0, 1.0)
        weight = mask + self.background_weight * (1.0 - mask)
        total = (weight * err).sum()
        return total / (weight.sum() * crops.size(1)).clamp_min(torch.finfo(crops.dtype).tiny)

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(encoder={self.encoder!r}, decoder={self.decoder!r}, "
            f"background_weight={self.background_weight})"
        )
