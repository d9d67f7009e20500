"""Rollout evaluation: the parallel, resumable rollout runner (:mod:`sir_pyg.eval.runner`).

Its parts: the episode loop (:mod:`sir_pyg.eval.episode`), the worker processes
(:mod:`sir_pyg.eval.workers`) and the results files (:mod:`sir_pyg.eval.results`). It
evaluates any environment of the protocol :mod:`sir_pyg.envs.protocol`.
"""

from sir_pyg.eval.runner import (
    DEFAULT_HORIZONS,
    MAX_EVAL_SEED,
    RECORD_KEYS,
    EnvPool,
    EpisodeConfig,
    EpisodeJob,
    MujocoInstabilityError,
    RolloutResults,
    close_envs,
    episode_id,
    read_jsonl,
    rejected_path,
    resolve_distractors,
    resolve_horizons,
    resolve_seeds,
    resolve_tasks,
    run,
    run_episode,
    write_jsonl,
)

__all__ = [
    "DEFAULT_HORIZONS",
    "MAX_EVAL_SEED",
    "RECORD_KEYS",
    "EnvPool",
    "EpisodeConfig",
    "EpisodeJob",
    "MujocoInstabilityError",
    "RolloutResults",
    "close_envs",
    "episode_id",
    "read_jsonl",
    "rejected_path",
    "resolve_distractors",
    "resolve_horizons",
    "resolve_seeds",
    "resolve_tasks",
    "run",
    "run_episode",
    "write_jsonl",
]
