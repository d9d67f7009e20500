"""The predicted-graph evaluation of a trained cell: its pairing with the cell's
ground-truth rollouts, and its errors."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests" / "explain"))
import bench_predicted_eval  # noqa: E402
from explain_factory import record_dict, write_jsonl  # noqa: E402


def test_summary_pairs_by_episode_and_counts_per_family() -> None:
    family = {"lift_red_cube": "lift", "stack_a_b": "stack"}
    truth = {
        ("lift_red_cube", 0, 0): True,
        ("lift_red_cube", 1, 0): True,
        ("stack_a_b", 0, 0): True,
    }
    predicted = {
        ("lift_red_cube", 0, 0): True,
        ("lift_red_cube", 1, 0): False,
        ("stack_a_b", 0, 0): False,
        ("stack_a_b", 9, 0): True,  # not in the ground-truth rollouts: not counted
    }
    got = bench_predicted_eval.summary(predicted, truth, family)
    assert got["episodes"] == 3
    assert got["success"]["predicted"]["successes"] == 1
    assert got["success"]["ground_truth"]["successes"] == 3
    assert got["per_family"] == {
        "lift": {"n": 2, "predicted": 1, "ground_truth": 2},
        "stack": {"n": 1, "predicted": 0, "ground_truth": 1},
    }
    assert got["flipped"] == [["lift_red_cube", 1, 0], ["stack_a_b", 0, 0]]
    assert got["paired_difference"]["estimate"] == pytest.approx(-2 / 3)
    assert got["paired_difference_text"].startswith("predicted graphs − ground-truth graphs")
    with pytest.raises(
        ValueError,
        match=r"no episode in both the predicted graphs \(1\) and the ground-truth graphs \(3\)",
    ):
        bench_predicted_eval.summary({("other", 0, 0): True}, truth, family)


def test_families_come_from_the_records(tmp_path: Path) -> None:
    path = write_jsonl(
        tmp_path / "r.jsonl",
        [
            record_dict(episode_id="a", task="lift_red_cube", family="lift"),
            record_dict(episode_id="b", task="place_a_mark", family="place", seed=3),
        ],
    )
    assert bench_predicted_eval.families(path) == {"lift_red_cube": "lift", "place_a_mark": "place"}


def test_a_cell_without_rollouts_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cell = tmp_path / "cells" / "sir" / "seed0"
    (cell / "checkpoints").mkdir(parents=True)
    (cell / "checkpoints" / "last.ckpt").write_bytes(b"")
    (cell / "spec.json").write_text(
        '{"row": "sir", "seed": 0, "tasks": [], "eval_seeds": [], "fit_args": []}'
    )
    monkeypatch.setattr(sys, "argv", ["bench_predicted_eval.py", str(cell)])
    with pytest.raises(
        FileNotFoundError, match=r"rollouts\.jsonl: the cell has not been evaluated"
    ):
        bench_predicted_eval.main()
