"""Typed policy settings (``sir_pyg.policies.settings``): the same names and defaults as
the constructors they configure, refusals that name the key and the value, plain-dict
round trips, and the settings a policy reads."""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any, get_args

import pytest
import torch

from sir_pyg import constants as c
from sir_pyg.nn import SceneGraphEncoder
from sir_pyg.nn.instruction_grounding_loss import GROUNDING_LOSSES
from sir_pyg.policies import (
    BCTransformerHead,
    DiffusionHead,
    GraphObservationEncoder,
    ImageObservationEncoder,
    PointCloudObservationEncoder,
    build_policy,
)
from sir_pyg.policies.bc_transformer_head import CRITERIA, OUTPUTS
from sir_pyg.policies.builders import build_encoder, build_head
from sir_pyg.policies.image_observation_encoder import BACKBONES
from sir_pyg.policies.settings import (
    HEADS,
    OBSERVATIONS,
    SETTINGS_KEYS,
    BCCriterion,
    BCOutput,
    BCTransformerHeadSettings,
    DiffusionHeadSettings,
    GraphEncoderSettings,
    GroundingLoss,
    ImageBackbone,
    ImageEncoderSettings,
    PointCloudEncoderSettings,
    Variant,
    resolve_settings,
    used_settings,
)

#: settings class -> (the constructors it configures, their arguments the model links).
CONSTRUCTORS: dict[type, tuple[tuple[Any, ...], set[str]]] = {
    GraphEncoderSettings: (
        (SceneGraphEncoder, GraphObservationEncoder),
        {"in_channels", "goal_channels", "edge_dim", "views", "encoder_kwargs"},
    ),
    ImageEncoderSettings: ((ImageObservationEncoder,), {"num_views", "film", "goal_channels"}),
    PointCloudEncoderSettings: ((PointCloudObservationEncoder,), set()),
    DiffusionHeadSettings: ((DiffusionHead,), {"cond_channels", "action_dim", "chunk"}),
    BCTransformerHeadSettings: ((BCTransformerHead,), {"cond_channels", "action_dim", "chunk"}),
}


@pytest.mark.parametrize("cls", list(CONSTRUCTORS), ids=lambda cls: cls.__name__)
def test_fields_are_the_constructor_arguments_with_their_defaults(cls: type) -> None:
    """Settings built from an old plain dict give the model the old constructors built:
    every argument a config chooses is a field, with the constructor's default."""
    targets, linked = CONSTRUCTORS[cls]
    expected: dict[str, Any] = {}
    for target in targets:
        for name, param in inspect.signature(target).parameters.items():
            if name not in linked and name not in expected:
                expected[name] = param.default
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    assert defaults == expected


def test_allowed_strings_are_the_packages() -> None:
    assert get_args(Variant) == c.VARIANTS
    assert get_args(GroundingLoss) == GROUNDING_LOSSES
    assert get_args(BCOutput) == OUTPUTS
    assert get_args(BCCriterion) == CRITERIA
    assert get_args(ImageBackbone) == BACKBONES
    assert set(OBSERVATIONS) == {"graph", "image", "image_film", "pointcloud", "image_pointcloud"}
    assert HEADS == ("diffusion", "bc_transformer")


