"""The policy settings through the command line (``sir_pyg.cli``): a misspelt key, a wrong
type or a bad value of the graph, encoder or head settings is one line naming the key,
before any data work; the experiment configs stack as partial overrides, and switching the
head inherits nothing of the other head's settings."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

from sir_pyg.cli import SirCLI, main
from sir_pyg.policies import BCTransformerHead, DiffusionHead
from sir_pyg.policies.settings import (
    SETTINGS_KEYS,
    BCTransformerHeadSettings,
    DiffusionHeadSettings,
    GraphEncoderSettings,
    ImageEncoderSettings,
    PointCloudEncoderSettings,
)
from sir_pyg.training import PolicyModule

CONF = Path(__file__).resolve().parents[2] / "conf"
SIR = str(CONF / "sir.yaml")
BC = str(CONF / "heads" / "bc_transformer.yaml")
TOPK = str(CONF / "variants" / "topk.yaml")
IMAGE_POINTCLOUD = str(CONF / "baselines" / "image_pointcloud.yaml")
IMAGE_OWN = str(CONF / "baselines" / "image_own.yaml")
ARGS = "--model.init_args."

#: (extra arguments, key named, texts the line holds: the value and what is allowed).
REFUSED: dict[str, tuple[list[str], str, list[str]]] = {
    "misspelt graph key": (
        [ARGS + "graph.hiden_channels", "3"],
        "model.init_args.graph.hiden_channels",
        ["unknown key", "did you mean 'hidden_channels'"],
    ),
    "graph type": (
        [ARGS + "graph.hidden_channels", "abc"],
        "model.init_args.graph.hidden_channels",
        ["expected an int", "'abc'"],
    ),
    "graph range": (
        [ARGS + "graph.hidden_channels", "0"],
        "model.init_args.graph.hidden_channels",
        [">= 1", "got 0"],
    ),
    "graph bool": (
        [ARGS + "graph.shared", "maybe"],
        "model.init_args.graph.shared",
        ["expected a bool", "'maybe'"],
    ),
    "graph variant": (
        [ARGS + "graph.variant", "best"],
        "model.init_args.graph.variant",
        ["'best'", "'sir'", "'topk'"],
    ),
    "fixed k without k": (
        [ARGS + "graph.variant", "topk"],
        "model.init_args.graph.k",
        ["variant 'topk'", "got None"],
    ),
    "misspelt head key": (
        [ARGS + "diffusion.widht", "3"],
        "model.init_args.diffusion.widht",
        ["did you mean 'width'"],
    ),
    "head heads": (
        [ARGS + "diffusion.heads", "3"],
        "model.init_args.diffusion.heads",
        ["must divide width (128)", "got 3"],
    ),
    "bc output": (
        [ARGS + "bc_transformer.output", "mdn"],
        "model.init_args.bc_transformer.output",
        ["'deterministic'", "'gmm'", "'mdn'"],
    ),
    "head name": (
        [ARGS + "head", "gpt"],
        "model.init_args.head",
        ["'diffusion'", "'bc_transformer'", "'gpt'"],
    ),
    "observation name": (
        [ARGS + "observation", "video"],
        "model.init_args.observation",
        ["'image_pointcloud'", "'video'"],
    ),
    "image weights": (
        [ARGS + "image.weights", "IMAGENET"],
        "model.init_args.image.weights",
        ["'IMAGENET1K_V1'", "'IMAGENET'"],
    ),
    "image backbone": (
        [ARGS + "image.backbone", "vgg"],
        "model.init_args.image.backbone",
        ["'resnet18'", "'crop_encoder'", "'vgg'"],
    ),
    "crop encoder without its checkpoint": (
        [ARGS + "observation", "image", ARGS + "image.backbone", "crop_encoder"],
        "model.init_args.image.pretrained",
        ["crop-encoder checkpoint", "got None"],
    ),
    "torchvision weights for the crop encoder": (
        ["-c", IMAGE_OWN, ARGS + "image.weights", "IMAGENET1K_V1"],
        "model.init_args.image.weights",
        ["not read by backbone crop_encoder", "'IMAGENET1K_V1'"],
    ),
    "point features": (
        [ARGS + "pointcloud.in_channels", "2"],
        "model.init_args.pointcloud.in_channels",
        [">= 3", "got 2"],
    ),
    "misspelt key in the one-dict form": (
        [ARGS + "head_kwargs", '{"widht": 3}'],
        "model.init_args.head_kwargs.widht",
        ["did you mean 'width'"],
    ),
    "one-dict form disagreeing": (
        [ARGS + "head_kwargs", '{"width": 64}'],
        "model.init_args.head_kwargs",
        ["disagrees with model.diffusion"],
    ),
}


@pytest.fixture(autouse=True)
def plain_argv(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No pytest arguments in sys.argv (LightningCLI warns), no debug setting, and a
    working directory of its own (the config's relative paths land there)."""
    monkeypatch.setattr(sys, "argv", ["lightning"])
    monkeypatch.delenv("SIR_DEBUG", raising=False)
    monkeypatch.chdir(tmp_path)


