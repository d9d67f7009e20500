"""Success tables: mean ± population std over training seeds, family and overall averages."""

from __future__ import annotations

import json

import pytest
from explain_factory import parse_record, record_dict

from sir_pyg.explain import EpisodeRecord, success_tables


def _eps(model: str, seed: int | None, task: str, family: str, outcomes: list[bool], d: int = 0):
    return [
        parse_record(
            record_dict(
                episode_id=f"{task}/{d}/{i}",
                model=model,
                train_seed=seed,
                task=task,
                family=family,
                success=ok,
                distractors=d,
                plans=[],
            )
        )
        for i, ok in enumerate(outcomes)
    ]


def _records() -> list[EpisodeRecord]:
    T, F = True, False
    recs = []
    # seed 0: lift_a 3/4 = 75, lift_b 1/2 = 50, stack_a 2/2 = 100
    recs += _eps("sir", 0, "lift_a", "lift", [T, T, T, F])
    recs += _eps("sir", 0, "lift_b", "lift", [T, F])
    recs += _eps("sir", 0, "stack_a", "stack", [T, T])
    # seed 1: lift_a 1/4 = 25, lift_b 2/2 = 100, stack_a 0/2 = 0
    recs += _eps("sir", 1, "lift_a", "lift", [T, F, F, F])
    recs += _eps("sir", 1, "lift_b", "lift", [T, T])
    recs += _eps("sir", 1, "stack_a", "stack", [F, F])
    # image baseline, one (null) seed
    recs += _eps("image", None, "lift_a", "lift", [T, F])
    # with 3 distractors
    recs += _eps("sir", 0, "lift_a", "lift", [T, F], d=3)
    recs += _eps("sir", 1, "lift_a", "lift", [F, F], d=3)
    return recs


def test_cells_mean_and_population_std_over_seeds() -> None:
    tables = success_tables(_records())
    assert [t.distractors for t in tables.tables] == [0, 3]
    t0 = tables[0]
    assert t0.models == ("image", "sir")
    rows = {(r.kind, r.label): r for r in t0.rows}
    assert [r.label for r in t0.rows] == [
        "lift_a",
        "lift_b",
        "lift average (2)",
        "stack_a",
        "stack average (1)",
        "Average (3)",
    ]
    cell = rows[("task", "lift_a")].cells["sir"]
    assert (cell.mean, cell.std, cell.episodes) == (50.0, 25.0, 8)
    assert dict(cell.per_seed) == {"0": 75.0, "1": 25.0}
    assert rows[("task", "stack_a")].cells["sir"].std == 50.0
    fam = rows[("family", "lift average (2)")].cells["sir"]
    assert (fam.mean, fam.std) == (62.5, 0.0)  # per seed 62.5 and 62.5: seeds agree
    overall = rows[("overall", "Average (3)")].cells["sir"]
    assert overall.mean == pytest.approx((75 + 125 / 3) / 2)
    assert overall.std == pytest.approx((75 - 125 / 3) / 2)
    img = rows[("task", "lift_a")].cells["image"]
    assert (img.mean, img.std, dict(img.per_seed)) == (50.0, 0.0, {"none": 50.0})
    assert rows[("task", "lift_b")].cells["image"] is None
    t3 = tables[3]
    assert t3.overall("sir").mean == 25.0 and t3.overall("sir").std == 25.0
    assert t3.overall("image") is None
    with pytest.raises(KeyError, match="no table for 5 distractors"):
        tables[5]


def test_markdown_layout() -> None:
    md = success_tables(_records()).to_markdown()
    lines = md.splitlines()
    assert lines[0] == "### Success rate (%) without distractors"
    assert lines[2] == "| Family | Task | image | sir |"
    assert "| lift | lift_a | 50.0 ± 0.0 | 50.0 ± 25.0 |" in lines
    assert "| lift | lift_b | – | 75.0 ± 25.0 |" in lines
    assert "| **lift** | **lift average (2)** | **50.0 ± 0.0** | **62.5 ± 0.0** |" in lines
    assert "|  | **Average (3)** | **50.0 ± 0.0** | **58.3 ± 16.7** |" in lines
    assert "### Success rate (%) with 3 distractors" in lines
    assert (
        "| lift | lift_a | 50.00 ± 0.00 | 50.00 ± 25.00 |"
        in success_tables(_records()).to_markdown(decimals=2).splitlines()
    )


def test_json_round_trip_and_column_order() -> None:
    tables = success_tables(_records(), models=["sir", "image"])
    data = json.loads(tables.to_json())
    assert data["unit"] == "percent"
    t0 = data["tables"][0]
    assert t0["models"] == ["sir", "image"]
    lift_a = t0["rows"][0]
    assert lift_a["cells"]["sir"] == {
        "mean": 50.0,
        "std": 25.0,
        "n_seeds": 2,
        "per_seed": {"0": 75.0, "1": 25.0},
        "episodes": 8,
    }
    assert t0["rows"][1]["cells"]["image"] is None
    with pytest.raises(ValueError, match=r"models \['fcg'\] have no episode records"):
        success_tables(_records(), models=["fcg"])


def test_html_table_rows() -> None:
    html = success_tables(_records())[0].to_html()
    assert html.count('<tr class="task">') == 3
    assert html.count('<tr class="family">') == 2
    assert html.count('<tr class="overall">') == 1
    assert "<td>58.3 ± 16.7</td>" in html
