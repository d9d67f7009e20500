"""Explainability and evaluation reports from rollout episode records (paper: "Explainability
Evaluation", "Explainable Model Behaviour", supplementary sub-graph statistics).

Everything here is a pure function of the recorded episodes (JSONL written by the rollout
runner); nothing is recomputed from a model. See ``docs/explainability.md``.
"""

from sir_pyg.explain.graphs import (
    ExplanationGraph,
    explanation_graph,
    rollout_explanation,
    task_explanation,
)
from sir_pyg.explain.metrics import (
    GradCamMetrics,
    TaskMetrics,
    distractor_entry,
    explanation_consistency,
    explanation_metrics,
    grad_cam_metrics,
    instructed_drop,
    kept_fraction_per_seed,
    most_relevant_nodes,
    node_keep_rates_per_seed,
    rollout_consistency,
    subgraph_prf1,
    top_nodes_by_task,
)
from sir_pyg.explain.plots import (
    circle_layout,
    figure_to_png,
    log_figures,
    plot_explanation_graph,
    plot_kept_nodes_per_seed,
    plot_success_vs_distractors,
    report_figures,
    save_figures,
)
from sir_pyg.explain.records import (
    EpisodeRecord,
    GradCamView,
    PlanStep,
    RecordError,
    ViewGraph,
    as_records,
    iter_scene_graphs,
    load_records,
    parse_record,
)
from sir_pyg.explain.report import build_report
from sir_pyg.explain.tables import (
    SuccessCell,
    SuccessRow,
    SuccessTable,
    SuccessTables,
    success_tables,
)

__all__ = [
    "EpisodeRecord",
    "ExplanationGraph",
    "GradCamMetrics",
    "GradCamView",
    "PlanStep",
    "RecordError",
    "SuccessCell",
    "SuccessRow",
    "SuccessTable",
    "SuccessTables",
    "TaskMetrics",
    "ViewGraph",
    "as_records",
    "build_report",
    "circle_layout",
    "distractor_entry",
    "explanation_consistency",
    "explanation_graph",
    "explanation_metrics",
    "figure_to_png",
    "grad_cam_metrics",
    "instructed_drop",
    "iter_scene_graphs",
    "kept_fraction_per_seed",
    "load_records",
    "log_figures",
    "most_relevant_nodes",
    "node_keep_rates_per_seed",
    "parse_record",
    "plot_explanation_graph",
    "plot_kept_nodes_per_seed",
    "plot_success_vs_distractors",
    "report_figures",
    "rollout_consistency",
    "rollout_explanation",
    "save_figures",
    "subgraph_prf1",
    "success_tables",
    "task_explanation",
    "top_nodes_by_task",
]
