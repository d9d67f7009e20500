"""Explanation metrics computed from recorded sub-graphs (nothing is recomputed from models).

* :func:`explanation_consistency` — C_expl of the commented-out block of the paper's LaTeX
  source: with μ, σ the mean and (population) standard deviation of the p values of the
  rollout-explanation graph's nodes V, ``p0 = max(μ − σ, 0.02)``,
  ``p1 = min(μ + σ, 0.98)``,

      C_expl = (1/|V|) · #{n ∈ V : p_n ∈ [0, p0] or p_n ∈ [p1, 1]},

  the fraction of nodes kept either rarely or often (outside one σ of the mean, or within
  0.02 of 0 or 1). The block writes the count as Σ 1[p ∈ [0, p0]] + Σ 1[p ∈ [p1, 1]] and
  calls it a percentage in [0, 1]: whenever ``p0 < p1`` the two are the same; when the
  intervals overlap (σ ≈ 0, every p equal) a node is counted once, so C_expl stays in
  [0, 1] (all nodes equal → 1).
* :func:`most_relevant_nodes` — the paper's appendix tables: the k nodes of highest p.
* kept-node percentage per training seed: mean fraction of a scene graph's nodes kept
  (:func:`kept_fraction_per_seed`) and per-node p per seed (:func:`node_keep_rates_per_seed`,
  the paper's per-seed bar plots).
* beyond the paper: precision, recall and F1 of each sub-graph against the instruction-
  relevant names present in that graph, how often an instructed object (relevant minus
  ``robot``/``gripper``) is in the scene graph but dropped from the sub-graph, and how often a
  distractor enters the sub-graph when one is in the scene graph.
* the image baselines' counterpart (:func:`grad_cam_metrics`): the share of each Grad-CAM
  map's mass on the instruction-relevant objects' pixels, beside those pixels' area (the
  share of a uniform map), from the plans' recorded ``grad_cam`` summaries.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sir_pyg.explain.graphs import ExplanationGraph, rollout_explanation, task_explanation
from sir_pyg.explain.records import EpisodeRecord, ViewGraph, iter_scene_graphs

__all__ = [
    "CONSISTENCY_HIGH",
    "CONSISTENCY_LOW",
    "GradCamMetrics",
    "TaskMetrics",
    "distractor_entry",
    "explanation_consistency",
    "explanation_metrics",
    "grad_cam_metrics",
    "instructed_drop",
    "kept_fraction_per_seed",
    "most_relevant_nodes",
    "node_keep_rates_per_seed",
    "rollout_consistency",
    "subgraph_prf1",
    "top_nodes_by_task",
]

#: Lower clamp of p0 and upper clamp of p1 in C_expl (paper: 0.02 and 0.98).
CONSISTENCY_LOW = 0.02
CONSISTENCY_HIGH = 0.98


def explanation_consistency(
    p: Sequence[float] | np.ndarray,
    low: float = CONSISTENCY_LOW,
    high: float = CONSISTENCY_HIGH,
) -> float:
    """C_expl of a set of p values (see the module docstring).

    Args:
        p: the p values of the explanation graph's nodes (each in [0, 1]).
        low: lower clamp of p0 (default: 0.02).
        high: upper clamp of p1 (default: 0.98).

    Returns:
        C_expl in [0, 1]; NaN for an empty set.

    Raises:
        ValueError: if a p value is outside [0, 1] or not finite.
    """
    arr = np.asarray(p, dtype=np.float64).reshape(-1)
    if arr.size == 0:
        return math.nan
    if not np.all(np.isfinite(arr)) or arr.min() < 0 or arr.max() > 1:
        raise ValueError(f"p values must be finite and in [0, 1], got {arr.tolist()}")
    mu, sigma = float(arr.mean()), float(arr.std())
    p0 = max(mu - sigma, low)
    p1 = min(mu + sigma, high)
    hit = (arr <= p0) | (arr >= p1)
    return float(hit.mean())


def rollout_consistency(
    record: EpisodeRecord, view: str | None = None, include_edges: bool = False
) -> float:
    """C_expl of one episode's rollout-explanation graph.

    Args:
        record: the episode.
        view: only this view (default: ``None``, all views pooled).
        include_edges: also count the edges' p values (default: ``False``, nodes only as in
            the paper's definition).

    Returns:
        C_expl, or NaN if the episode recorded no scene graph.
    """
    graph = rollout_explanation(record, view)
    p = list(graph.node_p.values())
    if include_edges:
        p += list(graph.edge_p.values())
    return explanation_consistency(p)


def most_relevant_nodes(graph: ExplanationGraph, k: int = 5) -> list[tuple[str, float]]:
    """The ``k`` nodes of highest p, ties broken by name.

    Args:
        graph: an explanation graph.
        k: how many (default: 5).
    """
    items = sorted(graph.node_p.items(), key=lambda kv: (-kv[1], kv[0]))
    return items[:k]


def _views(records: Iterable[EpisodeRecord]) -> list[str]:
    return sorted({v for r in records for p in r.plans for v in p.views})


def top_nodes_by_task(
    records: Sequence[EpisodeRecord], k: int = 5, per_view: bool = True
) -> dict[tuple[str, str], dict[str, list[tuple[str, float]]]]:
    """Five (``k``) most relevant nodes per task and model, as in the paper's appendix.

    Args:
        records: episode records (episodes without graphs are ignored).
        k: nodes per list (default: 5).
        per_view: one list per view, like the paper's ``left / right`` cells (default:
            ``True``); else one list under the key ``"all"`` with the views pooled.

    Returns:
        ``(model, task)`` → view (or ``"all"``) → ``[(name, p), ...]``.
    """
    out: dict[tuple[str, str], dict[str, list[tuple[str, float]]]] = {}
    keys = sorted({(r.model, r.task) for r in records if r.has_graphs})
    for model, task in keys:
        recs = [r for r in records if r.model == model and r.task == task]
        views: list[str | None] = list(_views(recs)) if per_view else [None]
        out[(model, task)] = {
            (v if v is not None else "all"): most_relevant_nodes(
                task_explanation(recs, task, model, view=v), k
            )
            for v in views
        }
    return out


def _seed_key(seed: int | None) -> str:
    return "none" if seed is None else str(seed)


def kept_fraction_per_seed(
    records: Iterable[EpisodeRecord],
) -> dict[tuple[str, str], dict[str, float]]:
    """Mean fraction of nodes kept per scene graph, per model, task and training seed.

    Args:
        records: episode records (episodes without graphs are ignored).

    Returns:
        ``(model, task)`` → training seed (``str``; ``"none"`` for a null seed) → fraction.
    """
    acc: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        for _, _, g in iter_scene_graphs(r):
            acc[(r.model, r.task)][_seed_key(r.train_seed)].append(g.kept_fraction)
    return {
        key: {s: float(np.mean(v)) for s, v in sorted(per_seed.items())}
        for key, per_seed in sorted(acc.items())
    }


def node_keep_rates_per_seed(
    records: Iterable[EpisodeRecord], model: str, task: str, view: str | None = None
) -> dict[str, dict[str, float]]:
    """Per training seed, each node's p in the task-explanation graph of that seed's model.

    Args:
        records: episode records.
        model: the model.
        task: the task.
        view: only this view (default: ``None``, all views).

    Returns:
        training seed (``str``, ``"none"`` for null) → node → p.
    """
    recs = [r for r in records if r.model == model and r.task == task and r.has_graphs]
    seeds = sorted({r.train_seed for r in recs}, key=lambda s: (s is not None, s or 0))
    return {
        _seed_key(s): task_explanation(recs, task, model, view=view, train_seed=s).node_p
        for s in seeds
    }


def subgraph_prf1(graph: ViewGraph, relevant: Iterable[str]) -> tuple[float, float, float]:
    """Precision, recall and F1 of one sub-graph against the relevant names in its graph.

    The ground truth is ``relevant`` restricted to the graph's nodes; the prediction is the
    kept nodes. With TP, FP, FN counted over nodes: precision = TP/(TP+FP) (NaN if nothing
    is kept), recall = TP/(TP+FN) (NaN if no relevant node is in the graph),
    F1 = 2TP/(2TP+FP+FN) (NaN only if both sets are empty).

    Args:
        graph: the scene graph with its kept flags.
        relevant: the instruction-relevant names.
    """
    rel = set(relevant) & set(graph.names)
    kept = set(graph.kept_names)
    tp, fp, fn = len(kept & rel), len(kept - rel), len(rel - kept)
    precision = tp / (tp + fp) if tp + fp else math.nan
    recall = tp / (tp + fn) if tp + fn else math.nan
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else math.nan
    return precision, recall, f1


def instructed_drop(record: EpisodeRecord, view: str | None = None) -> tuple[int, int]:
    """Count instructed objects present in a scene graph but dropped from its sub-graph.

    Instructed objects are the relevant names minus ``robot`` and ``gripper``.

    Args:
        record: the episode.
        view: only this view (default: ``None``, all views).

    Returns:
        ``(dropped, present)`` over (scene graph, instructed object) pairs.
    """
    instructed = record.instructed
    dropped = present = 0
    for _, _, g in iter_scene_graphs(record, view):
        for name, kept in zip(g.names, g.kept):
            if name in instructed:
                present += 1
                dropped += not kept
    return dropped, present


def distractor_entry(record: EpisodeRecord, view: str | None = None) -> tuple[int, int]:
    """Count scene graphs containing a distractor in which a distractor is kept.

    Args:
        record: the episode.
        view: only this view (default: ``None``, all views).

    Returns:
        ``(entered, with_distractor)``: scene graphs whose sub-graph keeps at least one
        distractor, and scene graphs that contain at least one distractor.
    """
    distractors = set(record.distractor_names)
    entered = with_distractor = 0
    for _, _, g in iter_scene_graphs(record, view):
        flags = [k for n, k in zip(g.names, g.kept) if n in distractors]
        if flags:
            with_distractor += 1
            entered += any(flags)
    return entered, with_distractor


def _nanmean(values: Sequence[float]) -> float | None:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else None


@dataclass(frozen=True)
class TaskMetrics:
    """Explanation metrics of one model on one task at one distractor count.

    Rates are ``None`` where undefined (no scene graph to count them on).

    Attributes:
        model: model name.
        task: task name.
        family: task family.
        distractors: distractor count.
        episodes: episodes with scene graphs.
        scene_graphs: scene graphs counted.
        precision: mean sub-graph precision (over scene graphs where defined).
        recall: mean sub-graph recall.
        f1: mean sub-graph F1.
        kept_fraction: mean fraction of nodes kept per scene graph.
        instructed_drop_rate: dropped / present over (scene graph, instructed object) pairs.
        instructed_present: the denominator of ``instructed_drop_rate``.
        distractor_entry_rate: entered / with_distractor over scene graphs.
        distractor_graphs: the denominator of ``distractor_entry_rate``.
        consistency_mean: mean C_expl over the episodes' rollout-explanation graphs.
        consistency_std: its population standard deviation.
    """

    model: str
    task: str
    family: str
    distractors: int
    episodes: int
    scene_graphs: int
    precision: float | None
    recall: float | None
    f1: float | None
    kept_fraction: float | None
    instructed_drop_rate: float | None
    instructed_present: int
    distractor_entry_rate: float | None
    distractor_graphs: int
    consistency_mean: float | None
    consistency_std: float | None

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-friendly)."""
        return asdict(self)


