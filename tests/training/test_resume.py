"""A training run killed with SIGKILL resumes from its last epoch checkpoint
(``--ckpt_path last``), losing at most the epoch in progress."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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
        "--data.init_args.collect",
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
