"""Typed settings of a policy's parts: the graph encoder, the image and point-cloud encoders
and the two action heads.

Each is a frozen dataclass whose fields are the constructor arguments of its part that a
config chooses (the sizes linked from the data are not among them) with the same defaults,
checked on construction: a wrong type, a value out of range or a name outside the allowed
strings raises a :class:`ValueError` naming the key (``model.graph.k``) and the value. As
type hints of :class:`~sir_pyg.training.PolicyModule`'s arguments they make LightningCLI
(jsonargparse) refuse an unknown key, a wrong type or a string outside a ``Literal`` while
parsing, and the rest when it builds them, before any data is read.

A policy reads the settings of its observation and its head only
(:func:`resolve_settings`): ``graph`` for ``observation: graph``, ``image`` for ``image`` and
``image_film``, ``pointcloud`` for ``pointcloud``, both for ``image_pointcloud``;
``diffusion`` or ``bc_transformer`` for the head of that name. Each part has a key of its
own, so a config that switches the head (``-c conf/heads/bc_transformer.yaml``) never
inherits the other head's settings.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Self, get_args

from sir_pyg import constants as c

#: ``PolicyModule(observation=...)``.
Observation = Literal["graph", "image", "image_film", "pointcloud", "image_pointcloud"]
#: ``PolicyModule(head=...)``.
Head = Literal["diffusion", "bc_transformer"]
#: :class:`~sir_pyg.nn.SceneGraphEncoder`'s sparsification variants (``constants.VARIANTS``).
Variant = Literal["none", "random", "naive", "threshold", "topk", "sir"]
#: Forms of the instruction-grounding loss (``nn.instruction_grounding_loss.GROUNDING_LOSSES``).
GroundingLoss = Literal["l1", "bce"]
#: The image encoder's backbones (``image_observation_encoder.BACKBONES``).
ImageBackbone = Literal["resnet18", "crop_encoder"]
#: The BC-Transformer head's outputs (``bc_transformer_head.OUTPUTS``).
BCOutput = Literal["deterministic", "gmm"]
#: The BC-Transformer head's deterministic criteria (``bc_transformer_head.CRITERIA``).
BCCriterion = Literal["mse", "l1"]

OBSERVATIONS: tuple[str, ...] = get_args(Observation)
HEADS: tuple[str, ...] = get_args(Head)

#: The settings (``PolicyModule`` argument names) each observation's encoder reads.
ENCODER_SETTINGS: dict[str, tuple[str, ...]] = {
    "graph": ("graph",),
    "image": ("image",),
    "image_film": ("image",),
    "pointcloud": ("pointcloud",),
    "image_pointcloud": ("image", "pointcloud"),
}
#: Every part's settings key (``PolicyModule`` argument names), encoders first.
SETTINGS_KEYS = ("graph", "image", "pointcloud", "diffusion", "bc_transformer")


# --- checks ----------------------------------------------------------------------------


def _check_int(key: str, value: Any, low: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or (low is not None and value < low):
        bound = f" >= {low}" if low is not None else ""
        raise ValueError(f"{key} must be an int{bound}, got {value!r}")


def _check_number(
    key: str,
    value: Any,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """``value`` as a float, or a ``ValueError`` unless it is a finite number in the range."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and (
            value < high if high_open else value <= high
        )
    if not ok:
        if math.isinf(low) and math.isinf(high):
            what = "a finite number"
        elif math.isinf(high):
            what = f"a number {'>' if low_open else '>='} {low:g}"
        else:
            left, right = "(" if low_open else "[", ")" if high_open else "]"
            what = f"a number in {left}{low:g}, {high:g}{right}"
        raise ValueError(f"{key} must be {what}, got {value!r}")
    return float(value)


def _check_choice(key: str, value: Any, choices: tuple[str, ...]) -> None:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{key} must be one of {choices}, got {value!r}")


