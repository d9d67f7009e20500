"""Success tables laid out like the paper's: tasks grouped by family, one column per model.

A cell is ``mean [low, high] n=episodes``, in percent:

* ``mean`` — the mean over training seeds of each seed's success rate (the fraction of its
  episodes that succeeded); for a family (overall) row each seed's rate is first the mean
  over the family's (all) tasks, as the paper's "Avg (24)".
* ``[low, high]`` — the 95 % Wilson score interval
  (:func:`sir_pyg.statistics.pooled_wilson`) on the cell's episodes pooled over its seeds
  (and, for a family or overall row, over the row's tasks): ``successes`` of ``episodes``.
  Unlike a standard deviation over seeds it says how much the episodes tell, also for one
  seed, and stays inside [0, 100] at 0 % and 100 %. It is centred on the pooled rate, which
  equals ``mean`` when every seed (and task) has the same number of episodes.

One table per distractor count (0 = without distractors).
"""

from __future__ import annotations

import html
import json
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from sir_pyg.explain.records import EpisodeRecord
from sir_pyg.statistics import Interval, pooled_wilson

__all__ = ["SuccessCell", "SuccessRow", "SuccessTable", "SuccessTables", "success_tables"]

RowKind = Literal["task", "family", "overall"]

#: Confidence level of the cells' intervals.
INTERVAL_LEVEL = 0.95


@dataclass(frozen=True)
class SuccessCell:
    """One model's success on one row.

    Attributes:
        mean: mean success rate over training seeds, percent.
        per_seed: training seed (``str``, ``"none"`` for null) → success rate, percent.
        episodes: episodes behind the cell.
        successes: successful episodes among them.
        interval: Wilson interval on ``successes`` of ``episodes`` (fractions in [0, 1]).
    """

    mean: float
    per_seed: Mapping[str, float]
    episodes: int
    successes: int
    interval: Interval

    @property
    def low(self) -> float:
        """Lower end of the interval, percent."""
        return 100.0 * self.interval.low

    @property
    def high(self) -> float:
        """Upper end of the interval, percent."""
        return 100.0 * self.interval.high

    def format(self, decimals: int = 1) -> str:
        """``"62.5 [40.9, 80.0] n=16"`` with ``decimals`` digits (default: 1)."""
        d = decimals
        return f"{self.mean:.{d}f} [{self.low:.{d}f}, {self.high:.{d}f}] n={self.episodes}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean,
            "low": self.low,
            "high": self.high,
            "episodes": self.episodes,
            "successes": self.successes,
            "n_seeds": len(self.per_seed),
            "per_seed": dict(self.per_seed),
            "method": self.interval.method,
        }


@dataclass(frozen=True)
class SuccessRow:
    """A task row, a family-average row or the overall-average row."""

    kind: RowKind
    label: str
    family: str | None
    task: str | None
    n_tasks: int
    cells: Mapping[str, SuccessCell | None]


@dataclass(frozen=True)
class SuccessTable:
    """Success per task and family for one distractor count."""

    distractors: int
    models: tuple[str, ...]
    rows: tuple[SuccessRow, ...]

    @property
    def title(self) -> str:
        if self.distractors == 0:
            return "Success rate (%) without distractors"
        return f"Success rate (%) with {self.distractors} distractors"

    def overall(self, model: str) -> SuccessCell | None:
        """The overall-average cell of ``model``."""
        return next(r.cells.get(model) for r in self.rows if r.kind == "overall")

    def to_markdown(self, decimals: int = 1) -> str:
        """Markdown table: columns Family | Task | one per model.

        Args:
            decimals: digits after the point (default: 1).
        """
        lines = [
            "| Family | Task | " + " | ".join(self.models) + " |",
            "|---|---|" + "---|" * len(self.models),
        ]
        for row in self.rows:
            cells = [
                cell.format(decimals) if cell is not None else "–"
                for cell in (row.cells.get(m) for m in self.models)
            ]
            if row.kind == "task":
                first = [row.family or "", row.task or ""]
            elif row.kind == "family":
                first = [f"**{row.family}**", f"**{row.label}**"]
                cells = [f"**{x}**" for x in cells]
            else:
                first = ["", f"**{row.label}**"]
                cells = [f"**{x}**" for x in cells]
            lines.append("| " + " | ".join(first + cells) + " |")
        return "\n".join(lines)

    def to_html(self, decimals: int = 1) -> str:
        """HTML ``<table>`` (class ``success-table``), rows marked by their kind."""
        esc = html.escape
        head = "".join(f"<th>{esc(m)}</th>" for m in self.models)
        out = [
            f'<table class="success-table" data-distractors="{self.distractors}">',
            f"<caption>{esc(self.title)}</caption>",
            f"<thead><tr><th>Family</th><th>Task</th>{head}</tr></thead><tbody>",
        ]
        for row in self.rows:
            cells = "".join(
                f"<td>{esc(cell.format(decimals)) if cell is not None else '–'}</td>"
                for cell in (row.cells.get(m) for m in self.models)
            )
            fam = esc(row.family or "") if row.kind != "overall" else ""
            label = esc(row.task if row.kind == "task" and row.task else row.label)
            out.append(f'<tr class="{row.kind}"><td>{fam}</td><td>{label}</td>{cells}</tr>')
        out.append("</tbody></table>")
        return "\n".join(out)

    def to_dict(self) -> dict[str, Any]:
        return {
            "distractors": self.distractors,
            "models": list(self.models),
            "rows": [
                {
                    "kind": r.kind,
                    "label": r.label,
                    "family": r.family,
                    "task": r.task,
                    "n_tasks": r.n_tasks,
                    "cells": {
                        m: (cell.to_dict() if cell is not None else None)
                        for m, cell in r.cells.items()
                    },
                }
                for r in self.rows
            ],
        }


