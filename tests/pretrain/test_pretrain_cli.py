"""Encoder pre-training through the CLI: the configs parse, a tiny fit lowers the loss and
writes an encoder checkpoint that the feature transforms load."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sir_pyg.cli import main
from sir_pyg.data.hdf5 import DemoReader, DemoWriter
from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms import AddCropFeatures, AddPointFeatures, ExtractInstances
from sir_pyg.encoders import (
    PointNetEncoder,
    ResNet8,
    ResNet18Encoder,
    load_encoder,
    read_checkpoint,
)
from sir_pyg.pretrain import CropPretrainModule, PointPretrainModule

EPOCHS = 5
ROOT = Path(__file__).resolve().parents[2]
CONFIGS = {
    "crop_resnet8.yaml": ("CropPretrainModule", "crops"),
    "crop_resnet18.yaml": ("CropPretrainModule", "crops"),
    "pointnet.yaml": ("PointPretrainModule", "points"),
}


@pytest.fixture(autouse=True)
def plain_argv(monkeypatch: pytest.MonkeyPatch) -> None:
    """LightningCLI warns when pytest's own arguments are in sys.argv."""
    monkeypatch.setattr(sys, "argv", ["sir_pyg"])


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("demos") / "demos.hdf5"
    with DemoWriter(path) as writer:
        for demo in range(3):
            obs = [
                synthetic_observation(seed=100 * demo + t, num_objects=3, size=48)
                for t in range(21)
            ]
            writer.append_demo(obs, np.zeros((21, 4), np.float32))
    return path


def fit_args(name: str, demo_file: Path, out: Path, *extra: str) -> list[str]:
    return [
        "fit",
        "-c",
        str(ROOT / "conf" / "pretrain" / name),
        "--data.init_args.data_path",
        str(demo_file),
        "--data.init_args.batch_size",
        "4",
        "--data.init_args.val_fraction",
        "0.34",
        "--data.init_args.progress",
        "false",
        "--trainer.max_epochs",
        str(EPOCHS),
        "--trainer.default_root_dir",
        str(out),
        "--trainer.log_every_n_steps",
        "1",
        "--trainer.enable_checkpointing",
        "false",
        "--trainer.enable_progress_bar",
        "false",
        "--trainer.enable_model_summary",
        "false",
        "--model.init_args.export_path",
        str(out / "enc.pt"),
        *extra,
    ]


