"""A self-contained HTML report of one evaluation run, plus its tables as Markdown and JSON.

:func:`build_report` writes into ``out_dir``:

* ``report.html`` — one file, no external assets: success tables, explanation metrics, the
  five most relevant nodes per task and model, every figure (PNG as base64 ``data:`` URIs)
  and a per-episode timeline of the sub-graph (per plan step the kept nodes with their
  weights, and up to ``max_frames_per_episode`` camera frames);
* ``tables.md`` / ``tables.json`` — the success tables;
* ``explain.md`` / ``explain.json`` — metrics, most relevant nodes, kept fractions per seed,
  and the task-explanation graphs;
* ``figures/*.png`` — the figures.
"""

from __future__ import annotations

import base64
import html
import json
import math
import warnings
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sir_pyg.explain.graphs import task_explanation
from sir_pyg.explain.metrics import (
    TaskMetrics,
    explanation_metrics,
    kept_fraction_per_seed,
    top_nodes_by_task,
)
from sir_pyg.explain.plots import figure_file_name, figure_to_png, report_figures
from sir_pyg.explain.records import EpisodeRecord, PlanStep, RecordsOrPaths, as_records
from sir_pyg.explain.tables import SuccessTables, success_tables

__all__ = [
    "PNG_SIGNATURE",
    "build_report",
    "metrics_markdown",
    "top_nodes_cell",
    "top_nodes_markdown",
]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;max-width:1400px}
table{border-collapse:collapse;margin:0.8em 0}
th,td{border:1px solid #bbb;padding:3px 8px;font-size:13px;vertical-align:top}
th{background:#eee} caption{font-weight:bold;text-align:left;padding:4px 0}
tr.family td{font-weight:bold;background:#f4f4f4} tr.overall td{font-weight:bold;background:#e4ecf7}
img{max-width:100%} .figs{display:flex;flex-wrap:wrap;gap:12px} .figs img{max-width:640px}
details{margin:4px 0} summary{cursor:pointer} .ok{color:#176b17} .fail{color:#a31515}
.frame{width:160px;image-rendering:pixelated}
"""


def _fmt(x: float | None, scale: float = 1.0, decimals: int = 2) -> str:
    return (
        "–"
        if x is None or (isinstance(x, float) and math.isnan(x))
        else f"{x * scale:.{decimals}f}"
    )


def _png_data_uri(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _img(data: bytes, alt: str, cls: str = "") -> str:
    c = f' class="{cls}"' if cls else ""
    return f'<img{c} alt="{html.escape(alt)}" src="{_png_data_uri(data)}">'


def top_nodes_cell(per_view: Mapping[str, Sequence[tuple[str, float]]], sep: str = "<br>") -> str:
    """Format one appendix-table cell: per rank ``name (p)`` of each view joined by ``/``.

    A rank where every view has the same name and the same rounded p is shown once.

    Args:
        per_view: view → ``[(name, p), ...]`` (ranked).
        sep: separator between ranks (default: ``"<br>"``).
    """
    views = list(per_view.values())
    depth = max((len(v) for v in views), default=0)
    ranks = []
    for i in range(depth):
        parts = [f"{v[i][0]} ({v[i][1]:.3f})" for v in views if i < len(v)]
        ranks.append(parts[0] if len(set(parts)) == 1 else " / ".join(parts))
    return sep.join(ranks)


def _task_rows(records: Sequence[EpisodeRecord]) -> list[tuple[str, str]]:
    return sorted({(r.family, r.task) for r in records})


def top_nodes_markdown(
    records: Sequence[EpisodeRecord],
    top: Mapping[tuple[str, str], Mapping[str, Sequence[tuple[str, float]]]],
) -> str:
    """The paper's "five most relevant nodes per task and model" table in Markdown.

    Args:
        records: the records (for the task/family order).
        top: :func:`~sir_pyg.explain.metrics.top_nodes_by_task` output.
    """
    models = sorted({m for m, _ in top})
    lines = [
        "| Family | Task | " + " | ".join(models) + " |",
        "|---|---|" + "---|" * len(models),
    ]
    for fam, task in _task_rows(records):
        if not any((m, task) in top for m in models):
            continue
        cells = [top_nodes_cell(top[(m, task)]) if (m, task) in top else "–" for m in models]
        lines.append(f"| {fam} | {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


_METRIC_HEAD = (
    "model",
    "task",
    "distractors",
    "episodes",
    "scene graphs",
    "kept nodes (%)",
    "precision",
    "recall",
    "F1",
    "instructed dropped (%)",
    "distractor entered (%)",
    "C_expl",
)


def _metric_cells(m: TaskMetrics) -> list[str]:
    cons = (
        "–"
        if m.consistency_mean is None
        else f"{m.consistency_mean:.3f} ± {m.consistency_std or 0.0:.3f}"
    )
    return [
        m.model,
        m.task,
        str(m.distractors),
        str(m.episodes),
        str(m.scene_graphs),
        _fmt(m.kept_fraction, 100, 1),
        _fmt(m.precision, 1, 3),
        _fmt(m.recall, 1, 3),
        _fmt(m.f1, 1, 3),
        _fmt(m.instructed_drop_rate, 100, 1),
        _fmt(m.distractor_entry_rate, 100, 1),
        cons,
    ]


def metrics_markdown(metrics: Sequence[TaskMetrics]) -> str:
    """Explanation metrics as a Markdown table (one row per model, task, distractor count)."""
    lines = ["| " + " | ".join(_METRIC_HEAD) + " |", "|" + "---|" * len(_METRIC_HEAD)]
    lines += ["| " + " | ".join(_metric_cells(m)) + " |" for m in metrics]
    return "\n".join(lines)


def _metrics_html(metrics: Sequence[TaskMetrics]) -> str:
    esc = html.escape
    head = "".join(f"<th>{esc(h)}</th>" for h in _METRIC_HEAD)
    rows = "".join(
        "<tr>" + "".join(f"<td>{esc(x)}</td>" for x in _metric_cells(m)) + "</tr>" for m in metrics
    )
    return (
        '<table class="metrics-table"><caption>Explanation metrics</caption>'
        f"<thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"
    )


def _top_nodes_html(
    records: Sequence[EpisodeRecord],
    top: Mapping[tuple[str, str], Mapping[str, Sequence[tuple[str, float]]]],
) -> str:
    esc = html.escape
    models = sorted({m for m, _ in top})
    views = sorted({v for per in top.values() for v in per})
    out = [
        '<table class="top-nodes-table"><caption>Five most relevant nodes per task and model '
        f"(views: {esc(' / '.join(views))})</caption>",
        "<thead><tr><th>Family</th><th>Task</th>"
        + "".join(f"<th>{esc(m)}</th>" for m in models)
        + "</tr></thead><tbody>",
    ]
    for fam, task in _task_rows(records):
        if not any((m, task) in top for m in models):
            continue
        cells = "".join(
            "<td>"
            + (
                "<br>".join(esc(x) for x in top_nodes_cell(top[(m, task)], sep="\n").split("\n"))
                if (m, task) in top
                else "–"
            )
            + "</td>"
            for m in models
        )
        out.append(f"<tr><td>{esc(fam)}</td><td>{esc(task)}</td>{cells}</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _read_frame(plan: PlanStep) -> bytes | None:
    path = plan.frame_path
    if path is None:
        return None
    try:
        data = path.read_bytes()
    except OSError as exc:
        warnings.warn(f"frame {path} of plan step {plan.step} is unreadable: {exc}", stacklevel=3)
        return None
    if not data.startswith(PNG_SIGNATURE):
        warnings.warn(f"frame {path} of plan step {plan.step} is not a PNG file", stacklevel=3)
        return None
    return data


def _frame_steps(record: EpisodeRecord, limit: int | None) -> set[int]:
    idx = [i for i, p in enumerate(record.plans) if p.frame_path is not None]
    if limit is None or len(idx) <= limit:
        return set(idx)
    if limit <= 0:
        return set()
    picks = np.unique(np.round(np.linspace(0, len(idx) - 1, limit)).astype(int))
    return {idx[i] for i in picks.tolist()}


def _timeline_html(record: EpisodeRecord, max_frames: int | None) -> str:
    esc = html.escape
    views = sorted({v for p in record.plans for v in p.views})
    reason = f": {esc(record.failure)}" if record.failure else ""
    status = (
        '<span class="ok">success</span>'
        if record.success
        else f'<span class="fail">failure{reason}</span>'
    )
    seed = "–" if record.train_seed is None else str(record.train_seed)
    summary = (
        f"{esc(record.model)} (train seed {seed}) / {esc(record.task)} / "
        f"{esc(record.episode_id)}: {status}, {record.steps} steps, "
        f"{record.distractors} distractors, {record.wall_time_s:.1f} s"
    )
    frames = _frame_steps(record, max_frames)
    head = "<th>step</th>" + "".join(f"<th>{esc(v)} kept (weight)</th>" for v in views)
    head += "<th>frame</th>"
    rows = []
    for i, plan in enumerate(record.plans):
        cells = []
        for v in views:
            g = plan.views.get(v)
            if g is None:
                cells.append("<td>–</td>")
                continue
            kept = [f"{esc(n)} ({w:.2f})" for n, k, w in zip(g.names, g.kept, g.weight) if k]
            cells.append(
                f'<td class="kept">{", ".join(kept) or "(none)"}'
                f"<br><small>{sum(g.kept)}/{len(g.names)} nodes</small></td>"
            )
        frame = ""
        if i in frames:
            data = _read_frame(plan)
            frame = (
                _img(data, f"frame {record.episode_id} step {plan.step}", "frame")
                if data is not None
                else f"<small>frame missing: {esc(str(plan.frame))}</small>"
            )
        rows.append(f"<tr><td>{plan.step}</td>{''.join(cells)}<td>{frame}</td></tr>")
    body = (
        f'<table class="timeline"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(rows)}</tbody></table>"
        if rows
        else "<p>no plan steps recorded</p>"
    )
    if record.plans and not views:
        body = "<p>no scene graph (policy without graphs)</p>" + body
    instr = (
        f"<p>instruction: <i>{esc(record.instruction)}</i>; "
        f"relevant: {esc(', '.join(record.relevant))}</p>"
    )
    return f'<details class="episode"><summary>{summary}</summary>{instr}{body}</details>'


def _explain_json(
    records: Sequence[EpisodeRecord],
    metrics: Sequence[TaskMetrics],
    top: Mapping[tuple[str, str], Mapping[str, Sequence[tuple[str, float]]]],
) -> dict[str, Any]:
    kept = kept_fraction_per_seed(records)
    graphs: dict[str, dict[str, Any]] = {}
    tops: dict[str, dict[str, Any]] = {}
    kf: dict[str, dict[str, Any]] = {}
    for model, task in sorted({(r.model, r.task) for r in records if r.has_graphs}):
        graphs.setdefault(model, {})[task] = task_explanation(records, task, model).to_dict()
        tops.setdefault(model, {})[task] = {
            v: [[n, p] for n, p in lst] for v, lst in top[(model, task)].items()
        }
        kf.setdefault(model, {})[task] = kept[(model, task)]
    return {
        "scene_graph_counting": "each view graph at each plan step is one scene graph",
        "metrics": [m.to_dict() for m in metrics],
        "top_nodes": tops,
        "kept_fraction_per_seed": kf,
        "task_explanations": graphs,
    }


def build_report(
    records_or_paths: RecordsOrPaths,
    out_dir: str | Path,
    title: str | None = None,
    max_frames_per_episode: int | None = 4,
    max_timeline_episodes: int | None = None,
    decimals: int = 1,
    dpi: int = 90,
    figure_tasks: Collection[str] | None = None,
) -> Path:
    """Build the report of one evaluation run.

    Args:
        records_or_paths: :class:`~sir_pyg.explain.records.EpisodeRecord` objects and/or
            JSONL paths.
        out_dir: output directory (created if needed).
        title: page title (default: ``None``, "SIR evaluation report").
        max_frames_per_episode: camera frames shown per episode, evenly spread over the
            plan steps that have one (default: 4; ``None``: all).
        max_timeline_episodes: episodes given a timeline, in record order (default:
            ``None``, all).
        decimals: digits of the success tables (default: 1).
        dpi: figure resolution (default: 90).
        figure_tasks: the tasks given explanation-graph and kept-node figures (default:
            ``None``, every task; the tables cover every task either way).

    Returns:
        The path of ``report.html``.

    Raises:
        ValueError: if there is no record, or ``figure_tasks`` names a task no record has.
    """
    records = as_records(records_or_paths)
    if not records:
        raise ValueError("no episode records to report on")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tables: SuccessTables = success_tables(records)
    metrics = explanation_metrics(records)
    top = top_nodes_by_task(records)
    figures = report_figures(records, tables, tasks=figure_tasks)

    (out / "tables.md").write_text(tables.to_markdown(decimals) + "\n", encoding="utf-8")
    (out / "tables.json").write_text(tables.to_json() + "\n", encoding="utf-8")
    explain_md = (
        "### Explanation metrics\n\n"
        + metrics_markdown(metrics)
        + "\n\n### Five most relevant nodes per task and model\n\n"
        + top_nodes_markdown(records, top)
        + "\n"
    )
    (out / "explain.md").write_text(explain_md, encoding="utf-8")
    (out / "explain.json").write_text(
        json.dumps(_explain_json(records, metrics, top), indent=2) + "\n", encoding="utf-8"
    )
    fig_png = {tag: figure_to_png(fig, dpi) for tag, fig in figures.items()}
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    for tag, data in fig_png.items():
        (fig_dir / figure_file_name(tag)).write_bytes(data)

    esc = html.escape
    title = title or "SIR evaluation report"
    models = sorted({r.model for r in records})
    sources = sorted({r.source.rsplit(":", 1)[0] for r in records})
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{esc(title)}</h1>",
        f"<p>{len(records)} episodes; models: {esc(', '.join(models))}; "
        f"tasks: {len({r.task for r in records})}; sources: {esc(', '.join(sources))}.</p>",
        "<p>Success, in percent: mean over training seeds of each seed's rate, [95 % Wilson "
        "interval on the cell's pooled episodes], n = episodes. Explanation "
        "graphs (paper eq. 3): p = #sub-graphs containing a node (edge) / #scene graphs "
        "containing it; each view graph at each plan step is one scene graph.</p>",
        '<h2 id="success">Success</h2>',
    ]
    parts += [t.to_html(decimals) for t in tables.tables]
    parts.append(
        '<div class="figs">'
        + _img(fig_png["success_vs_distractors"], "success vs distractor count")
        + "</div>"
    )
    parts.append('<h2 id="explanations">Explanations</h2>')
    if metrics:
        parts.append(_metrics_html(metrics))
        parts.append(_top_nodes_html(records, top))
        for model, task in sorted(top):
            if figure_tasks is not None and task not in figure_tasks:
                continue
            parts.append(f'<h3>{esc(model)} / {esc(task)}</h3><div class="figs">')
            for kind in ("explanation", "kept_nodes"):
                tag = f"{kind}/{model}/{task}"
                parts.append(_img(fig_png[tag], tag))
            parts.append("</div>")
    else:
        parts.append("<p>No episode recorded scene graphs (image policies only).</p>")
    parts.append('<h2 id="episodes">Episodes</h2>')
    shown = records if max_timeline_episodes is None else records[:max_timeline_episodes]
    parts += [_timeline_html(r, max_frames_per_episode) for r in shown]
    if len(shown) < len(records):
        parts.append(f"<p>{len(records) - len(shown)} more episodes not shown.</p>")
    parts.append("</body></html>")
    path = out / "report.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path
