"""The scene-graph benchmark runs end to end on a tiny setting and writes its rates."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_scene_graphs.py"


def run(tmp_path: Path, *extra: str) -> tuple[dict, str]:  # type: ignore[type-arg]
    out = tmp_path / "scene_graphs.json"
    args = ["--seconds", "0.05", "--frames", "2", "--batch", "3", "--out", str(out), *extra]
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(out.read_text()), proc.stdout


def test_tiny_run_writes_one_at_a_time_and_batched_rates(tmp_path: Path) -> None:
    payload, stdout = run(tmp_path, "--processes", "0")
    assert payload["meta"]["batch"] == 3
    rows = payload["results"]
    assert set(rows) == {
        "label+box, split",
        "label+box, fusion",
        "crop+box, split",
        "crop+box, fusion",
        "crop+box, split, no stem pool",
        "label+points, split",
    }
    for name, row in rows.items():
        assert row["frames"] >= 1 and row["frames_per_s"] > 0, name
        assert row["batched_frames"] % 3 == 0 and row["batched_frames"] >= 3, name
        assert row["batched_frames_per_s"] > 0, name
        assert row["processes_frames_per_s"] is None, name  # --processes 0: not measured
        ceiling = row["encoder_alone_frames_per_s"]
        if name.startswith("label+box"):
            assert ceiling is None, name  # no encoder
        else:  # the encoder alone is at least as fast as the transform with it
            assert ceiling > 0.5 * row["batched_frames_per_s"], name
        best = max(row["frames_per_s"], row["batched_frames_per_s"])
        assert row["fraction_of_target"] == best / row["target_frames_per_s"], name
    assert rows["label+box, split"]["target_frames_per_s"] == 2000
    assert rows["crop+box, split, no stem pool"]["target_frames_per_s"] == 500
    assert "| label+box, split |" in stdout and "3 per call" in stdout
    assert "× target" in stdout and "| encoder alone |" in stdout
    assert payload["meta"]["cpu_count"] == os.cpu_count()  # which machine made the numbers
    assert isinstance(payload["meta"].get("cpu_flags", []), list)


def test_rate_in_spawned_processes_counts_into_the_fraction(tmp_path: Path) -> None:
    payload, stdout = run(tmp_path, "--processes", "2", "--cases", "label+box, fusion")
    assert payload["meta"]["processes"] == 2
    ((name, row),) = payload["results"].items()
    assert name == "label+box, fusion" and row["processes_frames_per_s"] > 0
    best = max(row["frames_per_s"], row["batched_frames_per_s"], row["processes_frames_per_s"])
    assert row["fraction_of_target"] == best / 2000
    assert "in 2 processes" in stdout and "| 3 per call in 2 processes |" in stdout


def test_machine_info_reads_the_first_processor(tmp_path: Path) -> None:
    sys.path.insert(0, str(SCRIPT.parent))
    try:
        from _machine import machine_info
    finally:
        sys.path.remove(str(SCRIPT.parent))
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(
        "processor\t: 0\ncpu family\t: 23\nmodel\t\t: 1\nmodel name\t: AMD EPYC\n"
        "cpu MHz\t\t: 1996.250\nflags\t\t: fpu sse avx2 fma\n\n"
        "processor\t: 1\nmodel name\t: other\nflags\t\t: avx512f\n"
    )
    info = machine_info(cpuinfo)
    assert info["cpu_model"] == "AMD EPYC" and info["cpu_family_model"] == "23/1"
    assert info["cpu_mhz"] == 1996.25 and info["cpu_flags"] == ["avx2", "fma"]
    assert machine_info(tmp_path / "missing")["cpu_count"] == os.cpu_count()
    assert "cpu_model" not in machine_info(tmp_path / "missing")