#: (settings class, values, the message: key and value).
REFUSED = [
    (GraphEncoderSettings, {"variant": "best"}, r"model\.graph\.variant must be one of .*'best'"),
    (GraphEncoderSettings, {"hidden_channels": 0}, r"model\.graph\.hidden_channels .*>= 1, got 0"),
    (GraphEncoderSettings, {"hidden_channels": 8.0}, r"model\.graph\.hidden_channels .*got 8\.0"),
    (GraphEncoderSettings, {"heads": True}, r"model\.graph\.heads must be an int >= 1, got True"),
    (GraphEncoderSettings, {"out_channels": -1}, r"model\.graph\.out_channels .*got -1"),
    (GraphEncoderSettings, {"variant": "topk"}, r"model\.graph\.k .* variant 'topk'.*got None"),
    (GraphEncoderSettings, {"variant": "naive", "k": 0}, r"model\.graph\.k .*>= 1, got 0"),
    (GraphEncoderSettings, {"threshold": 1.5}, r"model\.graph\.threshold .*\[0, 1\], got 1\.5"),
    (GraphEncoderSettings, {"dropout": 1.0}, r"model\.graph\.dropout .*\[0, 1\), got 1\.0"),
    (GraphEncoderSettings, {"sigma": 0}, r"model\.graph\.sigma must be a number > 0, got 0"),
    (GraphEncoderSettings, {"histogram_weight": "a"}, r"model\.graph\.histogram_weight .*'a'"),
    (GraphEncoderSettings, {"grounding_weight": float("nan")}, r"grounding_weight .*got nan"),
    (GraphEncoderSettings, {"grounding_loss": "l2"}, r"model\.graph\.grounding_loss .*'l2'"),
    (GraphEncoderSettings, {"num_bins": 1}, r"model\.graph\.num_bins .*>= 2, got 1"),
    (GraphEncoderSettings, {"shared": "yes"}, r"model\.graph\.shared .*true or false, got 'yes'"),
    (
        GraphEncoderSettings,
        {"scorer_hidden_channels": 30, "scorer_heads": 4},
        r"model\.graph\.scorer_heads must divide scorer_hidden_channels \(30\), got 4",
    ),
    (ImageEncoderSettings, {"out_channels": 0}, r"model\.image\.out_channels .*got 0"),
    (ImageEncoderSettings, {"resize": 8}, r"model\.image\.resize must be an int >= 16, got 8"),
    (ImageEncoderSettings, {"weights": "IMAGENET"}, r"model\.image\.weights .*'IMAGENET'"),
    (ImageEncoderSettings, {"backbone": "vgg"}, r"model\.image\.backbone must be one of .*'vgg'"),
    (
        ImageEncoderSettings,
        {"backbone": "crop_encoder"},
        r"model\.image\.pretrained must name the crop-encoder checkpoint .*got None",
    ),
    (
        ImageEncoderSettings,
        {"backbone": "crop_encoder", "pretrained": " "},
        r"model\.image\.pretrained must name the crop-encoder checkpoint .*got ' '",
    ),
    (
        ImageEncoderSettings,
        {"backbone": "crop_encoder", "pretrained": "c.pt", "weights": "DEFAULT"},
        r"model\.image\.weights are torchvision ResNet18 weights, .*got 'DEFAULT'",
    ),
    (
        ImageEncoderSettings,
        {"pretrained": "c.pt"},
        r"model\.image\.pretrained is a crop-encoder checkpoint.*'c\.pt' with backbone 'resnet18'",
    ),
    (
        ImageEncoderSettings,
        {"pretrained": 3},
        r"model\.image\.pretrained must be a checkpoint path",
    ),
    (PointCloudEncoderSettings, {"in_channels": 2}, r"model\.pointcloud\.in_channels .*>= 3"),
    (PointCloudEncoderSettings, {"num_patches": 0}, r"model\.pointcloud\.num_patches .*got 0"),
    (DiffusionHeadSettings, {"width": 30}, r"model\.diffusion\.heads must divide width \(30\)"),
    (DiffusionHeadSettings, {"encoder_layers": -1}, r"model\.diffusion\.encoder_layers .*>= 0"),
    (DiffusionHeadSettings, {"sampling_steps": 0}, r"model\.diffusion\.sampling_steps .*got 0"),
    (DiffusionHeadSettings, {"sigma_min": 100.0}, r"model\.diffusion\.sigma_max .*> 100"),
    (DiffusionHeadSettings, {"sigma_data": 0.0}, r"model\.diffusion\.sigma_data .*> 0"),
    (BCTransformerHeadSettings, {"output": "mdn"}, r"model\.bc_transformer\.output .*'mdn'"),
    (BCTransformerHeadSettings, {"criterion": "huber"}, r"bc_transformer\.criterion .*'huber'"),
    (BCTransformerHeadSettings, {"encoder_layers": 0}, r"bc_transformer\.encoder_layers .*got 0"),
    (BCTransformerHeadSettings, {"min_std": 0.0}, r"model\.bc_transformer\.min_std .*> 0"),
    (BCTransformerHeadSettings, {"heads": 3}, r"model\.bc_transformer\.heads must divide width"),
]


