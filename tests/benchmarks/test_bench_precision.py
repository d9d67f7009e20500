"""The precision benchmark: a trained checkpoint's features, plans and rollouts in bfloat16
against float32, on a tiny cell."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "bench_precision.py"
TESTS = ROOT / "tests"
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(TESTS))
sys.path.insert(0, str(TESTS / "explain"))
sys.path.insert(0, str(TESTS / "training"))
import bench_precision  # noqa: E402
from explain_factory import record_dict, write_jsonl  # noqa: E402
from test_configs import tiny_args  # noqa: E402


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        cwd=ROOT,
    )


@pytest.fixture(scope="module")
def tiny_cell(
    tiny_demo_file: Path, tiny_crop_encoder: Path, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    """``<root>/cells/sir/seed0`` with a checkpoint of a one-step fit (crop+box nodes)."""
    from sir_pyg.cli import main as cli_main

    root = tmp_path_factory.mktemp("suite")
    cell = root / "cells" / "sir" / "seed0"
    (cell / "checkpoints").mkdir(parents=True)
    old = sys.argv
    sys.argv = ["lightning"]
    try:
        cli = cli_main(tiny_args(tiny_demo_file, tiny_crop_encoder, root / "fit"))
    finally:
        sys.argv = old
    cli.trainer.save_checkpoint(cell / "checkpoints" / "last.ckpt")
    spec = {
        "row": "sir",
        "seed": 0,
        "tasks": ["lift_red_cube"],
        "eval_seeds": [0, 1],
        "fit_args": ["--data.init_args.data_path", str(tiny_demo_file)],
    }
    (cell / "spec.json").write_text(json.dumps(spec))
    return cell


def test_features_and_plans_differ_only_by_the_arithmetic(tiny_cell: Path) -> None:
    spec = bench_precision.read_cell(tiny_cell)
    frames = bench_precision.read_frames(bench_precision.demo_file(spec), 1, 3)
    ckpt = tiny_cell / "checkpoints" / "last.ckpt"
    same = bench_precision.compare_features_and_plans(ckpt, frames, ("float32", "float32"))
    # one precision against itself: the same features, the same seeded plans
    assert same["feature_relative_error"]["max"] == 0.0
    assert same["node_cosine"]["min"] == pytest.approx(1.0)
    assert same["chunk_delta_over_spread"]["max"] == 0.0
    assert same["same_kept_subgraph_share"] == 1.0
    got = bench_precision.compare_features_and_plans(ckpt, frames, ("bfloat16", "float32"))
    assert got["frames"] == len(frames) and got["nodes"] > got["view_graphs"] > 0
    # bfloat16 keeps 8 bits of mantissa: a relative error around 2^-8, not 0, not garbage
    assert 0.0 < got["feature_relative_error"]["median"] < 3e-2
    assert got["node_cosine"]["min"] > 0.99
    assert 0.0 <= got["chunk_delta_over_spread"]["median"] <= got["chunk_delta_over_spread"]["max"]
    assert 0.0 <= got["same_kept_subgraph_share"] <= 1.0


def test_tiny_run_without_rollouts_writes_its_json(tiny_cell: Path, tmp_path: Path) -> None:
    out = tmp_path / "precision.json"
    proc = _run(str(tiny_cell), "--no-rollouts", "--demo-every", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(out.read_text())
    assert payload["meta"]["row"] == "sir" and payload["meta"]["precisions"] == [
        "bfloat16",
        "float32",
    ]
    assert "rollouts" not in payload
    assert payload["features_and_plans"]["frames"] >= 1
    assert "| node cosine, min / median |" in proc.stdout


def test_rollouts_pair_the_same_episodes(
    tiny_cell: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # bfloat16 wins seed 0 and loses seed 1 of lift; float32 the other way round
    wins = {"bfloat16": {0: True, 1: False}, "float32": {0: False, 1: False}}
    calls: list[dict[str, Any]] = []

    def fake_evaluate(checkpoint: Path, out: Path, **kwargs: Any) -> None:
        calls.append(kwargs)
        p = kwargs["scene_graph"]["encoder_precision"]
        write_jsonl(
            out,
            [
                record_dict(episode_id=f"{p}|{s}", model=kwargs["model"], seed=s, success=ok)
                for s, ok in wins[p].items()
            ],
        )

    monkeypatch.setattr(bench_precision, "evaluate_checkpoint", fake_evaluate)
    spec = bench_precision.read_cell(tiny_cell)
    got = bench_precision.run_rollouts(
        tiny_cell / "checkpoints" / "last.ckpt", spec, ("bfloat16", "float32"), tmp_path, 1
    )
    assert [c["seeds"] for c in calls] == [[0, 1], [0, 1]]
    assert [c["distractors"] for c in calls] == [0, 0]
    assert got["success"]["bfloat16"]["successes"] == 1 and got["success"]["float32"]["n"] == 2
    assert got["flipped"] == [["lift_red_cube", 0, 0]]
    assert got["paired_difference"]["estimate"] == pytest.approx(0.5)
    assert got["paired_difference_text"].startswith("bfloat16 − float32: +50.0 pp")


def test_bad_input_names_it(
    tiny_cell: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(FileNotFoundError, match="not a suite cell directory"):
        bench_precision.read_cell(tmp_path)
    (tmp_path / "spec.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="has no checkpoint"):
        bench_precision.read_cell(tmp_path)
    with pytest.raises(KeyError, match=r"no --data\.init_args\.data_path"):
        bench_precision.demo_file({"fit_args": ["--seed_everything", "0"]})
    for argv, message in (
        (["float32", "float32"], "two different ones"),
        (["float16", "float32"], "'float16' is not one of"),
    ):
        monkeypatch.setattr(
            sys, "argv", ["bench_precision.py", str(tiny_cell), "--precisions", *argv]
        )
        with pytest.raises(SystemExit) as exit_info:
            bench_precision.main()
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
