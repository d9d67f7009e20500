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


@pytest.mark.slow  # a second observation collection and two latency rows: minutes on 2 cores
def test_predicted_graph_row_times_the_segmenter_on_frames_without_segmentation(
    tmp_path: Path,
) -> None:
    pytest.importorskip("robosuite")
    import torch

    from sir_pyg.encoders.instance_segmenter import InstanceSegmenter, save_segmenter
    from sir_pyg.envs.scene import SCENE_OBJECTS

    # A stub that sees the robot everywhere: one node per view (the docs' number comes from
    # a trained checkpoint; random weights find nothing, and an empty view is an error).
    labels = ["robot", "gripper", "table", *(o.name for o in SCENE_OBJECTS)]
    net = InstanceSegmenter(labels, image_size=(128, 128)).eval()
    with torch.no_grad():
        for head in (net.net.classifier.low_classifier, net.net.classifier.high_classifier):
            head.weight.zero_()
            head.bias.zero_()
        net.net.classifier.low_classifier.bias[1] = 10.0  # class 1 = labels[0] = robot
    segmenter = tmp_path / "segmenter.pt"
    save_segmenter(net, segmenter)
    out = tmp_path / "policy.json"
    args = ["--steps", "3", "--rows", "sir", "sir+predicted", "--threads", "1", "--frames", "4"]
    args += ["--warmup", "1", "--text-encoder", "hashing", "--no-training"]
    proc = _run(*args, "--out", str(out), "--fresh", "--segmenter", str(segmenter), timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = json.loads(out.read_text())["results"]
    predicted = results["latency|sir+predicted|1"]
    assert "transform/PredictedInstances" in predicted["breakdown_ms"]
    assert "transform/ExtractInstances" not in predicted["breakdown_ms"]
    assert "transform/ExtractInstances" in results["latency|sir|1"]["breakdown_ms"]
    assert predicted["nodes_per_step"] == 2  # the robot in each view
    # without a checkpoint the row is skipped (recorded as such), naming the option
    sys.path.insert(0, str(SCRIPT.parent))
    import bench_policy
    import yaml

    cfg = yaml.safe_load((SCRIPT.parents[1] / "conf" / "sir.yaml").read_text())
    setup = bench_policy.Setup(
        model_args={}, scene_graph=cfg["data"]["init_args"]["scene_graph"], grad_clip=None,
        observations=[], text=None, crop_encoder="crop.pt", labels=(), proprio_dim=0,
    )  # type: ignore[arg-type]  # fmt: skip
    with pytest.raises(ImportError, match="--segmenter"):
        bench_policy.scene_graph_config(setup, bench_policy.ROWS["sir+predicted"])
    assert _run("--segmenter", str(tmp_path / "nope.pt"), timeout=60).returncode == 2