@pytest.mark.parametrize(("cls", "values", "match"), REFUSED)
def test_bad_values_are_refused_naming_key_and_value(
    cls: type, values: dict[str, Any], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        cls(**values)
    with pytest.raises(ValueError, match=match):
        cls.from_dict(values)  # type: ignore[attr-defined]


@pytest.mark.parametrize("cls", list(CONSTRUCTORS), ids=lambda cls: cls.__name__)
def test_plain_dict_round_trip(cls: type) -> None:
    settings = cls()
    plain = settings.to_dict()  # type: ignore[attr-defined]
    assert plain == dataclasses.asdict(settings)
    assert all(isinstance(v, (int, float, str, bool, type(None))) for v in plain.values())
    assert cls.from_dict(plain) == settings  # type: ignore[attr-defined]
    assert cls.coerce(None) == settings  # type: ignore[attr-defined]
    assert cls.coerce(settings) is settings  # type: ignore[attr-defined]
    assert cls.coerce(plain) == settings  # type: ignore[attr-defined]
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.width = 1  # type: ignore[attr-defined]
    with pytest.raises(TypeError, match=rf"must be a {cls.__name__}, a dict .* got list"):
        cls.coerce([])  # type: ignore[attr-defined]


def test_unknown_names_are_refused_with_the_nearest() -> None:
    with pytest.raises(ValueError, match=r"^model\.graph\.hiden_channels: .*'hidden_channels'"):
        GraphEncoderSettings.from_dict({"variant": "sir", "hiden_channels": 3})
    with pytest.raises(ValueError, match=r"^model\.diffusion\.zzz: .*accepted: width, "):
        DiffusionHeadSettings.from_dict({"zzz": 1})
    with pytest.raises(ValueError, match=r"model\.bc_transformer must be a mapping"):
        BCTransformerHeadSettings.from_dict(3)  # type: ignore[arg-type]


def test_numbers_are_stored_as_floats() -> None:
    s = GraphEncoderSettings(threshold=1, grounding_weight=2, variant="threshold")
    assert s.threshold == 1.0 and isinstance(s.threshold, float)
    assert isinstance(s.grounding_weight, float)
    assert GraphEncoderSettings(threshold=1) == GraphEncoderSettings(threshold=1.0)
    assert ImageEncoderSettings(weights="ResNet18_Weights.IMAGENET1K_V1").weights.endswith("V1")


def test_each_policy_reads_the_settings_of_its_observation_and_head() -> None:
    assert used_settings("graph", "diffusion") == ("graph", "diffusion")
    assert used_settings("image_film", "bc_transformer") == ("image", "bc_transformer")
    assert used_settings("image_pointcloud", "diffusion") == ("image", "pointcloud", "diffusion")
    with pytest.raises(ValueError, match=r"model\.observation must be one of .*'video'"):
        used_settings("video", "diffusion")
    with pytest.raises(ValueError, match=r"model\.head must be one of .*'gpt'"):
        used_settings("graph", "gpt")
    given = {"graph": {"variant": "none"}, "diffusion": {"width": 64}, "image": {"zz": 1}}
    # The image settings are not read by a graph policy: not even checked.
    out = resolve_settings("graph", "diffusion", given)
    assert set(out) == set(SETTINGS_KEYS)
    assert out["graph"] == GraphEncoderSettings(variant="none")
    assert out["diffusion"] == DiffusionHeadSettings(width=64)
    assert out["image"] is out["pointcloud"] is out["bc_transformer"] is None
    # The head not chosen gets nothing of the other head's settings.
    bc = resolve_settings("graph", "bc_transformer", given)
    assert bc["bc_transformer"] == BCTransformerHeadSettings() and bc["diffusion"] is None
    with pytest.raises(ValueError, match=r"unknown policy settings \['encoders'\]"):
        resolve_settings("graph", "diffusion", {"encoders": {}})


def test_the_one_dict_forms_of_older_checkpoints() -> None:
    assert resolve_settings("graph", "bc_transformer", {}, head_kwargs={"width": 32})[
        "bc_transformer"
    ] == BCTransformerHeadSettings(width=32)
    out = resolve_settings(
        "image_pointcloud", "diffusion", {}, encoder={"image": {"out_channels": 8}, "points": {}}
    )
    assert out["image"] == ImageEncoderSettings(out_channels=8)
    assert out["pointcloud"] == PointCloudEncoderSettings()
    points = resolve_settings("pointcloud", "diffusion", {}, encoder={"num_patches": 8})
    assert points["pointcloud"] == PointCloudEncoderSettings(num_patches=8)
    # Graph policies never read `encoder` (as before).
    assert resolve_settings("graph", "diffusion", {}, encoder={"num_patches": 8})["image"] is None
    # Both forms for one part: accepted when they agree.
    same = resolve_settings(
        "graph", "diffusion", {"diffusion": {"width": 32}}, head_kwargs={"width": 32}
    )
    assert same["diffusion"] == DiffusionHeadSettings(width=32)
    with pytest.raises(ValueError, match=r"^model\.head_kwargs: disagrees with model\.diffusion"):
        resolve_settings("graph", "diffusion", {"diffusion": {"width": 32}}, head_kwargs={})
    with pytest.raises(
        ValueError, match=r"^model\.encoder\.num_patches: .*accepted: image, points"
    ):
        resolve_settings("image_pointcloud", "diffusion", {}, encoder={"num_patches": 8})
    with pytest.raises(ValueError, match=r"^model\.encoder\.points\.num_patchs: .*'num_patches'"):
        resolve_settings("image_pointcloud", "diffusion", {}, encoder={"points": {"num_patchs": 8}})
    with pytest.raises(
        ValueError, match=r"^model\.encoder\.image: .*accepted: out_channels, weights"
    ):
        resolve_settings("image", "diffusion", {}, encoder={"image": {"out_channels": 8}})


def test_build_policy_takes_the_typed_settings() -> None:
    torch.manual_seed(0)
    policy = build_policy(
        observation="graph",
        head="bc_transformer",
        node_dim=5,
        edge_dim=1,
        goal_dim=8,
        action_dim=7,
        proprio_dim=0,
        views=["a", "b"],
        chunk=4,
        token_dim=16,
        graph=GraphEncoderSettings(variant="topk", k=2, hidden_channels=16, shared=False),
        diffusion=DiffusionHeadSettings(width=8, heads=2),
        bc_transformer=BCTransformerHeadSettings(width=16, heads=2, output="deterministic"),
    )
    enc = policy.encoder
    assert isinstance(enc, GraphObservationEncoder) and not enc.shared
    first = enc.encoders["a"]
    assert isinstance(first, SceneGraphEncoder)
    assert (first.variant, first.k, first.hidden_channels) == ("topk", 2, 16)
    assert enc.encoders["a"] is not enc.encoders["b"]
    head = policy.head
    assert isinstance(head, BCTransformerHead)
    assert (head.width, head.output, head.chunk) == (16, "deterministic", 4)
    # Defaults for what is not given; the settings of the other head are ignored.
    assert isinstance(build_head("diffusion", 16, 7, 4), DiffusionHead)
    image = build_encoder("image_film", 0, 0, 8, ["a"], image=ImageEncoderSettings(out_channels=8))
    assert isinstance(image, ImageObservationEncoder) and image.film and image.out_channels == 8
    assert image.resize is None
    small = build_encoder("image", 0, 0, 8, ["a"], image=ImageEncoderSettings(resize=64))
    assert isinstance(small, ImageObservationEncoder) and small.resize == 64


def test_build_encoder_passes_the_crop_encoder_backbone(tmp_path: Any) -> None:
    from sir_pyg.encoders import ResNet8, save_encoder

    path = str(save_encoder(ResNet8(widths=(4, 4, 4)), tmp_path / "crop.pt"))
    own = ImageEncoderSettings(out_channels=8, backbone="crop_encoder", pretrained=path)
    assert ImageEncoderSettings.from_dict(own.to_dict()) == own
    for observation in ("image", "image_film"):
        image = build_encoder(observation, 0, 0, 8, ["a", "b"], image=own)
        assert isinstance(image, ImageObservationEncoder)
        assert (image.backbone_name, image.pretrained) == ("crop_encoder", path)
        assert image.film == (observation == "image_film") and image.proj.in_features == 37


def test_build_policy_refuses_other_types() -> None:
    with pytest.raises(TypeError, match=r"`graph` must be a GraphEncoderSettings .*from_dict"):
        build_encoder("graph", 5, 1, 8, ["a"], graph={"variant": "sir"})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"`diffusion` must be a DiffusionHeadSettings"):
        build_head("diffusion", 16, 7, 4, BCTransformerHeadSettings())
    with pytest.raises(ValueError, match=r"model\.observation must be one of .*'video'"):
        build_encoder("video", 5, 1, 8, ["a"])
    with pytest.raises(ValueError, match=r"model\.head must be one of .*'gpt'"):
        build_head("gpt", 16, 7, 4)
