"""The stages of ``sir_pyg.pipeline``: each does nothing when its output exists, refuses
what it cannot do with an error naming the setting, and ``lightning fit`` runs them in order
before fitting; ``python -m sir_pyg.pipeline`` runs one alone."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from sir_pyg.cli import main as cli_main
from sir_pyg.data.datamodule import DemoDataModule
from sir_pyg.data.scene_graph_config import SceneGraphConfig
from sir_pyg.pipeline import (
    EncoderPretraining,
    build_cache,
    checkpoint_agent_factory,
    evaluate_checkpoint,
    override_scene_graph,
    pretrain_encoders,
    report_rollouts,
    rollout_files,
)
from sir_pyg.pipeline.__main__ import main as pipeline_main

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS))
sys.path.insert(0, str(TESTS / "explain"))
sys.path.insert(0, str(TESTS / "training"))
from conftest import tiny_observation  # noqa: E402
from explain_factory import record_dict  # noqa: E402
from explain_factory import write_jsonl as write_records  # noqa: E402
from test_configs import tiny_args  # noqa: E402

LABELS = ["robot", "gripper", "table", "cube_0", "cube_1", "cube_2", "other"]


@pytest.fixture(autouse=True)
def plain_argv(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "argv", ["lightning"])
    monkeypatch.delenv("SIR_DEBUG", raising=False)


def label_box(**kwargs: Any) -> SceneGraphConfig:
    return SceneGraphConfig(
        modalities=("label", "box"), labels=tuple(LABELS), min_pixels=4, **kwargs
    )


# --- pretrain -----------------------------------------------------------------------------------


def test_pretraining_settings_are_checked_when_built() -> None:
    for key, value in (("max_epochs", 0), ("batch_size", 2.0), ("every", True)):
        with pytest.raises(ValueError, match=rf"pretrain\.{key} must be an int >= 1"):
            EncoderPretraining(**{key: value})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"pretrain\.seed must be an int >= 0"):
        EncoderPretraining(seed=-2)
    with pytest.raises(ValueError, match=r"pretrain\.crop_encoder must be one of .*'vgg'"):
        EncoderPretraining(crop_encoder="vgg")


def test_pretrain_keeps_existing_encoders_and_names_missing_ones(
    tiny_demo_file: Path, tiny_crop_encoder: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_training(*args: object, **kwargs: object) -> Path:
        raise AssertionError("an existing encoder was trained again")

    monkeypatch.setattr("sir_pyg.pipeline.pretrain.ensure_encoder", no_training)
    crop = SceneGraphConfig(modalities=("crop", "box"), crop_encoder=str(tiny_crop_encoder))
    stamp = tiny_crop_encoder.stat().st_mtime_ns
    done = pretrain_encoders(tiny_demo_file, crop, EncoderPretraining())
    assert done == {"crop_encoder": tiny_crop_encoder}
    assert tiny_crop_encoder.stat().st_mtime_ns == stamp
    assert pretrain_encoders(tiny_demo_file, label_box(), None) == {}  # no encoder used

    missing = SceneGraphConfig(modalities=("crop",), crop_encoder=str(tmp_path / "none.pt"))
    with pytest.raises(FileNotFoundError, match=r"data\.scene_graph\.crop_encoder.*set pretrain"):
        pretrain_encoders(tiny_demo_file, missing, None)
    with pytest.raises(FileNotFoundError, match=r"demo file .* does not exist.*collection stage"):
        pretrain_encoders(tmp_path / "none.hdf5", missing, EncoderPretraining())
    assert not (tmp_path / "none.pt").exists()


def test_pretrain_trains_a_missing_image_backbone_once(
    tiny_demo_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``model.image.pretrained`` (``backbone: crop_encoder``): trained as the scene graphs'
    crop encoder is when missing (the real training: ``tests/training/test_configs.py``),
    kept when there, refused by name otherwise."""
    from sir_pyg.encoders import ResNet8, save_encoder
    from sir_pyg.pipeline.pretrain import IMAGE_BACKBONE_DIM

    calls: list[tuple[Any, ...]] = []

    def train(*args: Any) -> Path:
        calls.append(args)
        return save_encoder(ResNet8(embedding_dim=args[3], widths=(4, 4, 4)), args[1])

    monkeypatch.setattr("sir_pyg.pipeline.pretrain.ensure_encoder", train)
    target = tmp_path / "encoders" / "own.pt"
    with pytest.raises(
        FileNotFoundError,
        match=r"'.*own\.pt' \(model\.image\.pretrained\) does not exist.*pipeline",
    ):
        pretrain_encoders(tiny_demo_file, label_box(), None, image_backbone=target)
    resnet18 = EncoderPretraining(crop_encoder="resnet18")
    with pytest.raises(ValueError, match=r"pretrain\.crop_encoder must be 'resnet8' .*'resnet18'"):
        pretrain_encoders(tiny_demo_file, label_box(), resnet18, image_backbone=target)
    with pytest.raises(FileNotFoundError, match=r"demo file .* image policy's crop encoder"):
        pretrain_encoders(tmp_path / "none.hdf5", label_box(), EncoderPretraining(), None, target)
    assert not target.exists() and calls == []

    tiny = EncoderPretraining(max_epochs=1, batch_size=16)
    graphs = label_box(cameras=("agentview_left",))
    done = pretrain_encoders(tiny_demo_file, graphs, tiny, image_backbone=target)
    assert done == {"image_backbone": target} and target.is_file()
    # A crop encoder like the scene graphs': the paper's 37-d ResNet8, the same settings.
    assert calls == [
        ("crops", target, tiny_demo_file, IMAGE_BACKBONE_DIM, tiny, ["agentview_left"])
    ]
    assert IMAGE_BACKBONE_DIM == 37
    assert pretrain_encoders(tiny_demo_file, graphs, tiny, image_backbone=target) == done
    assert len(calls) == 1  # kept as it is


