"""Every training config parses (``--print_config``) and trains one batch (``fast_dev_run``)
on a tiny generated demo file, stacked on ``conf/sir.yaml`` as documented."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
import yaml

from sir_pyg.cli import _model_class, main
from sir_pyg.training import PolicyModule

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from conftest import tiny_observation

ROOT = Path(__file__).resolve().parents[2]
CONF = ROOT / "conf"
EXPERIMENTS = sorted(
    str(p.relative_to(CONF)) for p in CONF.glob("*/*.yaml") if p.parent.name != "pretrain"
)


@pytest.fixture(autouse=True)
def plain_argv(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "argv", ["lightning"])


def tiny_args(demo: Path, crop: Path, root: Path, *configs: str) -> list[str]:
    args = ["fit", "-c", str(CONF / "sir.yaml")]
    for cfg in configs:
        args += ["-c", str(CONF / cfg)]
    pts = root / "pointnet.pt"
    return [
        *args,
        "--trainer.fast_dev_run",
        "true",
        "--trainer.default_root_dir",
        str(root),
        "--trainer.enable_progress_bar",
        "false",
        "--trainer.enable_model_summary",
        "false",
        "--trainer.accelerator",
        "cpu",
        "--data.init_args.data_path",
        str(demo),
        "--collect",
        "null",
        "--data.init_args.cache_dir",
        str(root / "cache"),
        "--data.init_args.batch_size",
        "4",
        "--data.init_args.progress",
        "false",
        "--data.init_args.text_encoder",
        "hashing",
        "--pretrain.max_epochs",
        "1",
        "--pretrain.batch_size",
        "16",
        "--data.init_args.scene_graph.crop_encoder",
        str(crop),
        "--data.init_args.scene_graph.point_encoder",
        str(pts),
    ]


def test_every_experiment_config_is_listed() -> None:
    assert {"variants/sir.yaml", "variants/fc_graph.yaml", "baselines/image.yaml"} <= set(
        EXPERIMENTS
    )
    # variants, baselines, modalities, views, heads, the suite's base, predicted graphs
    assert len(EXPERIMENTS) == 7 + 5 + 6 + 2 + 1 + 1 + 1


@pytest.mark.parametrize("config", ["sir.yaml", *EXPERIMENTS])
def test_print_config(config: str, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["fit", "-c", str(CONF / "sir.yaml")]
    if config != "sir.yaml":
        args += ["-c", str(CONF / config)]
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--print_config"])
    assert exit_info.value.code in (0, None)
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["model"]["class_path"] == "sir_pyg.training.PolicyModule"
    own = yaml.safe_load((CONF / config).read_text())
    # What the experiment file sets is what the stacked config holds.
    for section in ("model", "data"):
        for key, value in (own.get(section, {}).get("init_args") or {}).items():
            if not isinstance(value, dict):
                assert printed[section]["init_args"][key] == value, (config, key)
    if "default_root_dir" in own.get("trainer", {}):  # the suite's base leaves it to cells
        assert printed["trainer"]["default_root_dir"] == own["trainer"]["default_root_dir"]


@pytest.mark.parametrize("config", ["sir.yaml", *EXPERIMENTS])
def test_fast_dev_run(
    config: str, tiny_demo_file: Path, tiny_crop_encoder: Path, tmp_path: Path
) -> None:
    extra = [] if config == "sir.yaml" else [config]
    args = tiny_args(tiny_demo_file, tiny_crop_encoder, tmp_path, *extra)
    if config == "graphs/predicted.yaml":  # a segmenter trained for the test, in tmp_path
        args += ["--data.init_args.scene_graph.segmenter", str(tmp_path / "segmenter.pt"),
                 "--data.init_args.scene_graph.min_confidence", "0.0",
                 "--segmenter.epochs", "2", "--segmenter.every", "3",
                 "--segmenter.batch_size", "4", "--segmenter.val_fraction", "0.0"]  # fmt: skip
    own = tmp_path / "own_crop_resnet8.pt"
    if config == "baselines/image_own.yaml":  # its crop encoder, pre-trained by the CLI here
        args += ["--model.init_args.image.pretrained", str(own)]
    cli = main(args)
    module = cli.model
    assert isinstance(module, PolicyModule)
    assert cli.trainer.state.finished
    # Dimensions came from the data module (link_arguments), not from the config.
    dm = cli.datamodule
    assert module.hparams["goal_dim"] == dm.goal_dim == 64
    assert module.hparams["action_dim"] == dm.action_dim == 7
    assert module.hparams["proprio_dim"] == dm.proprio_dim == (9 if dm.proprio else 0)
    assert module.hparams["node_dim"] == dm.node_dim
    assert module.policy.normalizer.fitted
    assert "train/loss" in cli.trainer.callback_metrics
    if config == "baselines/image_own.yaml":
        assert own.is_file() and module.model_name == "image_own"
    if config in ("sir.yaml", "baselines/image_own.yaml"):
        # The hyperparameters LightningCLI saved rebuild the agent (rollout workers do this;
        # the own pre-trained row reads its crop encoder again, then the trained weights).
        agent = module.agent_factory()()
        agent.reset()
        chunk, views = agent.plan(tiny_observation(3, 2))
        assert chunk.shape == (10, 7)
        assert set(views) == (set(dm.views) if config == "sir.yaml" else set())  # sub-graphs


def test_model_class_is_read_from_stacked_configs(tmp_path: Path) -> None:
    other = tmp_path / "x.yaml"
    other.write_text("model:\n  class_path: my.Module\n")
    assert _model_class(["fit", "-c", str(CONF / "sir.yaml")]).endswith("PolicyModule")
    assert _model_class(["fit", "-c", str(CONF / "sir.yaml"), "-c", str(other)]) == "my.Module"
    assert _model_class(["fit", "--model", "a.B"]) == "a.B"
    assert _model_class(["fit"]) is None


def test_ema_weight_averaging_as_documented(
    tiny_demo_file: Path, tiny_crop_encoder: Path, tmp_path: Path
) -> None:
    """The EMA line of ``conf/sir.yaml``'s header works: the trained module ends with the
    averaged weights, which differ from a plain run's with the same seed."""
    from lightning.pytorch.callbacks import EMAWeightAveraging

    header = (CONF / "sir.yaml").read_text()
    ema = "--trainer.callbacks+=lightning.pytorch.callbacks.EMAWeightAveraging"
    assert ema in header and "--trainer.callbacks.decay=0.999" in header
    runs = {}
    for name, extra in (("plain", []), ("ema", [ema, "--trainer.callbacks.decay=0.5"])):
        args = tiny_args(tiny_demo_file, tiny_crop_encoder, tmp_path / name)
        args[args.index("--trainer.fast_dev_run") + 1] = "3"  # 3 steps: an average of 3
        cli = main([*args, *extra])
        assert cli.trainer.state.finished
        runs[name] = cli
    callbacks = [cb for cb in runs["ema"].trainer.callbacks if isinstance(cb, EMAWeightAveraging)]
    assert len(callbacks) == 1
    parsed = [
        cb["init_args"]
        for cb in runs["ema"].config["fit"]["trainer"]["callbacks"]
        if cb["class_path"].endswith("EMAWeightAveraging")
    ]
    assert parsed[0]["decay"] == 0.5
    plain = runs["plain"].model.policy.state_dict()
    averaged = runs["ema"].model.policy.state_dict()
    average = callbacks[0]._average_model.module.policy.state_dict()
    assert plain.keys() == averaged.keys()
    for key in averaged:  # the module holds the average (weights, and buffers: use_buffers)
        assert torch.equal(averaged[key], average[key]), key
    assert any(
        not torch.equal(plain[k], averaged[k]) for k in plain if plain[k].is_floating_point()
    )
