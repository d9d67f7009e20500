"""The image baselines' observation encoder: a fine-tuned ResNet18, one token per view.

Paper, "Baselines": *"Baseline models using images as observation input use a pre-trained
ResNet18 to generate embeddings, which is fine-tuned during training."* The ``image_film``
baseline ("Image + FiLM", table of ablations) conditions the ResNet on the language goal.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torchvision.models import ResNet18_Weights, resnet18

from sir_pyg import constants as c
from sir_pyg.encoders.resnet18 import IMAGENET_MEAN, IMAGENET_STD
from sir_pyg.nn._validation import check_finite, check_shape
from sir_pyg.policies._fields import batch_field
from sir_pyg.policies.base import ObsBatch, ObservationEncoder, ObservationEncoding

__all__ = ["ImageObservationEncoder"]

#: Output channels of the four ResNet18 stages.
STAGE_CHANNELS = (64, 128, 256, 512)


def _resolve_weights(weights: str | ResNet18_Weights | None) -> ResNet18_Weights | None:
    if weights is None or isinstance(weights, ResNet18_Weights):
        return weights
    if isinstance(weights, str):
        name = weights.removeprefix("ResNet18_Weights.")
        try:
            return ResNet18_Weights[name]
        except KeyError:
            names = [w.name for w in ResNet18_Weights] + ["DEFAULT"]
            raise ValueError(
                f"`weights` must be a ResNet18_Weights name {names} or None, got {weights!r}"
            ) from None
    raise ValueError(f"`weights` must be a ResNet18_Weights, its name or None, got {weights!r}")


class ImageObservationEncoder(ObservationEncoder):
    r"""Embeds each camera image with a shared, fine-tuned torchvision ResNet18 (classifier
    replaced by a linear map), giving one condition token per view:

    .. math::
        \mathbf{z}_v = \mathbf{W}\,\mathrm{pool}\big(f_4 \circ \cdots \circ f_1 \circ
            \mathrm{stem}(\hat{\mathbf{I}}_v)\big) + \mathbf{b},
        \qquad \hat{\mathbf{I}}_v = (\mathbf{I}_v / 255 - \boldsymbol{\mu}) / \boldsymbol{\sigma}

    with the ImageNet mean and std. With :obj:`film=True` every ResNet stage output is
    modulated per channel by the goal embedding :math:`\mathbf{g}` (FiLM):

    .. math::
        \mathbf{h}_s \leftarrow (1 + \boldsymbol{\gamma}_s(\mathbf{g})) \odot \mathbf{h}_s
            + \boldsymbol{\beta}_s(\mathbf{g}), \qquad
        [\boldsymbol{\gamma}_s, \boldsymbol{\beta}_s] = \mathbf{W}_s \mathbf{g} + \mathbf{b}_s

    where :math:`\mathbf{W}_s, \mathbf{b}_s` start at zero, so training starts from the
    unconditioned (e.g. ImageNet) network. Without FiLM the output does not depend on the
    goal (the policy adds the goal as its own token).

    The backbone is shared by all views and adds no view embedding: permuting the views
    permutes the tokens; the action head tells views apart by token position. The whole
    network is trained (no frozen layers; BatchNorm statistics update in training mode).

    Args:
        out_channels (int, optional): Token width. (default: :obj:`256`)
        num_views (int, optional): Camera views :math:`V` per sample (the number of tokens).
            (default: :obj:`2`)
        film (bool, optional): FiLM-condition the ResNet stages on the goal.
            (default: :obj:`False`)
        goal_channels (int, optional): Goal embedding width :math:`G`; needed with
            :obj:`film=True`. (default: :obj:`None`)
        weights (ResNet18_Weights or str, optional): torchvision weights to start from, e.g.
            ``"IMAGENET1K_V1"`` (torchvision downloads them into its cache the first time,
            which needs internet); ``None`` starts from random weights.
            (default: :obj:`None`)

    Shapes:
        - **input:** batch field ``image`` :math:`(B, V, 3, H, W)` uint8 (RGB, top row
          first; see :class:`~sir_pyg.data.transforms.ImageObservation`), goal
          :math:`(B, G)`
        - **output:** tokens :math:`(B, V, \text{out\_channels})`, ``aux_loss`` 0
    """

    mean: Tensor
    std: Tensor

    def __init__(
        self,
        out_channels: int = 256,
        num_views: int = 2,
        film: bool = False,
        goal_channels: int | None = None,
        weights: str | ResNet18_Weights | None = None,
    ) -> None:
        super().__init__()
        for name, value in (("out_channels", out_channels), ("num_views", num_views)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`{name}` must be a positive int, got {value!r}")
        if film and (goal_channels is None or goal_channels < 1):
            raise ValueError(
                f"`film=True` needs `goal_channels` (the goal embedding width), got "
                f"{goal_channels!r}"
            )
        self.out_channels = out_channels
        self.num_tokens = num_views
        self.num_views = num_views
        self.film = bool(film)
        self.goal_channels = goal_channels
        self.weights = _resolve_weights(weights)

        net = resnet18(weights=self.weights)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.stages = nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4])
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.proj = nn.Linear(net.fc.in_features, out_channels)
        self.films: nn.ModuleList | None = None
        if self.film:
            assert goal_channels is not None
            self.films = nn.ModuleList([nn.Linear(goal_channels, 2 * ch) for ch in STAGE_CHANNELS])
            for lin in self.films:
                assert isinstance(lin, nn.Linear)
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), False)

    def backbone(self, images: Tensor, goal: Tensor | None = None) -> Tensor:
        """``[N, 512]`` pooled features of ``[N, 3, H, W]`` float images (already
        normalised); ``goal [N, G]`` is used by the FiLM layers."""
        h = self.stem(images)
        for i, stage in enumerate(self.stages):
            h = stage(h)
            if self.films is not None:
                assert goal is not None
                gamma, beta = self.films[i](goal).chunk(2, dim=-1)
                h = h * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]
        return self.pool(h).flatten(1)

    def normalize(self, image: Tensor) -> Tensor:
        """uint8 ``[..., 3, H, W]`` → ImageNet-standardised float."""
        x = image.to(self.mean.dtype) / 255.0
        return (x - self.mean) / self.std

    def forward(
        self, obs: ObsBatch | dict[str, Any], goal: Tensor, losses: bool = True
    ) -> ObservationEncoding:
        """Tokens of a batch (no auxiliary losses, whatever ``losses`` says)."""
        image = batch_field(obs, c.IMAGE, type(self).__name__)
        check_shape(c.IMAGE, image, (None, self.num_views, 3, None, None))
        if image.dtype != torch.uint8:
            raise ValueError(f"the `{c.IMAGE}` batch field must be uint8, got {image.dtype}")
        b, v = image.shape[:2]
        film_goal = None
        if self.film:
            check_shape("goal", goal, (b, self.goal_channels))
            check_finite("goal", goal)
            film_goal = goal.to(self.mean.dtype).repeat_interleave(v, dim=0)
        x = self.normalize(image.flatten(0, 1))
        tokens = self.proj(self.backbone(x, film_goal)).view(b, v, self.out_channels)
        return ObservationEncoding(tokens=tokens, aux_loss=tokens.new_zeros(()))

    def __repr__(self) -> str:
        weights = None if self.weights is None else self.weights.name
        film = f", goal_channels={self.goal_channels}" if self.film else ""
        return (
            f"{self.__class__.__name__}(out_channels={self.out_channels}, "
            f"num_views={self.num_views}, film={self.film}{film}, weights={weights})"
        )
