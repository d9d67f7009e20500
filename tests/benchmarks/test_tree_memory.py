"""tree_memory.py sums the memory of a command's whole process tree, children included,
and passes the command's exit status through."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "tree_memory.py"

# A parent holding 200 MiB starts a child holding 150 MiB; both live for a second.
CHILD = "b = bytearray(150 * 2**20); import time; time.sleep(1.0)"
PARENT = (
    "import subprocess, sys, time\n"
    "a = bytearray(200 * 2**20)\n"
    f"p = subprocess.Popen([sys.executable, '-c', {CHILD!r}])\n"
    "time.sleep(1.0); p.wait(); sys.exit(3)\n"
)


def test_peak_covers_parent_and_child(tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--interval",
            "0.1",
            "--out",
            str(out),
            "--",
            sys.executable,
            "-c",
            PARENT,
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 3, proc.stderr
    result = json.loads(out.read_text())
    assert result["exit_code"] == 3 and result["peak_processes"] >= 2
    # 350 MiB of touched pages in two processes: more than either one alone
    assert 0.33 <= result["peak_tree_rss_gib"] <= 1.0, result
    assert 0.33 <= result["peak_tree_pss_gib"] <= result["peak_tree_rss_gib"], result


def test_usage_without_a_command() -> None:
    proc = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True)
    assert proc.returncode == 2 and "usage:" in proc.stderr