def scalars(root: Path, tag: str) -> list[float]:
    (events,) = root.rglob("events.out.tfevents.*")
    acc = EventAccumulator(str(events), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return [e.value for e in acc.Scalars(tag)]


def assert_loss_decreases(root: Path) -> None:
    """The mean training loss of the last epoch is clearly below that of the first, and the
    validation loss of the last epoch below that of the first."""
    losses = scalars(root, "train/loss")  # one value per step
    per_epoch = len(losses) // EPOCHS
    assert per_epoch >= 2 and len(losses) == per_epoch * EPOCHS
    first, last = np.mean(losses[:per_epoch]), np.mean(losses[-per_epoch:])
    assert last < 0.9 * first, losses
    val = scalars(root, "val/loss")  # one value per epoch
    assert len(val) == EPOCHS and val[-1] < val[0], val


def image_tags(root: Path) -> list[str]:
    (events,) = root.rglob("events.out.tfevents.*")
    acc = EventAccumulator(str(events), size_guidance={"images": 0})
    acc.Reload()
    return acc.Tags()["images"]


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_configs_parse(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["fit", "-c", str(ROOT / "conf" / "pretrain" / name), "--print_config"])
    assert exit_.value.code in (0, None)
    config = yaml.safe_load(capsys.readouterr().out)
    module, kind = CONFIGS[name]
    assert config["model"]["class_path"] == f"sir_pyg.pretrain.{module}"
    assert config["data"]["class_path"] == "sir_pyg.pretrain.ObjectDataModule"
    data = config["data"]["init_args"]
    assert data["data_path"] == "data/demos.hdf5" and data["kind"] == kind and data["every"] == 10
    assert config["trainer"]["accelerator"] == "cpu"
    assert config["trainer"]["default_root_dir"] == f"runs/pretrain/{Path(name).stem}"
    dim = config["model"]["init_args"]["embedding_dim"]
    assert dim == {"crop_resnet8.yaml": 37, "crop_resnet18.yaml": 256, "pointnet.yaml": 64}[name]
    text = (ROOT / "conf" / "pretrain" / name).read_text()
    assert "--data.init_args.data_path" in text.split("seed_everything")[0]


def test_crop_fit_exports_a_loadable_encoder(demo_file: Path, tmp_path: Path) -> None:
    cli = main(
        fit_args(
            "crop_resnet8.yaml",
            demo_file,
            tmp_path,
            "--model.init_args.encoder_widths",
            "[8, 16, 32]",
            "--model.init_args.decoder_widths",
            "[32, 16, 8]",
            "--model.init_args.log_images",
            "4",
        )
    )
    model = cli.model
    assert isinstance(model, CropPretrainModule)
    path = tmp_path / "enc.pt"
    assert model.exported_path == path and path.is_file()
    assert_loss_decreases(tmp_path)
    assert image_tags(tmp_path) == ["val/reconstruction"]

    encoder = load_encoder(path, expected_class="ResNet8")
    assert isinstance(encoder, ResNet8) and not encoder.training
    assert encoder.embedding_dim == 37 and encoder.widths == (8, 16, 32)
    meta = read_checkpoint(path)["meta"]
    assert meta["pretrained_by"] == "CropPretrainModule" and meta["epochs"] == EPOCHS
    assert meta["data"]["every"] == 10 and meta["data"]["num_samples"] > 0
    assert meta["train_loss"] is not None and meta["val_loss"] is not None
    # The trained weights are in the file.
    state = model.autoencoder.encoder.state_dict()
    for key, value in encoder.state_dict().items():
        torch.testing.assert_close(value, state[key].cpu())

    with DemoReader(demo_file) as reader:
        views = ExtractInstances()(reader.observation("demo_0", 0))
    out = AddCropFeatures(str(path))(views)
    for cam, view in out.items():
        assert view.x_crop.shape == (views[cam].num_nodes, 37)
        assert bool(torch.isfinite(view.x_crop).all())


def test_point_fit_exports_a_loadable_encoder(demo_file: Path, tmp_path: Path) -> None:
    cli = main(
        fit_args(
            "pointnet.yaml",
            demo_file,
            tmp_path,
            "--data.init_args.num_points",
            "64",
            "--model.init_args.num_points",
            "64",
        )
    )
    assert isinstance(cli.model, PointPretrainModule)
    path = tmp_path / "enc.pt"
    assert_loss_decreases(tmp_path)
    encoder = load_encoder(path, expected_class=PointNetEncoder)
    assert isinstance(encoder, PointNetEncoder) and encoder.embedding_dim == 64
    assert read_checkpoint(path)["meta"]["data"]["num_points"] == 64

    with DemoReader(demo_file) as reader:
        views = ExtractInstances()(reader.observation("demo_1", 10))
    out = AddPointFeatures(str(path), num_points=64)(views)
    for cam, view in out.items():
        assert view.x_points.shape == (views[cam].num_nodes, 64)


def test_default_export_path_is_in_the_log_dir(demo_file: Path, tmp_path: Path) -> None:
    args = fit_args(
        "pointnet.yaml",
        demo_file,
        tmp_path,
        "--trainer.max_epochs",
        "1",
        "--trainer.logger",
        "false",
        "--model.init_args.encoder_hidden",
        "[16, 32]",
    )
    i = args.index("--model.init_args.export_path")
    del args[i : i + 2]
    cli = main(args)
    assert cli.model.exported_path == tmp_path / "encoder.pt"
    assert isinstance(load_encoder(tmp_path / "encoder.pt"), PointNetEncoder)


def test_fit_refuses_mismatched_data_and_missing_files(demo_file: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"crop_size \(64\) differs from the model's \(32\)"):
        main(
            fit_args("crop_resnet8.yaml", demo_file, tmp_path, "--model.init_args.crop_size", "32")
        )
    with pytest.raises(ValueError, match="needs crops, the data module gives 'points'"):
        main(fit_args("crop_resnet8.yaml", demo_file, tmp_path, "--data.init_args.kind", "points"))
    with pytest.raises(FileNotFoundError, match=r"missing\.hdf5' does not exist.*--data\.init"):
        main(fit_args("pointnet.yaml", tmp_path / "missing.hdf5", tmp_path / "run"))
    assert not (tmp_path / "enc.pt").exists() and not (tmp_path / "run").exists()


def test_resnet18_module_trains_a_step_and_exports(tmp_path: Path) -> None:
    torch.manual_seed(0)
    module = CropPretrainModule(encoder="resnet18", embedding_dim=256, crop_size=32)
    assert isinstance(module.encoder, ResNet18Encoder)
    crops = torch.rand(4, 3, 32, 32)
    masks = (torch.rand(4, 1, 32, 32) > 0.5).float()
    loss, size = module.batch_loss((crops, masks))
    assert size == 4 and loss.ndim == 0 and bool(torch.isfinite(loss))
    loss.backward()
    assert module.encoder.backbone.fc.weight.grad is not None
    assert module(crops).shape == (4, 256)
    with pytest.raises(ValueError, match="`encoder` must be one of"):
        CropPretrainModule(encoder="vgg")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="resnet8' only"):
        CropPretrainModule(encoder="resnet18", encoder_widths=[8, 16])
