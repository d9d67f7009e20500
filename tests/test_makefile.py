"""The Makefile's set-up refuses a disk too small for a new virtual environment."""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_new_venv_needs_free_disk_space(tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    proc = subprocess.run(
        ["make", "-C", str(ROOT), f"VENV={venv}", "VENV_MIN_FREE_GB=1000000000", "venv"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0
    assert f"GB free under {tmp_path}" in proc.stderr
    assert f"the virtual environment {venv} needs about 1000000000 GB" in proc.stderr
    assert not venv.exists()  # refused before anything was created
