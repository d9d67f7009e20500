"""Rollout evaluation: the parallel, resumable rollout runner (:mod:`sir_pyg.eval.runner`)."""

from sir_pyg.eval.runner import (
    DEFAULT_HORIZONS,
    MAX_EVAL_SEED,
    RECORD_KEYS,
    EnvPool,
    EpisodeJob,
    MujocoInstabilityError,
    RolloutResults,
    close_envs,
    episode_id,
    read_jsonl,
    resolve_horizons,
    run,
    run_episode,
    write_jsonl,
)

__all__ = [
    "DEFAULT_HORIZONS",
    "MAX_EVAL_SEED",
    "RECORD_KEYS",
    "EnvPool",
    "EpisodeJob",
    "MujocoInstabilityError",
    "RolloutResults",
    "close_envs",
    "episode_id",
    "read_jsonl",
    "resolve_horizons",
    "run",
    "run_episode",
    "write_jsonl",
]
