"""End to end: the rollout runner's JSONL (real robosuite episodes) through sir-explain."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("robosuite")


@dataclass
class _View:
    names: list[str]
    kept: list[bool]
    score: list[float]
    weight: list[float]

    def to_json(self) -> dict[str, Any]:
        return {"names": self.names, "kept": self.kept, "score": self.score, "weight": self.weight}


class _RelevantAgent:
    """Zero motion; per camera the visible instances, exactly the relevant ones kept."""

    def reset(self) -> None:
        pass

    def plan(self, obs: Any) -> tuple[np.ndarray, dict[str, _View]]:
        action = np.zeros((10, 7))
        action[:, -1] = -1.0
        views = {}
        for cam, frame in obs.cameras.items():
            ids = np.unique(frame.segmentation)
            names = sorted({obs.id_to_name[int(i)] for i in ids if int(i) in obs.id_to_name})
            kept = [n in obs.relevant for n in names]
            score = [float(k) for k in kept]
            views[cam] = _View(names, kept, score, list(score))
        return action, views


@pytest.mark.slow
def test_runner_records_through_the_report(tmp_path: Path) -> None:
    from sir_pyg.eval.runner import run
    from sir_pyg.explain import explanation_metrics, load_records
    from sir_pyg.explain.cli import main

    out = tmp_path / "results.jsonl"
    run(
        _RelevantAgent,
        ["lift_red_cube"],
        1,
        distractors=[0, 2],
        out=out,
        model="sir",
        train_seed=3,
        save_frames=True,
        image_size=32,
        horizons={"lift_red_cube": 30},
        progress=False,
    )
    records = load_records(out)
    assert [r.distractors for r in records] == [0, 2]
    assert all(
        p.frame_path is not None and p.frame_path.is_file() for r in records for p in r.plans
    )
    for m in explanation_metrics(records):
        # the sub-graph is exactly the visible relevant set: known answers
        assert (m.precision, m.recall, m.f1) == (1.0, 1.0, 1.0)
        assert m.instructed_drop_rate == 0.0
        assert m.consistency_mean == 1.0  # every p is 0 or 1
        if m.distractors:
            assert m.distractor_entry_rate == 0.0
    assert main([str(out), "--out", str(tmp_path / "report")]) == 0
    html = (tmp_path / "report" / "report.html").read_text()
    assert html.count('class="frame"') == 2 * 3  # 30 steps / 10-step chunks, both episodes
