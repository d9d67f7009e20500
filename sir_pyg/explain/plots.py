"""Plots of explanation graphs, kept nodes per seed and success against distractors.

Figures are :class:`matplotlib.figure.Figure` objects on an Agg canvas (no pyplot state, no
display needed), so they can be saved as PNG (:func:`save_figures`, :func:`figure_to_png`)
or logged with ``torch.utils.tensorboard.SummaryWriter.add_figure`` (:func:`log_figures`).
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from sir_pyg.explain.graphs import ExplanationGraph, task_explanation
from sir_pyg.explain.metrics import kept_fraction_per_seed, node_keep_rates_per_seed
from sir_pyg.explain.records import EpisodeRecord
from sir_pyg.explain.tables import SuccessTables, success_tables

__all__ = [
    "FigureWriter",
    "circle_layout",
    "figure_file_name",
    "figure_to_png",
    "log_figures",
    "plot_explanation_graph",
    "plot_kept_nodes_per_seed",
    "plot_success_vs_distractors",
    "report_figures",
    "save_figures",
]

_CMAP = "viridis"


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def circle_layout(nodes: Sequence[str]) -> dict[str, tuple[float, float]]:
    """Nodes evenly on the unit circle, the first at the top, clockwise.

    Args:
        nodes: node names in drawing order.
    """
    n = len(nodes)
    return {
        name: (math.sin(2 * math.pi * i / n), math.cos(2 * math.pi * i / n))
        for i, name in enumerate(nodes)
    }


def plot_explanation_graph(
    graph: ExplanationGraph,
    title: str = "",
    layout: Mapping[str, tuple[float, float]] | None = None,
    min_edge_p: float = 0.0,
) -> Figure:
    """Draw an explanation graph: node size and colour = p, edge width and alpha = p.

    Args:
        graph: the explanation graph.
        title: figure title (default: ``""``).
        layout: node → (x, y) (default: ``None``, :func:`circle_layout` in name order).
        min_edge_p: edges with p at or below this are not drawn (default: 0, so edges
            never kept are hidden).

    Raises:
        KeyError: if ``layout`` misses a node of the graph.
    """
    fig = _figure(7.0, 6.2)
    ax = fig.add_subplot()
    ax.set_axis_off()
    ax.set_aspect("equal")
    ax.set_title(title or f"explanation graph ({graph.num_scene_graphs} scene graphs)")
    if not graph.nodes:
        ax.text(0.5, 0.5, "no scene graphs", ha="center", va="center", transform=ax.transAxes)
        return fig
    pos = dict(layout) if layout is not None else circle_layout(graph.nodes)
    missing = [n for n in graph.nodes if n not in pos]
    if missing:
        raise KeyError(f"layout has no position for nodes {missing}")
    cmap, norm = colormaps[_CMAP], Normalize(0.0, 1.0)
    for (u, v), p in sorted(graph.edge_p.items(), key=lambda kv: kv[1]):
        if p <= min_edge_p:
            continue
        (x0, y0), (x1, y1) = pos[u], pos[v]
        ax.plot([x0, x1], [y0, y1], color=cmap(norm(p)), lw=0.5 + 4.0 * p, alpha=0.15 + 0.7 * p)
    node_p = graph.node_p
    xs = np.array([pos[n][0] for n in graph.nodes])
    ys = np.array([pos[n][1] for n in graph.nodes])
    ps = np.array([node_p[n] for n in graph.nodes])
    sc = ax.scatter(
        xs, ys, s=120 + 900 * ps, c=ps, cmap=cmap, norm=norm, edgecolors="black", zorder=3
    )
    for n, x, y, p in zip(graph.nodes, xs, ys, ps):
        r = math.hypot(x, y) or 1.0
        ax.annotate(
            f"{n}\n{p:.2f}",
            (x, y),
            xytext=(x / r * 1.22, y / r * 1.22),
            ha="center",
            va="center",
            fontsize=8,
            zorder=4,
        )
    ax.set_xlim(-1.5, 1.5)
    ax.set_ylim(-1.5, 1.5)
    fig.colorbar(sc, ax=ax, shrink=0.7, label="p (kept / present)")
    return fig


def plot_kept_nodes_per_seed(
    rates: Mapping[str, Mapping[str, float]],
    kept_fraction: Mapping[str, float] | None = None,
    title: str = "",
    max_nodes: int | None = 20,
) -> Figure:
    """Grouped bars: per node, the percentage of scene graphs it was kept in, one bar per seed.

    Args:
        rates: training seed → node → p (:func:`~sir_pyg.explain.metrics.node_keep_rates_per_seed`).
        kept_fraction: training seed → mean kept fraction, shown in the legend
            (default: ``None``).
        title: figure title (default: ``""``).
        max_nodes: keep the nodes of highest mean p (default: 20; ``None``: all).
    """
    seeds = list(rates)
    nodes = sorted({n for r in rates.values() for n in r})
    mean_p = {n: float(np.mean([rates[s].get(n, 0.0) for s in seeds])) for n in nodes}
    nodes.sort(key=lambda n: (-mean_p[n], n))
    if max_nodes is not None:
        nodes = nodes[:max_nodes]
    fig = _figure(max(6.0, 0.45 * len(nodes) * max(1, len(seeds)) + 2), 4.2)
    ax = fig.add_subplot()
    ax.set_title(title or "kept nodes per training seed")
    width = 0.8 / max(1, len(seeds))
    x = np.arange(len(nodes))
    for i, s in enumerate(seeds):
        label = f"seed {s}"
        if kept_fraction is not None and s in kept_fraction:
            label += f" (kept {100 * kept_fraction[s]:.1f}% of nodes)"
        heights = [100 * rates[s].get(n, 0.0) for n in nodes]
        ax.bar(x + (i - (len(seeds) - 1) / 2) * width, heights, width, label=label)
    ax.set_xticks(x, nodes, rotation=45, ha="right", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("kept in sub-graph (%)")
    if seeds:
        ax.legend(fontsize=8)
    return fig


def plot_success_vs_distractors(tables: SuccessTables, title: str = "") -> Figure:
    """Overall success against distractor count, one line per model: the mean over seeds,
    error bars from the 95 % Wilson interval on the pooled episodes (clipped at the mean
    where the mean over seeds lies outside it).

    Args:
        tables: success tables (one per distractor count).
        title: figure title (default: ``""``).
    """
    fig = _figure(5.5, 4.0)
    ax = fig.add_subplot()
    ax.set_title(title or "success vs distractor count")
    models = sorted({m for t in tables.tables for m in t.models})
    for m in models:
        pts = [(t.distractors, t.overall(m)) for t in tables.tables]
        pts2 = [(d, cell) for d, cell in pts if cell is not None]
        if not pts2:
            continue
        ax.errorbar(
            [d for d, _ in pts2],
            [cell.mean for _, cell in pts2],
            yerr=[
                [max(cell.mean - cell.low, 0.0) for _, cell in pts2],
                [max(cell.high - cell.mean, 0.0) for _, cell in pts2],
            ],
            marker="o",
            capsize=3,
            label=m,
        )
    ax.set_xlabel("distractor objects")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_xticks(sorted({t.distractors for t in tables.tables}))
    if models:
        ax.legend(fontsize=8)
    return fig


def report_figures(
    records: Sequence[EpisodeRecord],
    tables: SuccessTables | None = None,
    tasks: Collection[str] | None = None,
) -> dict[str, Figure]:
    """Every figure of a report, keyed by a TensorBoard-style tag.

    Tags: ``success_vs_distractors``, ``explanation/<model>/<task>`` (task-explanation
    graph, all views and distractor counts pooled) and ``kept_nodes/<model>/<task>``.
    Models without scene graphs get only the success plot.

    Args:
        records: episode records.
        tables: precomputed success tables (default: ``None``, computed from ``records``).
        tasks: the tasks given per-task figures (default: ``None``, every task); a task
            no record has is an error.
    """
    if tasks is not None:
        unknown = sorted(set(tasks) - {r.task for r in records})
        if unknown:
            raise ValueError(f"`tasks`: no episode record of {unknown}")
    tables = tables if tables is not None else success_tables(records)
    figs: dict[str, Figure] = {"success_vs_distractors": plot_success_vs_distractors(tables)}
    kept = kept_fraction_per_seed(records)
    pairs = {(r.model, r.task) for r in records if r.has_graphs}
    for model, task in sorted(p for p in pairs if tasks is None or p[1] in tasks):
        graph = task_explanation(records, task, model)
        figs[f"explanation/{model}/{task}"] = plot_explanation_graph(
            graph, title=f"task explanation: {model} / {task}"
        )
        figs[f"kept_nodes/{model}/{task}"] = plot_kept_nodes_per_seed(
            node_keep_rates_per_seed(records, model, task),
            kept.get((model, task)),
            title=f"kept nodes per seed: {model} / {task}",
        )
    return figs


def figure_to_png(fig: Figure, dpi: int = 100) -> bytes:
    """Render a figure to PNG bytes.

    Args:
        fig: the figure.
        dpi: resolution (default: 100).
    """
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def figure_file_name(tag: str) -> str:
    """PNG file name for a figure tag (``/`` → ``__``, other odd characters → ``_``)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", tag.replace("/", "__")) + ".png"


