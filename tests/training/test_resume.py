"""A training run killed with SIGKILL resumes from its last epoch checkpoint
(``--ckpt_path last``), losing at most the epoch in progress."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


def cli_args(demo: Path, root: Path, epochs: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "sir_pyg",
        "fit",
        "-c",
        str(ROOT / "conf" / "sir.yaml"),
        "-c",
        str(ROOT / "conf" / "modalities" / "label_box.yaml"),
        "--ckpt_path",
        "last",
        "--trainer.max_epochs",
        str(epochs),
        "--trainer.default_root_dir",
        str(root),
        "--trainer.enable_progress_bar",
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
        "2",
        "--data.init_args.progress",
        "false",
        "--data.init_args.text_encoder",
        "hashing",
        "--data.init_args.scene_graph.labels",
        "[robot, gripper, table, cube_0, cube_1, cube_2, other]",
        "--data.init_args.scene_graph.min_pixels",
        "4",
    ]


@pytest.mark.slow
def test_kill_9_then_resume(tiny_demo_file: Path, tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cli_args(tiny_demo_file, tmp_path, 200), env=env)
    last = tmp_path / "checkpoints" / "last.ckpt"
    deadline = time.time() + 300
    try:
        while time.time() < deadline and proc.poll() is None:
            if last.is_file():
                epoch = torch.load(last, weights_only=False)["epoch"]
                if epoch >= 1:
                    break
            time.sleep(0.5)
        assert proc.poll() is None, "the run ended before it could be killed"
        time.sleep(0.5)  # let it get into the next epoch
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    killed_at = torch.load(last, weights_only=False)
    done = int(killed_at["epoch"])
    assert done >= 1
    # Resume and finish two more epochs than the checkpoint holds.
    target = done + 2
    subprocess.run(cli_args(tiny_demo_file, tmp_path, target), env=env, check=True, timeout=300)
    final = torch.load(last, weights_only=False)
    assert final["epoch"] == target - 1
    assert final["global_step"] > killed_at["global_step"]


class _PlateauModule(pl.LightningModule):
    """A tiny module whose validation loss gets worse every epoch (best: epoch 0)."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(2, 1)

    def training_step(self, batch: list[torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self.lin(batch[0]).pow(2).mean()

    def validation_step(self, batch: list[torch.Tensor], batch_idx: int) -> None:
        self.log("val/loss", float(self.current_epoch), batch_size=len(batch[0]))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _config_checkpoints(dirpath: Path) -> list[pl.Callback]:
    """The ModelCheckpoint callbacks of conf/sir.yaml, writing to ``dirpath``."""
    import importlib

    import yaml

    cfg = yaml.safe_load((ROOT / "conf" / "sir.yaml").read_text())
    callbacks = []
    for cb in cfg["trainer"]["callbacks"]:
        module, name = cb["class_path"].rsplit(".", 1)
        if name == "ModelCheckpoint":
            args = {**cb["init_args"], "dirpath": str(dirpath)}
            callbacks.append(getattr(importlib.import_module(module), name)(**args))
    return callbacks


def _fit(root: Path, epochs: int, ckpt_path: str | None = None) -> None:
    from torch.utils.data import DataLoader, TensorDataset

    torch.manual_seed(0)
    data = DataLoader(TensorDataset(torch.randn(8, 2)), batch_size=4)
    trainer = pl.Trainer(
        max_epochs=epochs,
        callbacks=_config_checkpoints(root / "checkpoints"),
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
    )
    trainer.fit(_PlateauModule(), data, data, ckpt_path=ckpt_path)


def test_main_config_writes_last_checkpoint_every_epoch_without_improvement(
    tmp_path: Path,
) -> None:
    """The checkpoint callbacks of conf/sir.yaml keep last.ckpt at the latest epoch even
    when validation never improves after epoch 0 (so a kill loses at most one epoch), and
    ``ckpt_path="last"`` resumes from it."""
    _fit(tmp_path, 4)
    ckpts = tmp_path / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["epoch000-val0.0000.ckpt", "last.ckpt"]
    last = torch.load(ckpts / "last.ckpt", weights_only=False)
    assert last["epoch"] == 3 and last["global_step"] == 8
    _fit(tmp_path, 6, ckpt_path="last")  # resumes at epoch 4, not at the best's epoch 0
    assert sorted(p.name for p in ckpts.iterdir()) == ["epoch000-val0.0000.ckpt", "last.ckpt"]
    resumed = torch.load(ckpts / "last.ckpt", weights_only=False)
    assert resumed["epoch"] == 5 and resumed["global_step"] == 12
