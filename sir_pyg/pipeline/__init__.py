"""The main job as explicit stages: collect demos, pre-train encoders, build the
scene-graph cache, train, evaluate, report.

Each stage is a function with typed arguments that keeps what a killed run finished and
does nothing when its output is already there:

==========  ===============================================  ==============================
stage       function                                         output
==========  ===============================================  ==============================
collect     :func:`~sir_pyg.pipeline.collect.collect_demos`  the demo HDF5 file
pretrain    :func:`~sir_pyg.pipeline.pretrain.pretrain_encoders`  encoder checkpoints
cache       :func:`~sir_pyg.pipeline.cache.build_cache`      the scene-graph cache file
train       ``lightning fit`` (:func:`sir_pyg.cli.main`)     Lightning checkpoints
evaluate    :func:`~sir_pyg.pipeline.evaluate.evaluate_checkpoint`  rollout JSONL
report      :func:`~sir_pyg.pipeline.report.report_rollouts`          ``report.html`` and plots
==========  ===============================================  ==============================

``lightning fit -c conf/sir.yaml`` (``make train``) runs collect, pretrain and cache before
fitting (:class:`sir_pyg.cli.SirCLI`), evaluates in its final epoch
(:class:`~sir_pyg.training.rollout_callback.RolloutEvaluation`) and builds the report
after it. ``python -m sir_pyg.pipeline <stage> ...`` runs one stage on its own.
"""

from sir_pyg.pipeline.cache import build_cache
from sir_pyg.pipeline.collect import CollectionOutcome, DemoCollection, collect_demos
from sir_pyg.pipeline.evaluate import (
    checkpoint_agent_factory,
    evaluate_checkpoint,
    override_scene_graph,
)
from sir_pyg.pipeline.pretrain import EncoderPretraining, ensure_encoder, pretrain_encoders
from sir_pyg.pipeline.report import report_rollouts, rollout_files

__all__ = [
    "CollectionOutcome",
    "DemoCollection",
    "EncoderPretraining",
    "build_cache",
    "checkpoint_agent_factory",
    "collect_demos",
    "ensure_encoder",
    "evaluate_checkpoint",
    "override_scene_graph",
    "pretrain_encoders",
    "report_rollouts",
    "rollout_files",
]
