"""The crop encoder used on its own: a torchvision ResNet18 with a 256-d embedding.

Paper, supplementary "Pre-Trained Models": *"For Cropped-Image-Features alone, we employ a
ResNet18 backbone with an embedding dimension of 256."* It is pre-trained with a
reconstruction loss on 64×64 object crops (see :class:`~sir_pyg.encoders.CropAutoencoder`) and
then used frozen.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torchvision.models import ResNet18_Weights, resnet18

from sir_pyg.encoders._registry import register_encoder
from sir_pyg.encoders._utils import check_images, check_positive_int

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "ResNet18Encoder"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@register_encoder
class ResNet18Encoder(nn.Module):
    r"""A torchvision ResNet18 crop encoder whose classifier is replaced by a linear map to the
    embedding:

    .. math::
        \mathbf{z} = \mathbf{W}\,\mathrm{ResNet18}_{\setminus\mathrm{fc}}(\mathbf{I})
            + \mathbf{b}, \qquad \mathbf{W} \in \mathbb{R}^{\text{embedding\_dim}
            \times 512}

    The backbone is :obj:`torchvision.models.resnet18` held as :obj:`backbone` (its parameter
    names are torchvision's, under ``backbone.``); ``backbone.fc`` is the new
    ``Linear(512, embedding_dim)``, freshly initialised even with :obj:`pretrained=True`.

    With :obj:`pretrained=True` the backbone starts from torchvision's ImageNet weights
    (``ResNet18_Weights.DEFAULT``, downloaded by torchvision into its cache; this needs
    internet the first time). :meth:`config` always records :obj:`pretrained=False`, because a
    checkpoint's ``state_dict`` already holds the weights and rebuilding must not download.

    Args:
        embedding_dim (int, optional): Size of the output embedding. (default: :obj:`256`)
        pretrained (bool, optional): Start from ImageNet weights. (default: :obj:`False`)
        normalize (bool, optional): Standardise inputs with the ImageNet mean and std before
            the backbone, as ImageNet weights expect. (default: :obj:`None`, meaning the value
            of :obj:`pretrained`)

    Shapes:
        - **input:** crops :math:`(B, 3, H, W)`, float in :math:`[0, 1]`
        - **output:** embeddings :math:`(B, \text{embedding\_dim})`
    """

    mean: Tensor
    std: Tensor

    def __init__(
        self,
        embedding_dim: int = 256,
        pretrained: bool = False,
        normalize: bool | None = None,
    ) -> None:
        super().__init__()
        self.embedding_dim = check_positive_int("embedding_dim", embedding_dim)
        if not isinstance(pretrained, bool):
            raise ValueError(f"`pretrained` must be a bool, got {pretrained!r}")
        if normalize is None:
            normalize = pretrained
        if not isinstance(normalize, bool):
            raise ValueError(f"`normalize` must be a bool or None, got {normalize!r}")
        self.pretrained = pretrained
        self.normalize = normalize

        weights = ResNet18_Weights.DEFAULT if pretrained else None
        self.backbone = resnet18(weights=weights)
        self.backbone.fc = nn.Linear(self.backbone.fc.in_features, embedding_dim)
        # Not persistent: the state_dict keeps torchvision's key set (plus the new fc).
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), False)

    def reset_parameters(self) -> None:
        r"""Resets the new embedding layer (the backbone keeps its weights)."""
        self.backbone.fc.reset_parameters()

    def config(self) -> dict[str, Any]:
        r"""The constructor arguments, so :func:`~sir_pyg.encoders.load_encoder` can rebuild it.

        :obj:`pretrained` is always :obj:`False` here: the weights travel in the checkpoint.
        """
        return {
            "embedding_dim": self.embedding_dim,
            "pretrained": False,
            "normalize": self.normalize,
        }

    def forward(self, crops: Tensor) -> Tensor:
        r"""Embed a batch of crops.

        Args:
            crops (torch.Tensor): ``[B, 3, H, W]`` float in ``[0, 1]``, background blacked out.

        Returns:
            torch.Tensor: ``[B, embedding_dim]``.
        """
        check_images("crops", crops, 3)
        if self.normalize:
            crops = (crops - self.mean.to(crops.dtype)) / self.std.to(crops.dtype)
        return self.backbone(crops)

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(embedding_dim={self.embedding_dim}, "
            f"pretrained={self.pretrained}, normalize={self.normalize})"
        )
