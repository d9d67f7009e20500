"""Hand-made episode records for the sir_pyg.explain tests (known answers in the tests)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sir_pyg.explain import EpisodeRecord, parse_record


def view(names: list[str], kept: list[bool], weight: list[float] | None = None) -> dict:
    """One view graph; scores 0.9 for kept nodes and 0.1 otherwise, weight = score·kept."""
    score = [0.9 if k else 0.1 for k in kept]
    if weight is None:
        weight = [s if k else 0.0 for s, k in zip(score, kept)]
    return {"names": names, "kept": kept, "score": score, "weight": weight}


def record_dict(**overrides: Any) -> dict:
    """A valid record as its JSON object (one Fusion view, two plans)."""
    base: dict[str, Any] = {
        "episode_id": "ep0",
        "model": "sir",
        "train_seed": 0,
        "task": "lift_red_cube",
        "family": "lift",
        "instruction": "lift the red cube",
        "seed": 1000,
        "distractors": 0,
        "distractor_names": [],
        "relevant": ["cube", "gripper", "robot"],
        "success": True,
        "steps": 40,
        "wall_time_s": 1.5,
        "failure": None,
        "plans": [
            {"step": 0, "views": {"fusion": view(["robot", "cube"], [True, True])}},
            {"step": 10, "views": {"fusion": view(["robot", "cube"], [True, False])}},
        ],
    }
    base.update(overrides)
    return base


def episode_a(**overrides: Any) -> EpisodeRecord:
    """Four plan steps, one view; cube absent at step 20, mug absent at step 10.

    robot 4/4, gripper 3/4, cube 2/3, mug 1/3 (distractor); instructed object: cube.
    """
    plans = [
        {"step": 0, "views": {"fusion": view(["robot", "gripper", "cube", "mug"], [1, 1, 1, 0])}},
        {"step": 10, "views": {"fusion": view(["robot", "gripper", "cube"], [1, 0, 1])}},
        {"step": 20, "views": {"fusion": view(["robot", "gripper", "mug"], [1, 1, 1])}},
        {"step": 30, "views": {"fusion": view(["robot", "gripper", "cube", "mug"], [1, 1, 0, 0])}},
    ]
    for p in plans:
        g = p["views"]["fusion"]
        g["kept"] = [bool(k) for k in g["kept"]]
        g["score"] = [0.9 if k else 0.1 for k in g["kept"]]
        g["weight"] = [s if k else 0.0 for s, k in zip(g["score"], g["kept"])]
    d = record_dict(episode_id="A", plans=plans, distractors=1, distractor_names=["mug"])
    d.update(overrides)
    return parse_record(d)


def episode_b(**overrides: Any) -> EpisodeRecord:
    """Two plan steps, two views (Split-View).

    Pooled: robot 4/4, cube 1/3, mug 1/2; left only: robot 2/2, cube 1/2.
    """
    plans = [
        {
            "step": 0,
            "views": {
                "left": view(["robot", "cube"], [True, True]),
                "right": view(["robot", "cube", "mug"], [True, False, True]),
            },
        },
        {
            "step": 10,
            "views": {
                "left": view(["robot", "cube"], [True, False]),
                "right": view(["robot", "mug"], [True, False]),
            },
        },
    ]
    d = record_dict(episode_id="B", plans=plans)
    d.update(overrides)
    return parse_record(d)


def image_episode(**overrides: Any) -> EpisodeRecord:
    """An image-baseline episode: plans without views."""
    d = record_dict(
        model="image", train_seed=None, plans=[{"step": 0, "views": {}}, {"step": 10, "views": {}}]
    )
    d.update(overrides)
    return parse_record(d)


def write_jsonl(path: Path, objs: list[dict], trailing_newline: bool = True) -> Path:
    text = "\n".join(json.dumps(o) for o in objs)
    path.write_text(text + ("\n" if trailing_newline else ""), encoding="utf-8")
    return path