@dataclass(frozen=True)
class SuccessTables:
    """One :class:`SuccessTable` per distractor count, in increasing count."""

    tables: tuple[SuccessTable, ...] = field(default_factory=tuple)

    def __getitem__(self, distractors: int) -> SuccessTable:
        for t in self.tables:
            if t.distractors == distractors:
                return t
        raise KeyError(
            f"no table for {distractors} distractors; have {[t.distractors for t in self.tables]}"
        )

    def __len__(self) -> int:
        return len(self.tables)

    def to_markdown(self, decimals: int = 1) -> str:
        """All tables, each under a ``###`` heading."""
        return "\n\n".join(f"### {t.title}\n\n{t.to_markdown(decimals)}" for t in self.tables)

    def to_dict(self) -> dict[str, Any]:
        return {
            "unit": "percent",
            "mean": "mean over training seeds of each seed's success rate",
            "interval": f"[low, high]: {100 * INTERVAL_LEVEL:g} % Wilson score interval on "
            "the cell's episodes pooled over its seeds and tasks (successes of episodes)",
            "tables": [t.to_dict() for t in self.tables],
        }

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)


def _seed_key(seed: int | None) -> str:
    return "none" if seed is None else str(seed)


def _cell(per_seed: dict[str, float], counts: dict[str, tuple[int, int]]) -> SuccessCell | None:
    if not per_seed:
        return None
    values = np.asarray(list(per_seed.values()), dtype=np.float64)
    ordered = dict(sorted(per_seed.items(), key=lambda kv: (kv[0] == "none", kv[0])))
    return SuccessCell(
        mean=float(values.mean()),
        per_seed=ordered,
        episodes=sum(n for _, n in counts.values()),
        successes=sum(k for k, _ in counts.values()),
        interval=pooled_wilson(counts, level=INTERVAL_LEVEL),
    )


def _table(
    records: Sequence[EpisodeRecord], distractors: int, models: Sequence[str]
) -> SuccessTable:
    # (model, seed, task) -> [successes]
    outcomes: dict[tuple[str, str, str], list[bool]] = defaultdict(list)
    families: dict[str, set[str]] = defaultdict(set)
    for r in records:
        outcomes[(r.model, _seed_key(r.train_seed), r.task)].append(r.success)
        families[r.family].add(r.task)
    rate = {k: 100.0 * float(np.mean(v)) for k, v in outcomes.items()}
    seeds = {m: sorted({s for (mm, s, _) in rate if mm == m}) for m in models}

    def group_cell(model: str, tasks: Iterable[str]) -> SuccessCell | None:
        tasks = list(tasks)
        per_seed: dict[str, float] = {}
        counts: dict[str, tuple[int, int]] = {}  # seed -> (successes, episodes) over tasks
        for s in seeds[model]:
            here = [t for t in tasks if (model, s, t) in outcomes]
            if here:
                per_seed[s] = float(np.mean([rate[(model, s, t)] for t in here]))
                runs = [outcomes[(model, s, t)] for t in here]
                counts[s] = (sum(sum(r) for r in runs), sum(len(r) for r in runs))
        return _cell(per_seed, counts)

    rows: list[SuccessRow] = []
    all_tasks: list[str] = []
    for fam in sorted(families):
        tasks = sorted(families[fam])
        all_tasks += tasks
        for t in tasks:
            rows.append(
                SuccessRow(
                    kind="task",
                    label=t,
                    family=fam,
                    task=t,
                    n_tasks=1,
                    cells={m: group_cell(m, [t]) for m in models},
                )
            )
        rows.append(
            SuccessRow(
                kind="family",
                label=f"{fam} average ({len(tasks)})",
                family=fam,
                task=None,
                n_tasks=len(tasks),
                cells={m: group_cell(m, tasks) for m in models},
            )
        )
    rows.append(
        SuccessRow(
            kind="overall",
            label=f"Average ({len(all_tasks)})",
            family=None,
            task=None,
            n_tasks=len(all_tasks),
            cells={m: group_cell(m, all_tasks) for m in models},
        )
    )
    return SuccessTable(distractors=distractors, models=tuple(models), rows=tuple(rows))


def success_tables(
    records: Iterable[EpisodeRecord], models: Sequence[str] | None = None
) -> SuccessTables:
    """Success tables, one per distractor count.

    Args:
        records: episode records (graph and image policies alike).
        models: column order (default: ``None``, models sorted by name). Every table gets
            every model's column, with ``–`` where a model has no episode.

    Raises:
        ValueError: if ``models`` names a model without records.
    """
    records = list(records)
    present = sorted({r.model for r in records})
    if models is None:
        models = present
    else:
        missing = [m for m in models if m not in present]
        if missing:
            raise ValueError(f"models {missing} have no episode records; have {present}")
    by_d: dict[int, list[EpisodeRecord]] = defaultdict(list)
    for r in records:
        by_d[r.distractors].append(r)
    return SuccessTables(tuple(_table(by_d[d], d, models) for d in sorted(by_d)))
