"""Success tables: mean over training seeds, pooled Wilson interval and episodes; family and
overall averages."""

from __future__ import annotations

import json

import pytest
from explain_factory import parse_record, record_dict

from sir_pyg.explain import EpisodeRecord, SuccessCell, SuccessRow, success_tables
from sir_pyg.statistics import wilson_interval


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


def _cell(row: SuccessRow | SuccessCell | None, model: str = "") -> SuccessCell:
    """The cell of ``model`` in ``row`` (or the cell given), which must exist."""
    cell = row.cells.get(model) if isinstance(row, SuccessRow) else row
    assert cell is not None
    return cell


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


def test_cells_mean_over_seeds_and_pooled_wilson_interval() -> None:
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
    cell = _cell(rows[("task", "lift_a")], "sir")
    assert (cell.mean, cell.successes, cell.episodes) == (50.0, 4, 8)  # 3/4 and 1/4
    assert dict(cell.per_seed) == {"0": 75.0, "1": 25.0}
    assert cell.interval == wilson_interval(4, 8)
    assert (cell.low, cell.high) == (100 * cell.interval.low, 100 * cell.interval.high)
    stack = _cell(rows[("task", "stack_a")], "sir")
    assert (stack.successes, stack.episodes, stack.interval) == (2, 4, wilson_interval(2, 4))
    # family and overall rows: mean over seeds of the per-seed task means, interval on the
    # episodes of all the row's tasks pooled
    fam = _cell(rows[("family", "lift average (2)")], "sir")
    assert fam.mean == 62.5  # per seed (75 + 50) / 2 and (25 + 100) / 2
    assert (fam.successes, fam.episodes) == (3 + 1 + 1 + 2, 12)
    assert fam.interval == wilson_interval(7, 12)
    overall = _cell(rows[("overall", "Average (3)")], "sir")
    assert overall.mean == pytest.approx((75 + 125 / 3) / 2)
    assert overall.interval == wilson_interval(9, 16) and overall.episodes == 16
    assert overall.interval.contains(overall.mean / 100)
    img = _cell(rows[("task", "lift_a")], "image")
    assert (img.mean, dict(img.per_seed)) == (50.0, {"none": 50.0})
    assert img.interval == wilson_interval(1, 2)
    assert rows[("task", "lift_b")].cells["image"] is None
    t3 = tables[3]
    assert _cell(t3.overall("sir")).mean == 25.0
    assert _cell(t3.overall("sir")).interval == wilson_interval(1, 4)
    assert t3.overall("image") is None
    with pytest.raises(KeyError, match="no table for 5 distractors"):
        tables[5]


def test_single_seed_cell_shows_its_uncertainty() -> None:
    """One seed with every episode a success: an interval below 100, not "± 0.0"."""
    recs = _eps("sir", 0, "lift_a", "lift", [True] * 5)
    cell = _cell(success_tables(recs)[0].overall("sir"))
    assert cell.mean == 100.0 and cell.high == 100.0
    assert cell.low == pytest.approx(100 * wilson_interval(5, 5).low) and cell.low < 60
    assert cell.format() == f"100.0 [{cell.low:.1f}, 100.0] n=5"
    assert "±" not in success_tables(recs).to_markdown()


def test_markdown_layout() -> None:
    md = success_tables(_records()).to_markdown()
    lines = md.splitlines()
    assert lines[0] == "### Success rate (%) without distractors"
    assert lines[2] == "| Family | Task | image | sir |"
    assert "| lift | lift_a | 50.0 [9.5, 90.5] n=2 | 50.0 [21.5, 78.5] n=8 |" in lines
    assert "| lift | lift_b | – | 75.0 [30.1, 95.4] n=4 |" in lines
    assert (
        "| **lift** | **lift average (2)** | **50.0 [9.5, 90.5] n=2** "
        "| **62.5 [32.0, 80.7] n=12** |" in lines
    )
    assert "|  | **Average (3)** | **50.0 [9.5, 90.5] n=2** | **58.3 [33.2, 76.9] n=16** |" in lines
    assert "### Success rate (%) with 3 distractors" in lines
    assert "±" not in md
    assert (
        "| lift | lift_a | 50.00 [9.45, 90.55] n=2 | 50.00 [21.52, 78.48] n=8 |"
        in success_tables(_records()).to_markdown(decimals=2).splitlines()
    )


def test_json_round_trip_and_column_order() -> None:
    tables = success_tables(_records(), models=["sir", "image"])
    data = json.loads(tables.to_json())
    assert data["unit"] == "percent"
    assert "Wilson" in data["interval"] and "std" not in data
    t0 = data["tables"][0]
    assert t0["models"] == ["sir", "image"]
    lift_a = t0["rows"][0]
    iv = wilson_interval(4, 8)
    assert lift_a["cells"]["sir"] == {
        "mean": 50.0,
        "low": pytest.approx(100 * iv.low),
        "high": pytest.approx(100 * iv.high),
        "episodes": 8,
        "successes": 4,
        "n_seeds": 2,
        "per_seed": {"0": 75.0, "1": 25.0},
        "method": "wilson",
    }
    assert t0["rows"][1]["cells"]["image"] is None
    with pytest.raises(ValueError, match=r"models \['fcg'\] have no episode records"):
        success_tables(_records(), models=["fcg"])


def test_html_table_rows() -> None:
    html = success_tables(_records())[0].to_html()
    assert html.count('<tr class="task">') == 3
    assert html.count('<tr class="family">') == 2
    assert html.count('<tr class="overall">') == 1
    assert "<td>58.3 [33.2, 76.9] n=16</td>" in html
