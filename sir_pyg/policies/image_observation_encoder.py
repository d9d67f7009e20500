"""The image baselines' observation encoder: a fine-tuned ResNet, one token per view.

Paper, "Baselines": *"Baseline models using images as observation input use a pre-trained
ResNet18 to generate embeddings, which is fine-tuned during training."* The ``image_film``
baseline ("Image + FiLM", table of ablations) conditions the ResNet on the language goal.
The "own pre-trained image" row of the node-feature table starts instead from an encoder
pre-trained on the project's own data: the ResNet8 crop encoder of the pre-training stage
(``backbone="crop_encoder"``), applied to the whole camera frame and fine-tuned.
"""

from __future__ import annotations

import os
from typing import Any, Literal, get_args

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models import ResNet18_Weights, resnet18

from sir_pyg import constants as c
from sir_pyg.encoders.checkpoint import load_encoder
from sir_pyg.encoders.resnet8 import ResNet8
from sir_pyg.encoders.resnet18 import IMAGENET_MEAN, IMAGENET_STD
from sir_pyg.nn._validation import check_finite, check_shape
from sir_pyg.policies._fields import batch_field
from sir_pyg.policies.base import ObsBatch, ObservationEncoder, ObservationEncoding

__all__ = ["ImageObservationEncoder"]

#: Output channels of the four ResNet18 stages.
STAGE_CHANNELS = (64, 128, 256, 512)