def save_figures(
    figures: Mapping[str, Figure], out_dir: str | Path, dpi: int = 100
) -> dict[str, Path]:
    """Save figures as PNG files named after their tags (``/`` → ``__``).

    Args:
        figures: tag → figure.
        out_dir: directory (created if needed).
        dpi: resolution (default: 100).

    Returns:
        tag → written path.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for tag, fig in figures.items():
        path = out / figure_file_name(tag)
        path.write_bytes(figure_to_png(fig, dpi))
        paths[tag] = path
    return paths


class FigureWriter(Protocol):
    """What :func:`log_figures` needs: ``SummaryWriter.add_figure``'s signature."""

    def add_figure(
        self, tag: str, figure: Any, global_step: int | None = None, close: bool = True
    ) -> Any: ...


def log_figures(
    writer: FigureWriter,
    figures: Mapping[str, Figure],
    global_step: int | None = None,
    prefix: str = "explain/",
) -> None:
    """Log figures with ``writer.add_figure`` (e.g. a TensorBoard ``SummaryWriter``).

    Args:
        writer: an object with ``add_figure(tag, figure, global_step, close)``.
        figures: tag → figure (:func:`report_figures`).
        global_step: step to log at (default: ``None``).
        prefix: prepended to every tag (default: ``"explain/"``).
    """
    for tag, fig in figures.items():
        writer.add_figure(prefix + tag, fig, global_step=global_step, close=True)
