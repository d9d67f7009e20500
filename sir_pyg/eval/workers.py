"""The worker side of the rollout runner: episodes in the package's worker pool.

:func:`iter_records` is the boundary the runner uses. It starts ``workers`` processes of a
:class:`~sir_pyg.worker_pool.WorkerPool` (spawned, killed with their parent); each makes the
agent from the pickled factory and keeps its environments between episodes, and a free
worker takes an episode of the environment it already has (the pool's affinity key). A
worker that dies mid-episode, or whose episode runs past ``episode_timeout``, is replaced
and its episode retried once; a second failure is recorded as
``"worker_crash: <reasons>"``. Workers that cannot start (a script without the
``if __name__ == "__main__":`` guard, an agent factory that raises) stop the run with the
reason instead of hanging it.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from typing import Any

from sir_pyg.constants import FAILURE_WORKER_CRASH, REC_FAILURE, REC_WALL_TIME
from sir_pyg.eval.episode import (
    EnvPool,
    EpisodeConfig,
    EpisodeJob,
    base_record,
    check_agent,
    run_episode,
)
from sir_pyg.worker_pool import MAX_STARTUP_FAILURES, WorkerPool, WorkerStartupError

__all__ = ["EPISODE_TIMEOUT_S", "MAX_STARTUP_FAILURES", "iter_records"]

#: Seconds one episode may take in a worker before it counts as hung. An episode of the
#: embedded suite is a few hundred control steps; the first one of a worker may also
#: compile the policy (``compile=True``), which takes minutes on a slow CPU with an empty
#: Inductor cache. The limit catches a worker that will never answer, it is not a budget.
EPISODE_TIMEOUT_S = 1800.0

# The worker's state between episodes (set by _init_worker in each spawned process).
_AGENT: Any = None
_ENVS: EnvPool | None = None
_CFG: EpisodeConfig | None = None


def _init_worker(factory_bytes: bytes, cfg: EpisodeConfig) -> None:
    """Make the agent and the environment pool of this worker."""
    global _AGENT, _ENVS, _CFG
    cfg.env_factory.prepare()
    agent = pickle.loads(factory_bytes)()
    check_agent(agent)
    _AGENT, _ENVS, _CFG = agent, EnvPool(cfg.cameras, cfg.image_size, factory=cfg.env_factory), cfg


def _run_job(job: EpisodeJob) -> dict[str, Any]:
    assert _ENVS is not None and _CFG is not None, "the worker was not initialised"
    return run_episode(_AGENT, _ENVS, job, _CFG)


def _env_key(job: EpisodeJob) -> tuple[str, int, int]:
    return job.env_key


def iter_records(
    jobs: list[EpisodeJob],
    factory_bytes: bytes,
    cfg: EpisodeConfig,
    workers: int,
    episode_timeout: float | None = EPISODE_TIMEOUT_S,
) -> Iterator[dict[str, Any]]:
    """Records of ``jobs`` (in completion order) from ``workers`` spawned processes.

    Args:
        jobs: the episodes to run.
        factory_bytes: the pickled agent factory (a zero-argument callable).
        cfg: what every worker needs besides the agent (its ``env_factory`` included).
        workers: processes to start (at most one per job).
        episode_timeout: seconds before a running episode counts as hung (its worker is
            killed). (default: :data:`EPISODE_TIMEOUT_S`)

    Raises:
        RuntimeError: a worker could not start the agent or the environment, workers
            kept dying before running an episode, or an episode raised outside the
            episode loop's own failure handling.
    """
    if not jobs:
        return
    pool = WorkerPool(
        min(workers, len(jobs)),
        _init_worker,
        (factory_bytes, cfg),
        timeout=episode_timeout,
        name="rollout",
        job_name="an episode",
    )
    with pool:
        try:
            for out in pool.run(_run_job, jobs, key=_env_key):
                if out.ok:
                    yield out.unwrap()
                elif out.crashed:
                    record = base_record(cfg, out.job)
                    record[REC_FAILURE] = f"{FAILURE_WORKER_CRASH}: {out.error}"
                    record[REC_WALL_TIME] = out.seconds
                    yield record
                else:  # run_episode records an episode's errors itself: this is a bug
                    raise RuntimeError(
                        f"a rollout worker failed: episode {cfg.episode_id(out.job)}:\n"
                        f"{out.traceback or out.error}"
                    )
        except WorkerStartupError as err:
            detail = f"\n{err.traceback}" if err.traceback else ""
            raise RuntimeError(f"a rollout worker failed: {err}{detail}") from err
