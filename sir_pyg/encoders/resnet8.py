"""The small crop encoder used with box coordinates: a ResNet8 with a 37-d embedding.

Paper, supplementary "Pre-Trained Models": *"when combining Cropped-Image-Features with
BB-Coordinates, we use a smaller ResNet8 backbone with an embedding dimension of 37. This
lower dimension was chosen specifically to match the size of the object label vectors
(one-hot encoded length of 37)"*. It is pre-trained with a reconstruction loss on 64×64 object
crops (background blacked out, see :class:`~sir_pyg.encoders.CropAutoencoder`) and then used
frozen.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torch import Tensor, nn
from torchvision.models.resnet import BasicBlock, conv1x1, conv3x3

from sir_pyg.encoders._registry import register_encoder
from sir_pyg.encoders._utils import check_images, check_positive_int, check_widths

__all__ = ["ResNet8"]


@register_encoder
class ResNet8(nn.Module):
    r"""A ResNet8 crop encoder: a 3×3 stem (by default followed by a 3×3 max-pool of
    stride 2, as in torchvision's ResNets), three stages of one torchvision
    :class:`~torchvision.models.resnet.BasicBlock` each, global average pooling and a linear
    map to the embedding (1 + 3·2 + 1 = 8 weight layers).

    .. math::
        \mathbf{z} = \mathbf{W}\,\mathrm{GAP}\big(\mathrm{Stage}_3 \circ \mathrm{Stage}_2
            \circ \mathrm{Stage}_1 \circ \mathrm{Stem}(\mathbf{I})\big) + \mathbf{b}

    The first stage keeps the stem's resolution, the next two halve it. With the defaults
    (:obj:`stem_stride=2`, :obj:`stem_pool=True`) a 64×64 crop is seen at 16, 8 and 4
    pixels, as torchvision's ResNets see their input at a quarter of its size: about
    12.5 M multiply-adds per crop. Without the pool it is seen at 32, 16 and 8 pixels (the
    CIFAR ResNet resolutions, 49 M multiply-adds, ≈ 3.5× slower; checkpoints whose
    config has no ``stem_pool`` key are rebuilt so by :meth:`from_config`).
    Any crop size works (global pooling); the paper's crops are 64×64.
    BatchNorm is used throughout, so put the module in ``eval()`` mode (as
    :func:`~sir_pyg.encoders.load_encoder` does) for per-sample embeddings.

    Args:
        in_channels (int, optional): Number of image channels. (default: :obj:`3`)
        embedding_dim (int, optional): Size of the output embedding; 37 in the paper, the
            length of the one-hot label vector it replaces. (default: :obj:`37`)
        widths (Sequence[int], optional): Channels of the stem/first stage and of each
            following stage; one :class:`BasicBlock` per entry. (default: :obj:`(32, 64, 128)`)
        stem_stride (int, optional): Stride of the stem convolution. (default: :obj:`2`)
        stem_pool (bool, optional): Max-pool (3×3, stride 2) after the stem.
            (default: :obj:`True`)

    Shapes:
        - **input:** crops :math:`(B, C, H, W)`, float in :math:`[0, 1]`
        - **output:** embeddings :math:`(B, \text{embedding\_dim})`
    """

    def __init__(
        self,
        in_channels: int = 3,
        embedding_dim: int = 37,
        widths: Sequence[int] = (32, 64, 128),
        stem_stride: int = 2,
        stem_pool: bool = True,
    ) -> None:
        super().__init__()
        self.in_channels = check_positive_int("in_channels", in_channels)
        self.embedding_dim = check_positive_int("embedding_dim", embedding_dim)
        self.widths = check_widths("widths", widths)
        self.stem_stride = check_positive_int("stem_stride", stem_stride)
        if not isinstance(stem_pool, bool):
            raise ValueError(f"`stem_pool` must be a bool, got {stem_pool!r}")
        self.stem_pool = stem_pool

        stem: list[nn.Module] = [
            conv3x3(in_channels, self.widths[0], stride=stem_stride),
            nn.BatchNorm2d(self.widths[0]),
            nn.ReLU(inplace=True),
        ]
        if stem_pool:
            stem.append(nn.MaxPool2d(kernel_size=3, stride=2, padding=1))
        self.stem = nn.Sequential(*stem)
        blocks: list[nn.Module] = []
        inplanes = self.widths[0]
        for i, planes in enumerate(self.widths):
            stride = 1 if i == 0 else 2
            downsample = None
            if stride != 1 or inplanes != planes:
                downsample = nn.Sequential(
                    conv1x1(inplanes, planes, stride), nn.BatchNorm2d(planes)
                )
            blocks.append(BasicBlock(inplanes, planes, stride=stride, downsample=downsample))
            inplanes = planes
        self.stages = nn.Sequential(*blocks)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(inplanes, embedding_dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        r"""Resets all learnable parameters (torchvision's ResNet initialisation)."""
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                module.reset_parameters()
                module.reset_running_stats()
        self.fc.reset_parameters()

    def config(self) -> dict[str, Any]:
        r"""The constructor arguments, so :func:`~sir_pyg.encoders.load_encoder` can rebuild it."""
        return {
            "in_channels": self.in_channels,
            "embedding_dim": self.embedding_dim,
            "widths": list(self.widths),
            "stem_stride": self.stem_stride,
            "stem_pool": self.stem_pool,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> ResNet8:
        r"""Rebuild from :meth:`config`. A config without ``stem_pool`` comes from a
        checkpoint written before the option existed, when the stem had no pool: it is
        rebuilt without one (its weights fit either way, so the default would silently give
        other embeddings)."""
        return cls(**{"stem_pool": False, **config})

    def forward(self, crops: Tensor) -> Tensor:
        r"""Embed a batch of crops.

        Args:
            crops (torch.Tensor): ``[B, in_channels, H, W]`` float in ``[0, 1]``, background
                blacked out.

        Returns:
            torch.Tensor: ``[B, embedding_dim]``.
        """
        check_images("crops", crops, self.in_channels)
        h = self.stages(self.stem(crops))
        return self.fc(self.pool(h).flatten(1))

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(in_channels={self.in_channels}, "
            f"embedding_dim={self.embedding_dim}, widths={self.widths}, "
            f"stem_stride={self.stem_stride}, stem_pool={self.stem_pool})"
        )