def explanation_metrics(records: Iterable[EpisodeRecord]) -> list[TaskMetrics]:
    """Metrics per (model, task, distractor count) over the episodes that recorded graphs.

    Args:
        records: episode records; episodes without scene graphs are left out.

    Returns:
        One :class:`TaskMetrics` per group, sorted by model, family, task, distractors.
    """
    groups: dict[tuple[str, str, str, int], list[EpisodeRecord]] = defaultdict(list)
    for r in records:
        if r.has_graphs:
            groups[(r.model, r.family, r.task, r.distractors)].append(r)
    out = []
    for (model, family, task, dist), recs in sorted(groups.items()):
        prf: list[tuple[float, float, float]] = []
        kept: list[float] = []
        dropped = present = entered = with_d = 0
        cons: list[float] = []
        for r in recs:
            for _, _, g in iter_scene_graphs(r):
                prf.append(subgraph_prf1(g, r.relevant))
                kept.append(g.kept_fraction)
            d, p = instructed_drop(r)
            dropped, present = dropped + d, present + p
            e, w = distractor_entry(r)
            entered, with_d = entered + e, with_d + w
            value = rollout_consistency(r)
            if not math.isnan(value):
                cons.append(value)
        out.append(
            TaskMetrics(
                model=model,
                task=task,
                family=family,
                distractors=dist,
                episodes=len(recs),
                scene_graphs=len(prf),
                precision=_nanmean([x[0] for x in prf]),
                recall=_nanmean([x[1] for x in prf]),
                f1=_nanmean([x[2] for x in prf]),
                kept_fraction=_nanmean(kept),
                instructed_drop_rate=dropped / present if present else None,
                instructed_present=present,
                distractor_entry_rate=entered / with_d if with_d else None,
                distractor_graphs=with_d,
                consistency_mean=float(np.mean(cons)) if cons else None,
                consistency_std=float(np.std(cons)) if cons else None,
            )
        )
    return out