def test_pretrain_trains_a_missing_segmenter_and_the_graphs_come_from_it(
    tiny_demo_file: Path, tmp_path: Path
) -> None:
    from sir_pyg.data.transforms.predicted_instances import PredictedInstances
    from sir_pyg.pretrain.segmenter import SegmenterTraining

    target = tmp_path / "segmenter.pt"
    predicted = label_box(segmenter=str(target), min_confidence=0.0)
    with pytest.raises(FileNotFoundError, match=r"data\.scene_graph\.segmenter.*segmenter:"):
        pretrain_encoders(tiny_demo_file, predicted, None, None)
    tiny = SegmenterTraining(every=7, epochs=1, batch_size=4, val_fraction=0.0)
    done = pretrain_encoders(tiny_demo_file, predicted, None, tiny)
    assert done == {"segmenter": target} and target.is_file()
    stamp = target.stat().st_mtime_ns
    assert pretrain_encoders(tiny_demo_file, predicted, None, tiny) == done  # kept as it is
    assert target.stat().st_mtime_ns == stamp

    chain = predicted.build_transform()
    assert isinstance(chain.transforms[0], PredictedInstances)
    assert predicted.digest() != label_box().digest()
    # Without a segmenter the settings are left out of the key: older caches stay valid.
    assert label_box(min_confidence=0.9).digest() == label_box().digest()
    with pytest.raises(ValueError, match=r"scene_graph\.min_confidence must be a number"):
        label_box(min_confidence=1.5)


# --- cache --------------------------------------------------------------------------------------


def test_cache_is_built_once_and_held_by_the_data_module(
    tiny_demo_file: Path, tmp_path: Path
) -> None:
    def module() -> DemoDataModule:
        return DemoDataModule(
            str(tiny_demo_file),
            scene_graph=label_box(),
            text_encoder="hashing",
            cache_dir=str(tmp_path / "cache"),
            progress=False,
        )

    first = module()
    path = build_cache(first)
    assert path.is_file() and path.parent == tmp_path / "cache"
    assert first.dataset is not None and len(first.dataset) > 0
    held = first.dataset
    first.setup("fit")  # what Lightning calls next: the dataset is not read again
    assert first.dataset is held
    stamp = path.stat().st_mtime_ns
    second = module()
    assert build_cache(second) == path and path.stat().st_mtime_ns == stamp
    assert len(second.dataset or []) == len(held)
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no temporary left


def test_cache_of_a_missing_file_names_the_collection_stage(tmp_path: Path) -> None:
    dm = DemoDataModule(str(tmp_path / "none.hdf5"), text_encoder="hashing")
    with pytest.raises(FileNotFoundError, match=r"none\.hdf5.*pipeline collect"):
        build_cache(dm)


