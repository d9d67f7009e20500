"""The policy benchmark runs end to end on a tiny setting and writes consistent results."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_policy.py"


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def test_help_lists_the_options() -> None:
    proc = _run("--help", timeout=60)
    assert proc.returncode == 0, proc.stderr
    for option in ("--steps", "--seconds", "--threads", "--rows", "--out", "--fresh"):
        assert option in proc.stdout


def test_bad_steps_is_an_error_naming_the_option() -> None:
    proc = _run("--steps", "0", timeout=60)
    assert proc.returncode == 2
    assert "--steps must be >= 1, got 0" in proc.stderr


def test_tiny_run_writes_latency_and_training_and_resumes(tmp_path: Path) -> None:
    pytest.importorskip("robosuite")
    out = tmp_path / "policy.json"
    args = ["--steps", "3", "--rows", "sir", "--threads", "1", "--frames", "4"]
    args += ["--batch", "4", "--seconds", "0.1", "--warmup", "1", "--text-encoder", "hashing"]
    proc = _run(*args, "--out", str(out), "--fresh")
    assert proc.returncode == 0, proc.stderr[-2000:]
    payload = json.loads(out.read_text())
    results = payload["results"]
    assert set(results) == {"latency|sir|1", "train|sir|1"}

    lat = results["latency|sir|1"]
    assert lat["steps"] == 3
    assert lat["chunk_shape"] == [10, 7]  # n_action_steps actions of Da = 7
    total = lat["total_ms"]
    assert 0 < total["p50"] <= total["p99"] <= total["max"]
    parts = lat["breakdown_ms"]
    assert {"transform", "policy", "policy/encode", "policy/head"} <= set(parts)
    assert {"transform/ExtractInstances", "transform/AddCropFeatures"} <= set(parts)
    # The parts are measured inside the total: their medians cannot exceed its maximum.
    assert parts["transform"]["p50"] + parts["policy"]["p50"] <= total["max"] + 1e-6
    assert parts["policy/encode"]["p50"] + parts["policy/head"]["p50"] <= total["max"]

    train = results["train|sir|1"]
    assert train["batch"] == 4 and train["steps"] >= 2
    assert train["samples_per_s"] == pytest.approx(4 / train["seconds_per_step"])
    assert payload["meta"]["omp_wait_policy"] == "PASSIVE"
    assert "| sir: crop+box, diffusion (default) | 1 |" in proc.stdout
    assert "×1.00" in proc.stdout  # the anchor row against itself

    # Resumable: a re-run measures nothing new (no observation collection) and keeps them.
    again = _run(*args, "--out", str(out))
    assert again.returncode == 0, again.stderr[-2000:]
    assert "collected" not in again.stdout
    assert json.loads(out.read_text())["results"] == results