@dataclass(frozen=True)
class GradCamMetrics:
    """Grad-CAM relevant-mass metrics of one model on one task at one distractor count.

    A map is one camera's Grad-CAM at one plan step; its share is the fraction of its mass
    on the instruction-relevant objects' pixels (undefined for a map that is zero
    everywhere). Means are ``None`` where no map has a defined share.

    Attributes:
        model: model name.
        task: task name.
        family: task family.
        distractors: distractor count.
        episodes: episodes with Grad-CAM summaries.
        plan_steps: plan steps with Grad-CAM summaries.
        maps: maps counted (plan steps × cameras).
        zero_maps: maps that are zero everywhere (share undefined, left out of the means).
        share: mean relevant-mass share over the other maps.
        share_std: its population standard deviation.
        relevant_area: mean area fraction of the relevant pixels over the same maps, the
            mean share of uniform maps (chance).
    """

    model: str
    task: str
    family: str
    distractors: int
    episodes: int
    plan_steps: int
    maps: int
    zero_maps: int
    share: float | None
    share_std: float | None
    relevant_area: float | None

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-friendly)."""
        return asdict(self)


def grad_cam_metrics(records: Iterable[EpisodeRecord]) -> list[GradCamMetrics]:
    """Grad-CAM metrics per (model, task, distractor count), grouped like
    :func:`explanation_metrics` so that they sit beside its sub-graph precision.

    Args:
        records: episode records; plan steps without Grad-CAM summaries are left out, and
            episodes without any.

    Returns:
        One :class:`GradCamMetrics` per group, sorted by model, family, task, distractors.
    """
    groups: dict[tuple[str, str, str, int], list[EpisodeRecord]] = defaultdict(list)
    for r in records:
        if any(p.grad_cam is not None for p in r.plans):
            groups[(r.model, r.family, r.task, r.distractors)].append(r)
    out = []
    for (model, family, task, dist), recs in sorted(groups.items()):
        steps = maps = 0
        shares: list[float] = []
        areas: list[float] = []
        for r in recs:
            for plan in r.plans:
                if plan.grad_cam is None:
                    continue
                steps += 1
                for view in plan.grad_cam.values():
                    maps += 1
                    if view.share is not None:
                        shares.append(view.share)
                        areas.append(view.relevant_area)
        out.append(
            GradCamMetrics(
                model=model,
                task=task,
                family=family,
                distractors=dist,
                episodes=len(recs),
                plan_steps=steps,
                maps=maps,
                zero_maps=maps - len(shares),
                share=float(np.mean(shares)) if shares else None,
                share_std=float(np.std(shares)) if shares else None,
                relevant_area=float(np.mean(areas)) if areas else None,
            )
        )
    return out