def _check_bool(key: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{key} must be true or false, got {value!r}")


@dataclass(frozen=True)
class _Settings:
    """What every settings dataclass has: conversion from and to plain dicts. A dataclass
    itself: jsonargparse reads a dataclass whose bases are all dataclasses as plain nested
    keys, others as classes to name by ``class_path``."""

    #: The ``PolicyModule`` argument holding these settings, as errors name it.
    key: ClassVar[str]

    def _name(self, field: str) -> str:
        return f"{self.key}.{field}"

    def _float(self, field: str, **bounds: Any) -> None:
        # Frozen dataclass: the checked value is stored as a float (``1`` -> ``1.0``).
        object.__setattr__(
            self, field, _check_number(self._name(field), getattr(self, field), **bounds)
        )

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The settings' names, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Self:
        """The settings of a plain dict (a config, a checkpoint's hyperparameters).

        Raises:
            ValueError: ``values`` is not a mapping, or holds a name that is not a setting
                (the message names it and the nearest accepted names).
        """
        if not isinstance(values, Mapping):
            raise ValueError(
                f"{cls.key} must be a mapping of {cls.__name__} settings, got {values!r}"
            )
        names = cls.field_names()
        unknown = [str(k) for k in values if k not in names]
        if unknown:
            close = difflib.get_close_matches(unknown[0], names, n=3)
            hint = (
                "did you mean " + " or ".join(repr(n) for n in close) + "?"
                if close
                else "accepted: " + ", ".join(names)
            )
            raise ValueError(f"{cls.key}.{unknown[0]}: unknown setting of {cls.__name__}; {hint}")
        return cls(**values)

    @classmethod
    def coerce(cls, value: Self | Mapping[str, Any] | None) -> Self:
        """``value`` as settings: ``None`` gives the defaults, a dict :meth:`from_dict`.

        Raises:
            ValueError: an unknown name or a bad value (see :meth:`from_dict`).
            TypeError: ``value`` is neither settings, a mapping nor ``None``.
        """
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            return cls.from_dict(value)
        raise TypeError(
            f"{cls.key} must be a {cls.__name__}, a dict of its settings or None, "
            f"got {type(value).__name__}"
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain data (what checkpoints hold, loadable with ``weights_only=True``)."""
        return dataclasses.asdict(self)


# --- the parts ---------------------------------------------------------------------------


@dataclass(frozen=True)
class GraphEncoderSettings(_Settings):
    """Settings of the graph policy's :class:`~sir_pyg.nn.SceneGraphEncoder` (one per view,
    or one for all; :class:`~sir_pyg.policies.GraphObservationEncoder`). The node, goal and
    edge sizes come from the data.

    Args:
        variant (str, optional): Sparsification: ``none``, ``random``, ``naive``,
            ``threshold``, ``topk`` or ``sir``. (default: ``"sir"``)
        hidden_channels (int, optional): GNN width. (default: ``128``)
        out_channels (int, optional): Embedding size; ``None`` is ``hidden_channels``.
            (default: ``None``)
        k (int, optional): Nodes kept per graph, required by ``naive`` and ``topk``,
            optional for ``random`` (else the task's number of relevant nodes).
            (default: ``None``)
        threshold (float, optional): Score threshold of ``threshold``, in ``[0, 1]``.
            (default: ``0.5``)
        heads (int, optional): Attention heads of the GNN layers. (default: ``4``)
        num_layers (int, optional): Residual GNN layers. (default: ``2``)
        scorer_hidden_channels (int, optional): Width of the node scorer
            (:class:`~sir_pyg.nn.FiLMDecoder`); a multiple of ``scorer_heads``.
            (default: ``128``)
        scorer_layers (int, optional): Layers of the node scorer. (default: ``2``)
        scorer_heads (int, optional): Attention heads of the node scorer. (default: ``4``)
        dropout (float, optional): Dropout of the GNN blocks and the scorer, in ``[0, 1)``.
            (default: ``0.0``)
        histogram_weight (float, optional): Weight of the soft-histogram loss, ``>= 0``.
            (default: ``0.1``)
        grounding_weight (float, optional): Weight of the grounding loss, ``>= 0``.
            (default: ``1.0``)
        grounding_loss (str, optional): ``l1`` on the node weights (the paper's) or ``bce``
            on the node scores. (default: ``"l1"``)
        num_bins (int, optional): Soft-histogram bins, ``>= 2``. (default: ``10``)
        sigma (float, optional): Soft-histogram kernel width, ``> 0``. (default: ``0.05``)
        seed (int, optional): Seed of the ``random`` variant's generator. (default: ``0``)
        shared (bool, optional): One encoder for all views instead of one per view.
            (default: ``True``)
    """

    key: ClassVar[str] = "model.graph"

    variant: Variant = "sir"
    hidden_channels: int = 128
    out_channels: int | None = None
    k: int | None = None
    threshold: float = 0.5
    heads: int = 4
    num_layers: int = 2
    scorer_hidden_channels: int = 128
    scorer_layers: int = 2
    scorer_heads: int = 4
    dropout: float = 0.0
    histogram_weight: float = c.HISTOGRAM_WEIGHT
    grounding_weight: float = 1.0
    grounding_loss: GroundingLoss = "l1"
    num_bins: int = c.HISTOGRAM_BINS
    sigma: float = c.HISTOGRAM_SIGMA
    seed: int = 0
    shared: bool = True

    def __post_init__(self) -> None:
        name = self._name
        _check_choice(name("variant"), self.variant, get_args(Variant))
        for field in (
            "hidden_channels",
            "heads",
            "num_layers",
            "scorer_hidden_channels",
            "scorer_layers",
            "scorer_heads",
        ):
            _check_int(name(field), getattr(self, field), 1)
        for field in ("out_channels", "k"):
            if getattr(self, field) is not None:
                _check_int(name(field), getattr(self, field), 1)
        if self.k is None and self.variant in (c.VARIANT_NAIVE, c.VARIANT_TOPK):
            raise ValueError(
                f"{name('k')} must be an int >= 1 for variant {self.variant!r}, which keeps a "
                "fixed number of nodes per graph, got None"
            )
        learned = self.variant not in (c.VARIANT_NONE, c.VARIANT_RANDOM)
        if learned and self.scorer_hidden_channels % self.scorer_heads:
            raise ValueError(
                f"{name('scorer_heads')} must divide scorer_hidden_channels "
                f"({self.scorer_hidden_channels}), got {self.scorer_heads}"
            )
        self._float("threshold", low=0.0, high=1.0)
        self._float("dropout", low=0.0, high=1.0, high_open=True)
        self._float("histogram_weight", low=0.0)
        self._float("grounding_weight", low=0.0)
        self._float("sigma", low=0.0, low_open=True)
        _check_choice(name("grounding_loss"), self.grounding_loss, get_args(GroundingLoss))
        _check_int(name("num_bins"), self.num_bins, 2)
        _check_int(name("seed"), self.seed)
        _check_bool(name("shared"), self.shared)


@dataclass(frozen=True)
class ImageEncoderSettings(_Settings):
    """Settings of the image baselines' ResNet
    (:class:`~sir_pyg.policies.ImageObservationEncoder`; ``observation: image``,
    ``image_film`` and ``image_pointcloud``). FiLM, the goal size and the number of views
    follow from the observation and the data.

    Args:
        out_channels (int, optional): Token width. (default: ``256``)
        weights (str, optional): A ``torchvision`` ``ResNet18_Weights`` name
            (``IMAGENET1K_V1``, ``DEFAULT``), or ``None`` for a random initialisation
            (offline); ``resnet18`` only. (default: ``None``)
        backbone (str, optional): ``resnet18`` (torchvision's) or ``crop_encoder`` (the
            pre-trained ResNet8 crop encoder of ``pretrained``, fine-tuned: the paper's
            "own pre-trained image" row). (default: ``"resnet18"``)
        pretrained (str, optional): The crop-encoder checkpoint ``crop_encoder`` starts
            from (e.g. ``data/encoders/crop_resnet8.pt``; the pre-training stage trains a
            missing one, see :func:`~sir_pyg.pipeline.pretrain.pretrain_encoders`);
            required by ``crop_encoder``, refused with ``resnet18``. (default: ``None``)
        resize (int, optional): Resample the camera images to ``resize`` × ``resize``
            before the backbone (a lower resolution for small budgets); ``None`` keeps the
            camera's. (default: ``None``)
    """

    key: ClassVar[str] = "model.image"

    out_channels: int = 256
    weights: str | None = None
    backbone: ImageBackbone = "resnet18"
    pretrained: str | None = None
    resize: int | None = None

    def __post_init__(self) -> None:
        name = self._name
        _check_int(name("out_channels"), self.out_channels, 1)
        if self.resize is not None:
            _check_int(name("resize"), self.resize, 16)
        _check_choice(name("backbone"), self.backbone, get_args(ImageBackbone))
        if self.weights is not None:
            from torchvision.models import ResNet18_Weights

            names = (*(w.name for w in ResNet18_Weights), "DEFAULT")
            given = self.weights
            if not isinstance(given, str) or given.removeprefix("ResNet18_Weights.") not in names:
                raise ValueError(
                    f"{name('weights')} must be None or one of {names}, got {self.weights!r}"
                )
        if self.pretrained is not None and not isinstance(self.pretrained, str):
            raise ValueError(
                f"{name('pretrained')} must be a checkpoint path or None, got {self.pretrained!r}"
            )
        if self.backbone == "crop_encoder":
            if self.pretrained is None or not self.pretrained.strip():
                raise ValueError(
                    f"{name('pretrained')} must name the crop-encoder checkpoint that backbone "
                    f"crop_encoder starts from (e.g. data/encoders/crop_resnet8.pt), got "
                    f"{self.pretrained!r}"
                )
            if self.weights is not None:
                raise ValueError(
                    f"{name('weights')} are torchvision ResNet18 weights, not read by backbone "
                    f"crop_encoder (it starts from {name('pretrained')}); got {self.weights!r}"
                )
        elif self.pretrained is not None:
            raise ValueError(
                f"{name('pretrained')} is a crop-encoder checkpoint, read by backbone "
                f"crop_encoder only (the ResNet18 starts from {name('weights')}); got "
                f"{self.pretrained!r} with backbone {self.backbone!r}"
            )


@dataclass(frozen=True)
class PointCloudEncoderSettings(_Settings):
    """Settings of the point-cloud baselines' patch encoder
    (:class:`~sir_pyg.policies.PointCloudObservationEncoder`; ``observation: pointcloud``
    and ``image_pointcloud``).

    Args:
        out_channels (int, optional): Token width. (default: ``256``)
        num_patches (int, optional): Patches (tokens) per cloud, by farthest point
            sampling. (default: ``64``)
        patch_size (int, optional): Points per patch (nearest neighbours of its centre).
            (default: ``32``)
        hidden_channels (int, optional): Width of the patch MLPs. (default: ``128``)
        in_channels (int, optional): Features per point, xyz first, ``>= 3``.
            (default: ``6``)
    """

    key: ClassVar[str] = "model.pointcloud"

    out_channels: int = 256
    num_patches: int = 64
    patch_size: int = 32
    hidden_channels: int = 128
    in_channels: int = 6

    def __post_init__(self) -> None:
        for field in ("out_channels", "num_patches", "patch_size", "hidden_channels"):
            _check_int(self._name(field), getattr(self, field), 1)
        _check_int(self._name("in_channels"), self.in_channels, 3)


def _check_heads(settings: _Settings, width: int, heads: int) -> None:
    _check_int(settings._name("heads"), heads, 1)
    if width % heads:
        raise ValueError(f"{settings._name('heads')} must divide width ({width}), got {heads}")


@dataclass(frozen=True)
class DiffusionHeadSettings(_Settings):
    """Settings of the MDT-style :class:`~sir_pyg.policies.DiffusionHead`
    (``head: diffusion``). The condition width, action size and chunk come from the model.

    Args:
        width (int, optional): Transformer width. (default: ``128``)
        encoder_layers (int, optional): Condition-encoder layers, ``>= 0``. (default: ``2``)
        decoder_layers (int, optional): Action-decoder layers. (default: ``3``)
        heads (int, optional): Attention heads; divides ``width``. (default: ``4``)
        dropout (float, optional): Dropout, in ``[0, 1)``. (default: ``0.0``)
        sigma_data (float, optional): EDM's data standard deviation, ``> 0``.
            (default: ``0.5``)
        sigma_min (float, optional): Smallest noise level, ``> 0``. (default: ``0.001``)
        sigma_max (float, optional): Largest noise level, ``> sigma_min``.
            (default: ``80.0``)
        sigma_scale (float, optional): Scale of the training noise distribution, ``> 0``.
            (default: ``0.5``)
        sampling_steps (int, optional): Sampler steps per action chunk. (default: ``10``)
        max_cond_tokens (int, optional): Most condition tokens (positional embeddings).
            (default: ``256``)
    """

    key: ClassVar[str] = "model.diffusion"

    width: int = 128
    encoder_layers: int = 2
    decoder_layers: int = 3
    heads: int = 4
    dropout: float = 0.0
    sigma_data: float = 0.5
    sigma_min: float = 0.001
    sigma_max: float = 80.0
    sigma_scale: float = 0.5
    sampling_steps: int = 10
    max_cond_tokens: int = 256

    def __post_init__(self) -> None:
        name = self._name
        for field in ("width", "decoder_layers", "sampling_steps", "max_cond_tokens"):
            _check_int(name(field), getattr(self, field), 1)
        _check_int(name("encoder_layers"), self.encoder_layers, 0)
        _check_heads(self, self.width, self.heads)
        self._float("dropout", low=0.0, high=1.0, high_open=True)
        for field in ("sigma_data", "sigma_min", "sigma_scale"):
            self._float(field, low=0.0, low_open=True)
        self._float("sigma_max", low=self.sigma_min, low_open=True)


@dataclass(frozen=True)
class BCTransformerHeadSettings(_Settings):
    """Settings of the :class:`~sir_pyg.policies.BCTransformerHead`
    (``head: bc_transformer``). The condition width, action size and chunk come from the
    model.

    Args:
        width (int, optional): Transformer width. (default: ``256``)
        encoder_layers (int, optional): Condition-encoder layers. (default: ``2``)
        decoder_layers (int, optional): Action-query decoder layers. (default: ``2``)
        heads (int, optional): Attention heads; divides ``width``. (default: ``4``)
        dropout (float, optional): Dropout, in ``[0, 1)``. (default: ``0.0``)
        output (str, optional): ``gmm`` (a mixture per action, for multi-modal demos) or
            ``deterministic``. (default: ``"gmm"``)
        num_modes (int, optional): Mixture components of ``gmm``. (default: ``5``)
        criterion (str, optional): Loss of ``deterministic``: ``mse`` or ``l1``.
            (default: ``"mse"``)
        min_std (float, optional): Smallest mixture standard deviation, ``> 0``.
            (default: ``1e-4``)
        max_cond_tokens (int, optional): Most condition tokens (positional embeddings).
            (default: ``64``)
    """

    key: ClassVar[str] = "model.bc_transformer"

    width: int = 256
    encoder_layers: int = 2
    decoder_layers: int = 2
    heads: int = 4
    dropout: float = 0.0
    output: BCOutput = "gmm"
    num_modes: int = 5
    criterion: BCCriterion = "mse"
    min_std: float = 1e-4
    max_cond_tokens: int = 64

    def __post_init__(self) -> None:
        name = self._name
        for field in ("width", "encoder_layers", "decoder_layers", "num_modes", "max_cond_tokens"):
            _check_int(name(field), getattr(self, field), 1)
        _check_heads(self, self.width, self.heads)
        self._float("dropout", low=0.0, high=1.0, high_open=True)
        _check_choice(name("output"), self.output, get_args(BCOutput))
        _check_choice(name("criterion"), self.criterion, get_args(BCCriterion))
        self._float("min_std", low=0.0, low_open=True)


HeadSettings = DiffusionHeadSettings | BCTransformerHeadSettings

#: Settings class of each ``PolicyModule`` settings argument.
SETTINGS_CLASSES: dict[str, type[_Settings]] = {
    "graph": GraphEncoderSettings,
    "image": ImageEncoderSettings,
    "pointcloud": PointCloudEncoderSettings,
    "diffusion": DiffusionHeadSettings,
    "bc_transformer": BCTransformerHeadSettings,
}


def used_settings(observation: str, head: str) -> tuple[str, ...]:
    """The settings keys a policy with ``observation`` and ``head`` reads.

    Raises:
        ValueError: an unknown observation or head.
    """
    _check_choice("model.observation", observation, OBSERVATIONS)
    _check_choice("model.head", head, HEADS)
    return (*ENCODER_SETTINGS[observation], head)


def resolve_settings(
    observation: str,
    head: str,
    settings: Mapping[str, Any],
    encoder: Mapping[str, Any] | None = None,
    head_kwargs: Mapping[str, Any] | None = None,
) -> dict[str, _Settings | None]:
    """The typed settings of a policy, by key (:data:`SETTINGS_KEYS`): those that
    ``observation`` and ``head`` read as settings (defaults where not given), ``None`` for
    the others, which are ignored.

    Args:
        observation (str): See :data:`OBSERVATIONS`.
        head (str): See :data:`HEADS`.
        settings (Mapping): Settings by key, each a settings object, a plain dict of its
            fields or ``None``; missing keys are ``None``.
        encoder (Mapping, optional): The encoder's settings as one plain dict, the form of
            checkpoints written before the typed settings: those of ``image`` or
            ``pointcloud``, or ``{"image": ..., "points": ...}`` for ``image_pointcloud``;
            ignored by graph policies. (default: ``None``)
        head_kwargs (Mapping, optional): The head's settings as a plain dict (same
            origin). (default: ``None``)

    Raises:
        ValueError: an unknown observation, head or setting, a bad value (naming the key),
            or a plain-dict form that disagrees with the typed setting of the same part.
    """
    used = used_settings(observation, head)
    unknown = sorted(set(settings) - set(SETTINGS_KEYS))
    if unknown:
        raise ValueError(f"unknown policy settings {unknown}; accepted: {SETTINGS_KEYS}")
    legacy: dict[str, tuple[str, Any]] = {}
    if encoder is not None and observation != "graph":
        if not isinstance(encoder, Mapping):
            raise ValueError(f"model.encoder must be a mapping or None, got {encoder!r}")
        if observation == "image_pointcloud":
            parts = {"image": "image", "points": "pointcloud"}
            extra = [str(k) for k in encoder if k not in parts]
            if extra:
                raise ValueError(
                    f"model.encoder.{extra[0]}: unknown part of the image_pointcloud encoder; "
                    "accepted: image, points"
                )
            for part, key in parts.items():
                if encoder.get(part) is not None:
                    legacy[key] = (f"model.encoder.{part}", encoder[part])
        else:
            legacy[ENCODER_SETTINGS[observation][0]] = ("model.encoder", encoder)
    if head_kwargs is not None:
        legacy[head] = ("model.head_kwargs", head_kwargs)
    out: dict[str, _Settings | None] = {}
    for key in SETTINGS_KEYS:
        if key not in used:
            out[key] = None
            continue
        cls = SETTINGS_CLASSES[key]
        typed = settings.get(key)
        value = cls.coerce(typed)
        if key in legacy:
            where, plain = legacy[key]
            try:
                given = cls.coerce(plain)
            except ValueError as err:
                # Name the key the caller wrote (``model.head_kwargs.width``).
                raise ValueError(str(err).replace(cls.key, where, 1)) from None
            if typed is not None and given != value:
                raise ValueError(
                    f"{where}: disagrees with {cls.key}, which sets the same part "
                    f"({given.to_dict()} vs {value.to_dict()}); set {cls.key} only"
                )
            value = given
        out[key] = value
    return out