def _refusal(args: list[str], capfd: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 2
    err = capfd.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_bad_setting_is_one_line_naming_the_key_before_any_data_work(
    case: str, data_work: list[str], capfd: pytest.CaptureFixture[str]
) -> None:
    extra, key, texts = REFUSED[case]
    line = _refusal(["fit", "-c", SIR, *extra], capfd)
    assert line.startswith(f"lightning: error: {key}: "), line
    for text in texts:
        assert text in line, (text, line)
    assert data_work == []


def test_misspelt_key_in_a_stacked_config_file(
    tmp_path: Path, data_work: list[str], capfd: pytest.CaptureFixture[str]
) -> None:
    overlay = tmp_path / "mine.yaml"
    overlay.write_text("model:\n  init_args:\n    bc_transformer:\n      outptu: gmm\n")
    line = _refusal(["fit", "-c", SIR, "-c", BC, "-c", str(overlay)], capfd)
    assert line.startswith("lightning: error: model.init_args.bc_transformer.outptu: "), line
    assert "did you mean 'output'" in line
    assert data_work == []


def _model(*args: str) -> PolicyModule:
    cli = main(["-c", SIR, *args, "--trainer.accelerator", "cpu"], run=False)
    assert isinstance(cli.model, PolicyModule)
    return cli.model


def _sir_graph() -> dict[str, Any]:
    graph = yaml.safe_load(Path(SIR).read_text())["model"]["init_args"]["graph"]
    return GraphEncoderSettings.from_dict(graph).to_dict()


def test_switching_the_head_inherits_nothing_of_the_other_head(data_work: list[str]) -> None:
    """``conf/heads/bc_transformer.yaml`` on ``conf/sir.yaml``: the BC head gets the
    overlay's settings over its own defaults, none of the diffusion head's (also not a
    diffusion value given on the command line for a name both heads have)."""
    bc_file = yaml.safe_load(Path(BC).read_text())["model"]["init_args"]["bc_transformer"]
    model = _model("-c", BC, ARGS + "diffusion.dropout", "0.5", ARGS + "diffusion.heads", "8")
    assert isinstance(model.policy.head, BCTransformerHead)
    assert model.hparams["bc_transformer"] == BCTransformerHeadSettings(**bc_file).to_dict()
    assert model.hparams["bc_transformer"]["dropout"] == 0.0
    assert model.hparams["bc_transformer"]["max_cond_tokens"] == 64  # not diffusion's 256
    assert model.hparams["diffusion"] is None and model.model_name == "sir+bc"
    # And back: the diffusion settings of conf/sir.yaml are intact.
    back = _model("-c", BC, ARGS + "head", "diffusion")
    assert isinstance(back.policy.head, DiffusionHead)
    sir_head = yaml.safe_load(Path(SIR).read_text())["model"]["init_args"]["diffusion"]
    assert back.hparams["diffusion"] == DiffusionHeadSettings(**sir_head).to_dict()
    assert back.hparams["bc_transformer"] is None
    assert data_work == []


def test_experiment_configs_are_partial_overrides(data_work: list[str]) -> None:
    topk = _model("-c", TOPK)
    assert topk.hparams["graph"] == {**_sir_graph(), "variant": "topk", "k": 4}
    assert topk.model_name == "topk"
    both = _model("-c", IMAGE_POINTCLOUD)
    assert both.hparams["image"] == ImageEncoderSettings(out_channels=128).to_dict()
    assert (
        both.hparams["pointcloud"]
        == PointCloudEncoderSettings(out_channels=128, num_patches=32, patch_size=32).to_dict()
    )
    assert both.hparams["graph"] is None and both.model_name == "image_pointcloud"
    # A config written in the one-dict form still works.
    old = Path("old.yaml")
    old.write_text(
        "model:\n  init_args:\n    head: bc_transformer\n    head_kwargs:\n"
        "      width: 64\n      output: deterministic\n"
    )
    legacy = _model("-c", str(old))
    assert (
        legacy.hparams["bc_transformer"]
        == BCTransformerHeadSettings(width=64, output="deterministic").to_dict()
    )
    assert legacy.hparams["head_kwargs"] is None
    assert data_work == []


def test_own_pretrained_image_row_starts_from_its_checkpoint(data_work: list[str]) -> None:
    """``conf/baselines/image_own.yaml`` with its crop encoder in place (the working
    directory is the test's): the image encoder is that ResNet8, named ``image_own``."""
    from sir_pyg.encoders import ResNet8, read_checkpoint, save_encoder
    from sir_pyg.policies import ImageObservationEncoder

    path = "data/encoders/crop_resnet8.pt"
    torch.manual_seed(0)
    save_encoder(ResNet8(), path)
    model = _model("-c", IMAGE_OWN)
    own = ImageEncoderSettings(out_channels=128, backbone="crop_encoder", pretrained=path)
    assert model.hparams["image"] == own.to_dict() and model.model_name == "image_own"
    encoder = model.policy.encoder
    assert isinstance(encoder, ImageObservationEncoder) and encoder.pretrained == path
    saved = read_checkpoint(path)["state_dict"]["stem.0.weight"]
    assert torch.equal(encoder.stem[0].weight, saved)
    assert data_work == []


def test_a_missing_image_backbone_is_pretrained_before_the_model_is_built(
    data_work: list[str], capfd: pytest.CaptureFixture[str]
) -> None:
    """The model reads the crop encoder when built, so the CLI pre-trains a missing one
    first; the settings are still refused before any data work."""
    assert not Path("data/encoders/crop_resnet8.pt").exists()
    own = ["fit", "-c", SIR, "-c", IMAGE_OWN, "--trainer.accelerator", "cpu"]
    line = _refusal([*own, "--data.init_args.val_fraction", "1.5"], capfd)
    assert line.startswith("lightning: error: data.init_args.val_fraction: "), line
    line = _refusal([*own, "--pretrain.max_epochs", "0"], capfd)
    assert line.startswith("lightning: error: pretrain.max_epochs: "), line
    line = _refusal([*own, ARGS + "diffusion.heads", "3"], capfd)  # checked by the model
    assert line.startswith("lightning: error: model.init_args.diffusion.heads: "), line
    assert data_work == []
    # Good settings: pre-training is the first data work (the recording stub stops it).
    with pytest.raises(AssertionError, match="pretrain_encoders ran"):
        main([*own, "--collect", "null"])
    assert data_work == ["pretrain_encoders"]


class _BuiltError(Exception):
    """Raised where the data stages would start, once the model is built."""


def _built_by(args: list[str], monkeypatch: pytest.MonkeyPatch) -> PolicyModule:
    """The model ``lightning fit <args>`` builds (stopped before the data stages)."""
    built: list[PolicyModule] = []

    def capture(self: SirCLI, upto: str = "cache") -> None:
        assert isinstance(self.model, PolicyModule)
        built.append(self.model)
        raise _BuiltError

    monkeypatch.setattr(SirCLI, "run_data_stages", capture)
    with pytest.raises(_BuiltError):
        main(args)
    return built[0]


def test_checkpoint_hyperparameters_parse_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, data_work: list[str]
) -> None:
    """``--ckpt_path <file>`` parses the checkpoint's hyperparameters back into the config
    (LightningCLI): the plain settings it holds, and those of checkpoints written before
    the typed settings (one-dict forms, partial graph dicts), validate."""
    hparams = dict(_model("-c", TOPK).hparams)
    ckpt = tmp_path / "topk.ckpt"
    torch.save({"hyper_parameters": hparams, "state_dict": {}}, ckpt)
    assert torch.load(ckpt, weights_only=True)["hyper_parameters"] == hparams
    args = ["fit", "-c", SIR, "--trainer.accelerator", "cpu", "--ckpt_path"]
    model = _built_by([*args, str(ckpt)], monkeypatch)
    # The checkpoint's settings, not the config's variant.
    assert model.hparams["graph"] == hparams["graph"] and model.model_name == "topk"
    older = {k: v for k, v in hparams.items() if k not in SETTINGS_KEYS}
    defaults = GraphEncoderSettings().to_dict()
    older["graph"] = {k: v for k, v in hparams["graph"].items() if v != defaults[k]}
    older["head_kwargs"] = hparams["diffusion"]
    ckpt_old = tmp_path / "older.ckpt"
    torch.save({"hyper_parameters": older, "state_dict": {}}, ckpt_old)
    model = _built_by([*args, str(ckpt_old)], monkeypatch)
    assert model.hparams["graph"] == hparams["graph"]
    assert model.hparams["diffusion"] == hparams["diffusion"]