# --- report -------------------------------------------------------------------------------------


def test_report_of_a_folder_and_its_errors(tmp_path: Path) -> None:
    runs = tmp_path / "rollouts"
    runs.mkdir()
    write_records(runs / "epoch_0001.jsonl", [record_dict()])
    (runs / "notes.txt").write_text("not a rollout file")
    assert rollout_files(runs) == [runs / "epoch_0001.jsonl"]
    html = report_rollouts(runs, tmp_path / "report", title="t")
    assert html == tmp_path / "report" / "report.html" and "lift_red_cube" in html.read_text()
    again = report_rollouts(runs / "epoch_0001.jsonl", tmp_path / "report", title="t")
    assert again == html  # rebuilt in place
    with pytest.raises(FileNotFoundError, match=r"rollouts .*missing.*no such file"):
        report_rollouts(tmp_path / "missing", tmp_path / "r2")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=r"no \*\.jsonl file"):
        report_rollouts(empty, tmp_path / "r3")


# --- the CLI runs the stages in order -----------------------------------------------------------


def test_fit_runs_pretrain_and_cache_before_fitting_then_reports(
    tiny_demo_file: Path,
    tiny_crop_encoder: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import sir_pyg.pipeline as pipeline

    order: list[str] = []
    for name in ("collect_demos", "pretrain_encoders", "build_cache"):
        real = getattr(pipeline, name)

        def recorded(*args: Any, _name: str = name, _real: Any = real, **kwargs: Any) -> Any:
            order.append(_name)
            return _real(*args, **kwargs)

        monkeypatch.setattr(pipeline, name, recorded)
    from lightning.pytorch import Trainer

    real_fit = Trainer.fit

    def fit(self: Trainer, *args: Any, **kwargs: Any) -> Any:
        order.append("fit")
        return real_fit(self, *args, **kwargs)

    monkeypatch.setattr(Trainer, "fit", fit)
    cli = cli_main(tiny_args(tiny_demo_file, tiny_crop_encoder, tmp_path))
    assert order == ["pretrain_encoders", "build_cache", "fit"]  # `--collect null`
    assert cli.trainer.state.finished
    # The rollout callback did not run in fast_dev_run: there is nothing to report.
    assert not (tmp_path / "report").exists()

    ckpt = tmp_path / "model.ckpt"
    cli.trainer.save_checkpoint(ckpt)
    factory = checkpoint_agent_factory(ckpt)
    agent = factory()
    agent.reset()
    chunk, views = agent.plan(tiny_observation(3, 2))
    assert chunk.shape == (10, 7) and set(views) == set(cli.datamodule.views)

    calls: list[dict[str, Any]] = []

    def fake_run(agent_factory: Any, tasks: list[str], episodes: int, **kwargs: Any) -> str:
        calls.append({"factory": agent_factory, "tasks": tasks, "episodes": episodes, **kwargs})
        return "results"

    monkeypatch.setattr("sir_pyg.pipeline.evaluate.run", fake_run)
    out = tmp_path / "eval.jsonl"
    results = evaluate_checkpoint(ckpt, out, tasks=["lift_red_cube"], episodes=2, workers=2)
    assert results == "results"
    (call,) = calls
    assert call["tasks"] == ["lift_red_cube"] and call["episodes"] == 2
    assert call["workers"] == 2 and call["out"] == out and call["model"] == "sir"
    assert call["cameras"] == list(cli.datamodule.scene_graph.cameras)
    assert call["horizons"] is None  # the environments' defaults
    evaluate_checkpoint(ckpt, out, tasks=["lift_red_cube"], horizons={"lift": 120})
    assert calls[-1]["horizons"] == {"lift": 120}

    # Scene-graph settings that only change how nodes are found can be replaced for one
    # evaluation (a policy trained on ground-truth graphs run on predicted ones) ...
    evaluate_checkpoint(ckpt, out, tasks=["lift_red_cube"], scene_graph={"min_confidence": 0.7})
    # ... the factory handed to the runner carries them, the rest unchanged
    settings = factory.hparams["scene_graph"]
    assert settings["min_confidence"] == 0.5
    assert calls[-1]["factory"].hparams["scene_graph"] == {**settings, "min_confidence": 0.7}
    assert calls[-1]["factory"]().config.min_confidence == 0.7
    assert override_scene_graph(settings, {}) == settings
    # the frozen encoders' arithmetic (a bfloat16-trained policy read in float32)
    evaluate_checkpoint(ckpt, out, scene_graph={"encoder_precision": "float32"})
    assert calls[-1]["factory"].hparams["scene_graph"]["encoder_precision"] == "float32"
    assert calls[-1]["factory"]().config.encoder_precision == "float32"
    # ... but not the settings the policy's inputs depend on, nor invalid values
    with pytest.raises(ValueError, match=r"overrides \['views'\] cannot change at evaluation"):
        evaluate_checkpoint(ckpt, out, scene_graph={"views": "fusion"})
    with pytest.raises(ValueError, match="min_confidence must be a number in"):
        evaluate_checkpoint(ckpt, out, scene_graph={"min_confidence": 2.0})
    with pytest.raises(ValueError, match="encoder_precision must be one of"):
        evaluate_checkpoint(ckpt, out, scene_graph={"encoder_precision": "float8"})


def test_evaluate_refuses_what_is_not_a_policy_checkpoint(tmp_path: Path) -> None:
    other = tmp_path / "other.ckpt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(ValueError, match=r"other\.ckpt: not a PolicyModule checkpoint"):
        checkpoint_agent_factory(other)
    with pytest.raises(FileNotFoundError):
        checkpoint_agent_factory(tmp_path / "none.ckpt")


# --- python -m sir_pyg.pipeline -----------------------------------------------------------------


def test_subcommands_run_one_stage(
    tiny_demo_file: Path,
    tiny_crop_encoder: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    args = tiny_args(tiny_demo_file, tiny_crop_encoder, tmp_path)[1:]  # without "fit"
    args = [a for a in args if a not in ("--trainer.fast_dev_run", "true")]
    assert pipeline_main(["cache", *args]) == 0
    assert len(list((tmp_path / "cache").glob("*.pt"))) == 1
    assert not (tmp_path / "checkpoints").exists()  # the stage did not train

    runs = tmp_path / "rollouts"
    runs.mkdir()
    write_records(runs / "a.jsonl", [record_dict()])
    assert pipeline_main(["report", str(runs), "--out", str(tmp_path / "rep")]) == 0
    assert (tmp_path / "rep" / "report.html").is_file()

    capsys.readouterr()
    assert pipeline_main(["bogus"]) == 2
    assert "unknown stage 'bogus'" in capsys.readouterr().err
    assert pipeline_main(["report", str(tmp_path / "none"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("python -m sir_pyg.pipeline report: error: ")
    code = pipeline_main(["evaluate", "--checkpoint", str(tmp_path / "no.ckpt"), "--out", "x"])
    assert code == 2 and "no.ckpt" in capsys.readouterr().err


def test_evaluate_stage_passes_scene_graph_settings(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    calls: list[dict[str, Any]] = []

    def fake(checkpoint: str, out: str, **kwargs: Any) -> str:
        calls.append(kwargs)
        return "results"

    monkeypatch.setattr("sir_pyg.pipeline.evaluate.evaluate_checkpoint", fake)
    base = ["evaluate", "--checkpoint", "c.ckpt", "--out", "o.jsonl"]
    assert pipeline_main(base) == 0
    assert calls[-1]["scene_graph"] is None  # the checkpoint's own settings
    args = ["--scene-graph", "segmenter=seg.pt", "min_confidence=0.7", "encoder_precision=float32"]
    assert pipeline_main([*base, *args]) == 0
    assert calls[-1]["scene_graph"] == {
        "segmenter": "seg.pt",
        "min_confidence": 0.7,
        "encoder_precision": "float32",
    }
    with pytest.raises(SystemExit) as exit_info:
        pipeline_main([*base, "--scene-graph", "segmenter"])
    assert exit_info.value.code == 2
    assert "expected KEY=VALUE, got 'segmenter'" in capsys.readouterr().err


def test_module_entry_point(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "sir_pyg.pipeline", "--help"], capture_output=True, text=True
    )
    assert done.returncode == 0
    for stage in ("collect", "pretrain", "cache", "train", "evaluate", "report"):
        assert stage in done.stdout
    assert done.stdout.startswith("usage: python -m sir_pyg.pipeline {collect,")
