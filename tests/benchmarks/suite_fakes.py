"""Stand-ins for a cell's work (importable by submitit's local jobs): results without training."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from benchmarks.suite.cells import Cell, CellSpec, atomic_write_json, read_json
from benchmarks.suite.profiles import ROWS


def fake_metrics(spec: CellSpec, rate: float = 0.5, drop: float = 0.0) -> dict[str, Any]:
    """Metrics with every planned episode; success is a fixed pattern of ``rate`` (lower by
    ``drop`` with distractors, by 0.25 on predicted graphs)."""
    episodes = []
    for count, seeds in sorted(spec.distractor_seeds.items()):
        for task in spec.tasks:
            for s in seeds:
                p = rate - (drop if count else 0.0)
                episodes.append(
                    {
                        "task": task,
                        "family": task.split("_")[0],
                        "eval_seed": s,
                        "distractors": count,
                        "success": ((s * 7 + len(task) + spec.seed) % 100) < 100 * p,
                        "failure": None,
                        "steps": 10,
                    }
                )
    predicted = {
        row: [
            {**e, "success": ((e["eval_seed"] * 7 + len(e["task"]) + spec.seed) % 100)
             < 100 * (rate - 0.25)}
            for e in episodes
            if e["distractors"] == 0
        ]
        for row in spec.predicted
    }  # fmt: skip
    settings = sorted({(e["task"], e["family"], e["distractors"]) for e in episodes})
    grad_cam = [
        {"model": spec.row, "task": t, "family": f, "distractors": d, "episodes": 1,
         "plan_steps": 5, "maps": 10, "zero_maps": 1, "share": 0.4, "share_std": 0.2,
         "relevant_area": 0.3}
        for t, f, d in settings
    ] if spec.grad_cam else []  # fmt: skip
    explanations = [
        {"model": spec.row, "task": t, "family": f, "distractors": d, "scene_graphs": 10,
         "kept_fraction": 0.3, "consistency_mean": 0.9, "precision": 0.8, "recall": 0.9,
         "distractor_entry_rate": 0.0, "instructed_drop_rate": 0.1}
        for t, f, d in settings
    ] if ROWS[spec.row].kind == "graph" else []  # fmt: skip
    return {
        "grad_cam": grad_cam,
        "predicted": predicted,
        "profile": spec.profile,
        "row": spec.row,
        "label": ROWS[spec.row].label,
        "seed": spec.seed,
        "fingerprint": spec.fingerprint(),
        "commit": "test",
        "machine": "test",
        "wall_s": {"fit": 1.0, "evaluate": 1.0},
        "episodes": episodes,
        "explanations": explanations,
        "top_nodes": {},
    }


def fake_execute(cell_dir: Path) -> dict[str, Any]:
    """What a submitit job runs in the test: the cell's metrics, written like a real cell."""
    cell_dir = Path(cell_dir)
    spec = CellSpec.from_dict(read_json(cell_dir / "spec.json"))
    cell = Cell(cell_dir.parents[2], spec)
    cell.claim()
    try:
        metrics = fake_metrics(spec)
        atomic_write_json(cell.path("metrics.json"), metrics)
        (cell_dir / "job_ran").write_text(json.dumps({"row": spec.row}))
        return metrics
    finally:
        cell.release()
