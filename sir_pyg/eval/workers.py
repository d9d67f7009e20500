"""The worker side of the rollout runner: episodes in spawned processes.

:func:`iter_records` is the boundary the runner uses: it starts ``workers`` spawned
processes, hands each the pickled agent factory over its pipe, sends them jobs (a worker
keeps the jobs of its current environment) and yields the records as they finish. A worker
that dies mid-episode is restarted and its episode retried once; a second death is recorded
as ``"worker_crash: <reasons>"``. Workers that die before running any episode (a script
without the ``if __name__ == "__main__":`` guard) raise after
:data:`MAX_STARTUP_FAILURES` tries instead of hanging the parent.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import pickle
import signal
import sys
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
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

__all__ = ["MAX_STARTUP_FAILURES", "iter_records"]

#: How often a worker may die outside an episode (start-up) before the run gives up.
MAX_STARTUP_FAILURES = 3


def _worker_main(conn: mpc.Connection, cfg: EpisodeConfig, threads: int) -> None:
    """Body of a spawned worker: receive the pickled agent factory, make the agent, then
    run the jobs sent to it.

    Unless ``OMP_NUM_THREADS`` is set, the worker's math libraries (and torch, if the agent
    imports it) get ``threads`` = cores / workers threads, so workers do not oversubscribe.
    """
    user_threads = "OMP_NUM_THREADS" in os.environ
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    try:
        factory = conn.recv_bytes()
    except (EOFError, OSError):  # the parent is gone
        return
    try:
        cfg.env_factory.prepare()
        agent = pickle.loads(factory)()
        check_agent(agent)
        if "torch" in sys.modules and not user_threads:
            sys.modules["torch"].set_num_threads(threads)
        pool = EnvPool(cfg.cameras, cfg.image_size, factory=cfg.env_factory)
    except BaseException:  # reported to the parent, which raises
        conn.send(("fatal", "agent/worker start-up failed:\n" + traceback.format_exc()))
        return
    conn.send(("ready", None))
    try:
        while True:
            job = conn.recv()
            if job is None:
                break
            try:
                record = run_episode(agent, pool, job, cfg)
            except BaseException:
                conn.send(("fatal", f"episode {cfg.episode_id(job)}:\n" + traceback.format_exc()))
                return
            conn.send(("result", record))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        pool.close()


def _death_reason(code: int | None) -> str:
    if code is not None and code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


@dataclass
class _Worker:
    proc: Any
    conn: mpc.Connection
    ready: bool = False
    job: EpisodeJob | None = None
    started: float = 0.0
    env_key: tuple[str, int, int] | None = None


class _WorkerPool:
    """Spawned workers, one job each at a time, restarted when they die."""

    def __init__(self, n: int, factory: bytes, cfg: EpisodeConfig) -> None:
        self.ctx = mp.get_context("spawn")
        self.factory, self.cfg = factory, cfg
        self.threads = max(1, (os.cpu_count() or 1) // n)
        self.workers = [self._spawn() for _ in range(n)]  # all start up in parallel
        for w in self.workers:
            self._send_factory(w)
        self.startup_failures = 0

    def _start(self) -> _Worker:
        """Spawn a worker, then hand it the factory over its connection."""
        w = self._spawn()
        self._send_factory(w)
        return w

    def _spawn(self) -> _Worker:
        # The factory (a checkpoint's weights: megabytes) is not a Process argument: spawn
        # writes those into a pipe whose read end the parent keeps open until the write
        # ends, so a child that dies while starting (e.g. a script without the
        # `if __name__ == "__main__":` guard) would block the parent forever.
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(
            target=_worker_main,
            args=(child, self.cfg, self.threads),
            daemon=True,
            name="sir-rollout-worker",
        )
        proc.start()
        child.close()
        return _Worker(proc, parent)

    def _send_factory(self, w: _Worker) -> None:
        # OSError: it died while starting; the main loop sees its sentinel.
        with contextlib.suppress(OSError):
            w.conn.send_bytes(self.factory)

    def restart(self, w: _Worker) -> None:
        w.conn.close()
        w.proc.join(timeout=5)
        self.workers[self.workers.index(w)] = self._start()

    def close(self, graceful: bool = True) -> None:
        """Stop every worker: idle ones are asked to exit; ``graceful=False`` (an error or
        interrupt in the parent) terminates them at once."""
        for w in self.workers:
            if graceful and w.proc.is_alive() and w.ready and w.job is None:
                with contextlib.suppress(OSError):
                    w.conn.send(None)
        deadline = time.monotonic() + (10 if graceful else 0)
        for w in self.workers:
            w.proc.join(timeout=max(0.0, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.terminate()
                w.proc.join(timeout=5)
            w.conn.close()


def _pick(pending: list[EpisodeJob], key: tuple[str, int, int] | None) -> EpisodeJob:
    """The next job for a worker: one using its current environment if any, else the first."""
    for i, job in enumerate(pending):
        if job.env_key == key:
            return pending.pop(i)
    return pending.pop(0)


def iter_records(
    jobs: list[EpisodeJob], factory_bytes: bytes, cfg: EpisodeConfig, workers: int
) -> Iterator[dict[str, Any]]:
    """Records of ``jobs`` (in completion order) from ``workers`` spawned processes.

    Args:
        jobs: the episodes to run.
        factory_bytes: the pickled agent factory (a zero-argument callable).
        cfg: what every worker needs besides the agent (its ``env_factory`` included).
        workers: processes to start (at most one per job).

    Raises:
        RuntimeError: a worker could not start the agent or the environment, or workers
            kept dying before running an episode.
    """
    pending = list(jobs)
    crashes: dict[EpisodeJob, list[str]] = {}
    pool = _WorkerPool(min(workers, len(jobs)), factory_bytes, cfg)
    try:
        while pending or any(w.job is not None for w in pool.workers):
            for w in pool.workers:
                if w.ready and w.job is None and pending:
                    w.job, w.started = _pick(pending, w.env_key), time.perf_counter()
                    w.env_key = w.job.env_key
                    w.conn.send(w.job)
            waitables: list[Any] = []
            for w in pool.workers:
                waitables += [w.conn, w.proc.sentinel]
            for obj in mpc.wait(waitables):
                found = [x for x in pool.workers if obj is x.conn or obj == x.proc.sentinel]
                if not found:  # its worker was already replaced in this round
                    continue
                w = found[0]
                broken = False
                while True:  # drain every message first (a result may precede a death)
                    try:
                        if not w.conn.poll():
                            break
                        kind, payload = w.conn.recv()
                    except (EOFError, OSError):
                        broken = True
                        break
                    if kind == "ready":
                        w.ready = True
                    elif kind == "result":
                        w.job = None
                        yield payload
                    else:
                        raise RuntimeError(f"a rollout worker failed: {payload}")
                if not broken and w.proc.is_alive():
                    continue
                # the worker is gone: wait for it, then retry or record its episode
                w.proc.join(timeout=5)
                if w.proc.is_alive():
                    w.proc.terminate()
                    w.proc.join(timeout=5)
                reason = _death_reason(w.proc.exitcode)
                job = w.job
                if job is None:
                    pool.startup_failures += 1
                    if pool.startup_failures > MAX_STARTUP_FAILURES:
                        raise RuntimeError(
                            f"rollout workers died before running an episode "
                            f"{pool.startup_failures} times (last: {reason}); a script that "
                            "calls run() with workers > 1 needs the `if __name__ == "
                            "'__main__':` guard (workers are spawned and import it)"
                        )
                else:
                    crashes.setdefault(job, []).append(reason)
                    if len(crashes[job]) < 2:
                        pending.insert(0, job)  # retry once, first
                    else:
                        record = base_record(cfg, job)
                        record[REC_FAILURE] = (
                            f"{FAILURE_WORKER_CRASH}: worker process died twice "
                            f"({'; '.join(crashes[job])})"
                        )
                        record[REC_WALL_TIME] = time.perf_counter() - w.started
                        w.job = None
                        yield record
                w.job = None
                if pending or any(x.job is not None for x in pool.workers if x is not w):
                    pool.restart(w)
                else:
                    pool.workers.remove(w)
    except BaseException:  # an error, Ctrl-C or an abandoned generator: stop at once
        pool.close(graceful=False)
        raise
    pool.close()