#: ``ImageObservationEncoder(backbone=...)``: torchvision's ResNet18, or the pre-trained
#: ResNet8 crop encoder of a checkpoint (:func:`~sir_pyg.encoders.save_encoder`).
Backbone = Literal["resnet18", "crop_encoder"]
BACKBONES: tuple[str, ...] = get_args(Backbone)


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
    r"""Embeds each camera image with a shared, fine-tuned ResNet, giving one condition
    token per view. The backbone is torchvision's ResNet18 (classifier replaced by a linear
    map) or, with :obj:`backbone="crop_encoder"`, the pre-trained
    :class:`~sir_pyg.encoders.ResNet8` crop encoder of a checkpoint, whose embedding map
    is kept:

    .. math::
        \mathbf{z}_v = \mathbf{W}\,e\big(\mathrm{pool}(f_S \circ \cdots \circ
            f_1 \circ \mathrm{stem}(\hat{\mathbf{I}}_v))\big) + \mathbf{b},
        \qquad \hat{\mathbf{I}}_v = (\mathbf{I}_v / 255 - \boldsymbol{\mu}) / \boldsymbol{\sigma}

    For the ResNet18: :math:`S = 4` stages, :math:`e` the identity and the ImageNet mean
    and std. For the crop encoder: its :math:`S` stages (3 by default), :math:`e(\mathbf{x}) =
    \mathbf{W}_e \mathbf{x} + \mathbf{b}_e` its embedding map and :math:`\boldsymbol{\mu}
    = \mathbf{0}, \boldsymbol{\sigma} = \mathbf{1}`, the :math:`[0, 1]` input it was
    pre-trained with (:class:`~sir_pyg.data.transforms.AddCropFeatures`); it saw 64×64
    object crops, and global pooling lets it take whole frames. With :obj:`film=True`
    every stage output is modulated per channel by the goal embedding
    :math:`\mathbf{g}` (FiLM):

    .. math::
        \mathbf{h}_s \leftarrow (1 + \boldsymbol{\gamma}_s(\mathbf{g})) \odot \mathbf{h}_s
            + \boldsymbol{\beta}_s(\mathbf{g}), \qquad
        [\boldsymbol{\gamma}_s, \boldsymbol{\beta}_s] = \mathbf{W}_s \mathbf{g} + \mathbf{b}_s

    where :math:`\mathbf{W}_s, \mathbf{b}_s` start at zero, so training starts from the
    unconditioned (e.g. ImageNet or pre-trained crop) network. Without FiLM the output does
    not depend on the goal (the policy adds the goal as its own token).

    The backbone is shared by all views and adds no view embedding: permuting the views
    permutes the tokens; the action head tells views apart by token position. The whole
    network is trained (no frozen layers, also not the loaded crop encoder; BatchNorm
    statistics update in training mode).

    The crop-encoder checkpoint is read whenever the encoder is built, also when a trained
    policy is loaded (it gives the architecture; the policy's weights then replace its
    weights), with :func:`~sir_pyg.encoders.load_encoder` (``weights_only``, no pickled
    code). The state dict holds the stages under ``stem.``, ``stages.``, the embedding map
    under ``embed.`` (crop encoder only) and the projection under ``proj.``.

    Args:
        out_channels (int, optional): Token width. (default: :obj:`256`)
        num_views (int, optional): Camera views :math:`V` per sample (the number of tokens).
            (default: :obj:`2`)
        film (bool, optional): FiLM-condition the stages on the goal.
            (default: :obj:`False`)
        goal_channels (int, optional): Goal embedding width :math:`G`; needed with
            :obj:`film=True`. (default: :obj:`None`)
        weights (ResNet18_Weights or str, optional): torchvision weights of the ResNet18 to
            start from, e.g. ``"IMAGENET1K_V1"`` (torchvision downloads them into its cache
            the first time, which needs internet); ``None`` starts from random weights.
            Not with :obj:`backbone="crop_encoder"`. (default: :obj:`None`)
        backbone (str, optional): ``"resnet18"`` or ``"crop_encoder"`` (the ResNet8 of
            :obj:`pretrained`). (default: :obj:`"resnet18"`)
        pretrained (str or os.PathLike, optional): The crop-encoder checkpoint
            (:func:`~sir_pyg.encoders.save_encoder` of a 3-channel
            :class:`~sir_pyg.encoders.ResNet8`, e.g. ``data/encoders/crop_resnet8.pt``);
            required by, and only accepted with, :obj:`backbone="crop_encoder"`.
            (default: :obj:`None`)
        resize (int, optional): Resample each normalised image to :obj:`resize` ×
            :obj:`resize` (bilinear, antialiased) before the backbone: a lower resolution
            for budgets where the ResNet's cost at the camera's resolution is too high
            (the ResNet18's work falls with the pixel count). ``None`` keeps the camera's
            resolution. (default: :obj:`None`)

    Shapes:
        - **input:** batch field ``image`` :math:`(B, V, 3, H, W)` uint8 (RGB, top row
          first; see :class:`~sir_pyg.data.transforms.ImageObservation`), goal
          :math:`(B, G)`
        - **output:** tokens :math:`(B, V, \text{out\_channels})`, ``aux_loss`` 0

    Raises:
        ValueError: a bad size, an unknown backbone, :obj:`weights` with the crop encoder,
            :obj:`pretrained` with the ResNet18 or missing with the crop encoder, or a
            checkpoint that is no 3-channel ResNet8 (naming its path).
        FileNotFoundError: the checkpoint :obj:`pretrained` does not exist.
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
        backbone: Backbone = "resnet18",
        pretrained: str | os.PathLike[str] | None = None,
        resize: int | None = None,
    ) -> None:
        super().__init__()
        if resize is not None and (
            isinstance(resize, bool) or not isinstance(resize, int) or resize < 16
        ):
            raise ValueError(f"`resize` must be an int >= 16 or None, got {resize!r}")
        for name, value in (("out_channels", out_channels), ("num_views", num_views)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"`{name}` must be a positive int, got {value!r}")
        if film and (goal_channels is None or goal_channels < 1):
            raise ValueError(
                f"`film=True` needs `goal_channels` (the goal embedding width), got "
                f"{goal_channels!r}"
            )
        if backbone not in BACKBONES:
            raise ValueError(f"`backbone` must be one of {BACKBONES}, got {backbone!r}")
        if backbone == "crop_encoder":
            if weights is not None:
                raise ValueError(
                    f"`weights` ({weights!r}) are torchvision ResNet18 weights; "
                    "backbone='crop_encoder' starts from the checkpoint `pretrained`"
                )
            if pretrained is None or not str(pretrained).strip():
                raise ValueError(
                    "backbone='crop_encoder' needs `pretrained`, the crop-encoder checkpoint "
                    f"to start from, got {pretrained!r}"
                )
        elif pretrained is not None:
            raise ValueError(
                f"`pretrained` ({str(pretrained)!r}) is a crop-encoder checkpoint, read with "
                f"backbone='crop_encoder', not {backbone!r} (its torchvision weights: "
                "`weights`)"
            )
        self.out_channels = out_channels
        self.num_tokens = num_views
        self.num_views = num_views
        self.film = bool(film)
        self.goal_channels = goal_channels
        self.backbone_name = backbone
        self.pretrained = None if pretrained is None else str(pretrained)
        self.weights = _resolve_weights(weights)
        self.resize = resize

        stage_channels: tuple[int, ...]
        self.embed: nn.Module
        if backbone == "resnet18":
            net = resnet18(weights=self.weights)
            self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
            self.stages = nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4])
            self.pool = nn.AdaptiveAvgPool2d(1)
            # No parameters: the ResNet18's state dict keys stay those of older checkpoints.
            self.embed = nn.Identity()
            self.proj = nn.Linear(net.fc.in_features, out_channels)
            stage_channels, mean, std = STAGE_CHANNELS, IMAGENET_MEAN, IMAGENET_STD
        else:
            assert self.pretrained is not None  # the checks above
            crop = _load_crop_encoder(self.pretrained)
            self.stem = crop.stem
            self.stages = nn.ModuleList(list(crop.stages))
            self.pool = crop.pool
            self.embed = crop.fc
            self.proj = nn.Linear(crop.embedding_dim, out_channels)
            # The identity standardisation: the [0, 1] input of its pre-training.
            stage_channels, mean, std = tuple(crop.widths), (0.0,) * 3, (1.0,) * 3
        self.films: nn.ModuleList | None = None
        if self.film:
            assert goal_channels is not None
            self.films = nn.ModuleList([nn.Linear(goal_channels, 2 * ch) for ch in stage_channels])
            for lin in self.films:
                assert isinstance(lin, nn.Linear)
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), False)

    def backbone(self, images: Tensor, goal: Tensor | None = None) -> Tensor:
        """Features of ``[N, 3, H, W]`` float images (already normalised): ``[N, 512]``
        pooled ones of the ResNet18, ``[N, embedding_dim]`` embeddings of the crop encoder
        (what the loaded :class:`~sir_pyg.encoders.ResNet8` gives, before any FiLM or
        fine-tuning); ``goal [N, G]`` is used by the FiLM layers."""
        h = self.stem(images)
        for i, stage in enumerate(self.stages):
            h = stage(h)
            if self.films is not None:
                assert goal is not None
                gamma, beta = self.films[i](goal).chunk(2, dim=-1)
                h = h * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]
        return self.embed(self.pool(h).flatten(1))

    def normalize(self, image: Tensor) -> Tensor:
        """uint8 ``[..., 3, H, W]`` → float: ImageNet-standardised for the ResNet18, in
        ``[0, 1]`` for the crop encoder (its pre-training input)."""
        x = image.to(self.mean.dtype) / 255.0
        if self.backbone_name == "crop_encoder":
            return x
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
        if self.resize is not None and tuple(x.shape[-2:]) != (self.resize, self.resize):
            x = F.interpolate(
                x, size=(self.resize, self.resize), mode="bilinear", antialias=True,
                align_corners=False,
            )  # fmt: skip
        tokens = self.proj(self.backbone(x, film_goal)).view(b, v, self.out_channels)
        return ObservationEncoding(tokens=tokens, aux_loss=tokens.new_zeros(()))

    def __repr__(self) -> str:
        film = f", goal_channels={self.goal_channels}" if self.film else ""
        if self.pretrained is None:
            weights = None if self.weights is None else self.weights.name
            start = f"weights={weights}"
        else:
            start = f"backbone={self.backbone_name!r}, pretrained={self.pretrained!r}"
        resize = "" if self.resize is None else f", resize={self.resize}"
        return (
            f"{self.__class__.__name__}(out_channels={self.out_channels}, "
            f"num_views={self.num_views}, film={self.film}{film}, {start}{resize})"
        )


def _load_crop_encoder(path: str) -> ResNet8:
    """The ResNet8 of the checkpoint ``path``, trainable again and in training mode
    (:func:`~sir_pyg.encoders.load_encoder` returns it frozen, for the transforms)."""
    crop = load_encoder(path, ResNet8)
    assert isinstance(crop, ResNet8)
    if crop.in_channels != 3:
        raise ValueError(
            f"encoder checkpoint '{path}' holds a ResNet8 of {crop.in_channels} input "
            "channels; camera images have 3"
        )
    crop.requires_grad_(True)
    return crop.train()
