"""Parallel, resumable closed-loop rollouts of a :class:`~sir_pyg.policies.base.RolloutAgent`.

>>> results = run(MyAgentFactory(ckpt), ["lift_red_cube"], episodes=50, workers=2,
...               distractors=[0, 3], out="runs/sir/results.jsonl")   # doctest: +SKIP
>>> results.success_rate(), results.per_task()                       # doctest: +SKIP

Each episode resets a reused environment (one per task and distractor count in each
worker) with a fixed evaluation seed, asks the agent for an action chunk, executes the whole
chunk open loop (stopping early on success or at the horizon), renders one observation and
plans again. Rendering happens once per plan and never between plans.

Every finished episode is appended to a JSONL file as one flushed and fsynced line (keys:
the ``REC_*`` constants of :mod:`sir_pyg.constants`), so a killed run loses no finished
episode; re-running with the same ``out`` skips the episodes already there and drops a
truncated last line (with a warning). A valid file is what ``sir-explain`` reads
(:func:`sir_pyg.explain.records.scan_jsonl` decides for both): a record that would break
that is refused before it is written, and any other bad line (bytes that are not UTF-8,
invalid JSON, a bad value, a repeated episode) stops a resume naming the file and line,
unless ``drop_invalid_lines=True`` moves such lines to ``<out>.rejected`` and runs their
episodes again. Failures end an episode and are recorded in
``failure``: ``"nan_action"`` (NaN/inf in a chunk), ``"mujoco_instability: <msg>"`` (MuJoCo
raised, or flagged a bad qpos/qvel/qacc), ``"exception: <type>: <msg>"`` (the agent or the
environment raised), ``"worker_crash: <msg>"`` (the worker process died twice on the
episode: it is restarted and the episode retried once).

Default horizons per family (:data:`DEFAULT_HORIZONS`, control steps at 20 Hz) are 3-4
times the scripted experts' episode lengths (measured over 8 episodes of 2 tasks per
family: lift 39-98 steps, stack 69-83, place 72-92, topple 28-42), leaving a slower or
retrying policy room: ``lift`` 200, ``stack`` 300, ``place`` 300, ``topple`` 150.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import pickle
import re
import shutil
import signal
import sys
import time
import traceback
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sir_pyg.constants import (
    FAILURE_EXCEPTION,
    FAILURE_MUJOCO,
    FAILURE_NAN_ACTION,
    FAILURE_WORKER_CRASH,
    REC_DISTRACTOR_NAMES,
    REC_DISTRACTORS,
    REC_EPISODE_ID,
    REC_FAILURE,
    REC_FAMILY,
    REC_INSTRUCTION,
    REC_MODEL,
    REC_PLAN_FRAME,
    REC_PLAN_STEP,
    REC_PLAN_VIEWS,
    REC_PLANS,
    REC_RELEVANT,
    REC_SEED,
    REC_STEPS,
    REC_SUCCESS,
    REC_TASK,
    REC_TRAIN_SEED,
    REC_WALL_TIME,
)
from sir_pyg.envs.collect import COLLECTION_SEED_OFFSET
from sir_pyg.envs.make_env import DEFAULT_CAMERAS, ensure_gl_backend
from sir_pyg.envs.scene import DISTRACTOR_OBJECTS
from sir_pyg.envs.tasks import FAMILIES, TASKS, get_task, resolve_tasks
from sir_pyg.processes import no_full_gc

if TYPE_CHECKING:
    from sir_pyg.data.observation import Observation
    from sir_pyg.envs.make_env import TabletopTask
    from sir_pyg.explain.records import EpisodeKey, JsonlScan
    from sir_pyg.policies.base import RolloutAgent

#: Episode horizon (control steps) per task family; see the module docstring.
DEFAULT_HORIZONS: dict[str, int] = {"lift": 200, "stack": 300, "place": 300, "topple": 150}
#: Evaluation seeds must lie below this (collection seeds start here).
MAX_EVAL_SEED = COLLECTION_SEED_OFFSET
#: The keys of one JSONL record, in file order.
RECORD_KEYS: tuple[str, ...] = (
    REC_EPISODE_ID,
    REC_MODEL,
    REC_TRAIN_SEED,
    REC_TASK,
    REC_FAMILY,
    REC_INSTRUCTION,
    REC_SEED,
    REC_DISTRACTORS,
    REC_DISTRACTOR_NAMES,
    REC_RELEVANT,
    REC_SUCCESS,
    REC_STEPS,
    REC_WALL_TIME,
    REC_FAILURE,
    REC_PLANS,
)
#: Environments kept open per process (least recently used ones are closed). One: jobs come
#: grouped by environment, and each robosuite env with an offscreen renderer holds about
#: 0.5 GB that closing it does not all return (measured: a process that kept the five lift
#: tasks' envs grew to 3.4 GB, one that closes on switching stays near 1.7 GB); re-making an
#: env costs ~2.6 s per task and run.
ENV_CACHE_SIZE = 1
#: How often a worker may die outside an episode (start-up) before the run gives up.
MAX_STARTUP_FAILURES = 3

_INSTABILITY_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC", "mjWARN_BADCTRL")
_INSTABILITY_WORDS = ("unstable", "instabil", "qacc", "qvel", "qpos", "nan", "inf")


def episode_id(model: str, train_seed: int | None, task: str, seed: int, distractors: int) -> str:
    """The record id ``"<model>|<train_seed>|<task>|<seed>|<distractors>"``."""
    return f"{model}|{train_seed}|{task}|{seed}|{distractors}"


def frame_dir_name(ep_id: str) -> str:
    """The folder name (under ``frames/``) of an episode's PNGs: unsafe characters → ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", ep_id)


# --- jobs and configuration -----------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run.

    Attributes:
        task: task id.
        seed: evaluation seed.
        distractors: number of distractor objects.
        horizon: control steps at most.
    """

    task: str
    seed: int
    distractors: int
    horizon: int

    @property
    def env_key(self) -> tuple[str, int, int]:
        """Which cached environment runs this job."""
        return self.task, self.distractors, self.horizon


@dataclass(frozen=True)
class _Config:
    """What every worker needs besides the agent (picklable)."""

    model: str
    train_seed: int | None
    cameras: tuple[str, ...]
    image_size: int
    save_frames: bool
    out_dir: str | None

    def episode_id(self, job: EpisodeJob) -> str:
        return episode_id(self.model, self.train_seed, job.task, job.seed, job.distractors)


def _base_record(cfg: _Config, job: EpisodeJob) -> dict[str, Any]:
    """A record with the episode's static fields filled and the outcome empty."""
    spec = get_task(job.task)
    return {
        REC_EPISODE_ID: cfg.episode_id(job),
        REC_MODEL: cfg.model,
        REC_TRAIN_SEED: cfg.train_seed,
        REC_TASK: job.task,
        REC_FAMILY: spec.family,
        REC_INSTRUCTION: spec.instruction,
        REC_SEED: job.seed,
        REC_DISTRACTORS: job.distractors,
        REC_DISTRACTOR_NAMES: [o.name for o in DISTRACTOR_OBJECTS[: job.distractors]],
        REC_RELEVANT: sorted(spec.relevant),
        REC_SUCCESS: False,
        REC_STEPS: 0,
        REC_WALL_TIME: 0.0,
        REC_FAILURE: None,
        REC_PLANS: [],
    }


# --- environments -----------------------------------------------------------------------------


class MujocoInstabilityError(RuntimeError):
    """MuJoCo flagged a bad state (NaN/inf/huge qpos, qvel or qacc) during a step."""


class EnvPool:
    """Open environments by ``(task, distractors, horizon)``, least recently used closed first.

    Args:
        cameras: cameras of every observation.
        image_size: square image side.
        capacity: environments kept open. (default: :data:`ENV_CACHE_SIZE`)
    """

    def __init__(
        self, cameras: Sequence[str], image_size: int, capacity: int = ENV_CACHE_SIZE
    ) -> None:
        self.cameras = tuple(cameras)
        self.image_size = int(image_size)
        self.capacity = int(capacity)
        self._envs: OrderedDict[tuple[str, int, int], TabletopTask] = OrderedDict()

    def get(self, key: tuple[str, int, int]) -> TabletopTask:
        """The environment of ``key`` (made on first use, ~2.6 s)."""
        if key in self._envs:
            self._envs.move_to_end(key)
            return self._envs[key]
        from sir_pyg.envs.make_env import make_env

        # Free the evicted env's memory before the new env allocates its own.
        while self._envs and len(self._envs) >= self.capacity:
            _, old = self._envs.popitem(last=False)
            old.close()
        task, distractors, horizon = key
        env = make_env(
            task,
            seed=0,
            distractors=distractors,
            cameras=self.cameras,
            image_size=self.image_size,
            render=True,
            horizon=horizon,
        )
        self._envs[key] = env
        return env

    def discard(self, key: tuple[str, int, int]) -> None:
        """Close and forget one environment (after an instability)."""
        env = self._envs.pop(key, None)
        if env is not None:
            with contextlib.suppress(Exception):  # a broken sim may fail to close
                env.close()

    def close(self) -> None:
        """Close every environment."""
        for key in list(self._envs):
            self.discard(key)

    def __len__(self) -> int:
        return len(self._envs)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(cameras={list(self.cameras)}, image_size={self.image_size}, "
            f"open={list(self._envs)})"
        )


# In-process runs (``workers=1``) keep their environments between calls of :func:`run`.
_LOCAL_POOLS: dict[tuple[tuple[str, ...], int], EnvPool] = {}


def _local_pool(cameras: tuple[str, ...], image_size: int) -> EnvPool:
    key = (cameras, image_size)
    if key not in _LOCAL_POOLS:
        _LOCAL_POOLS[key] = EnvPool(cameras, image_size)
    return _LOCAL_POOLS[key]


def close_envs() -> None:
    """Close the environments that in-process runs keep open between :func:`run` calls."""
    for pool in _LOCAL_POOLS.values():
        pool.close()
    _LOCAL_POOLS.clear()


def _warning_counts(env: TabletopTask) -> list[int]:
    import mujoco

    data = env.env.sim.data._data
    return [
        int(data.warning[int(getattr(mujoco.mjtWarning, w))].number) for w in _INSTABILITY_WARNINGS
    ]


def _checked_step(env: TabletopTask, action: np.ndarray) -> tuple[bool, bool]:
    """One physics-only step: ``(success, done)``; raises :class:`MujocoInstabilityError`."""
    import mujoco

    before = _warning_counts(env)
    try:
        _, _, done, info = env.step(action, observe=False)
    except Exception as err:
        text = f"{type(err).__name__} {err}".lower()
        if type(err).__module__.startswith("mujoco") or any(w in text for w in _INSTABILITY_WORDS):
            raise MujocoInstabilityError(f"{type(err).__name__}: {err}") from err
        raise
    after = _warning_counts(env)
    for name, b, a in zip(_INSTABILITY_WARNINGS, before, after, strict=True):
        if a > b:
            kind = getattr(mujoco.mjtWarning, name)
            info_i = int(env.env.sim.data._data.warning[int(kind)].lastinfo)
            raise MujocoInstabilityError(mujoco.mju_warningText(kind, info_i).strip())
    data = env.env.sim.data._data
    if not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
        raise MujocoInstabilityError("non-finite qpos/qvel after a step")
    return bool(info["success"]), bool(done)


# --- one episode ------------------------------------------------------------------------------


def _exception_text(err: BaseException) -> str:
    msg = str(err).strip().splitlines()
    return f"{type(err).__name__}: {msg[0] if msg else ''}".rstrip(": ")


def _save_frame(cfg: _Config, ep_id: str, step: int, obs: Observation) -> str:
    """Write the first camera's RGB as PNG; its path relative to the output folder."""
    from PIL import Image

    assert cfg.out_dir is not None
    rel = f"frames/{frame_dir_name(ep_id)}/{step}.png"
    path = Path(cfg.out_dir) / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = next(iter(obs.cameras.values())).rgb
    Image.fromarray(np.ascontiguousarray(rgb)).save(path)
    return rel


def _as_chunk(chunk: Any, action_dim: int) -> np.ndarray:
    arr = np.asarray(chunk, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == action_dim:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] != action_dim:
        raise ValueError(
            f"agent.plan returned an action chunk of shape {tuple(arr.shape)}; expected "
            f"[T >= 1, {action_dim}]"
        )
    return arr


def run_episode(agent: RolloutAgent, pool: EnvPool, job: EpisodeJob, cfg: _Config) -> dict:
    """Run one episode and return its record (never raises for agent or physics failures).

    Raises:
        Exception: only when the environment cannot be made (e.g. no GL backend).
    """
    record = _base_record(cfg, job)
    t0 = time.perf_counter()
    try:
        agent.reset()
    except Exception as err:
        failure: str | None = f"{FAILURE_EXCEPTION}: {_exception_text(err)}"
        return _finish(record, False, 0, failure, t0)
    t_env = time.perf_counter()
    env = pool.get(job.env_key)  # not the episode's fault when this fails: propagate
    t0 += time.perf_counter() - t_env  # wall time excludes making the environment
    steps, success, done, failure = 0, False, False, None
    # No full garbage collection (~0.25 s) in the middle of the control loop: it makes
    # and drops many small objects (graphs, records), freed by reference counting; a
    # full collection runs as usual between episodes.
    try:
        with no_full_gc():
            obs = env.reset(seed=job.seed, observe=True)
            while not (done or success) and steps < job.horizon:
                assert obs is not None
                chunk, views = agent.plan(obs)
                plan: dict[str, Any] = {
                    REC_PLAN_STEP: steps,
                    REC_PLAN_VIEWS: {str(v): sub.to_json() for v, sub in views.items()},
                }
                if cfg.save_frames and cfg.out_dir is not None:
                    plan[REC_PLAN_FRAME] = _save_frame(cfg, record[REC_EPISODE_ID], steps, obs)
                record[REC_PLANS].append(plan)
                actions = _as_chunk(chunk, env.action_dim)
                if not np.isfinite(actions).all():
                    failure = FAILURE_NAN_ACTION
                    break
                for action in actions:
                    success, done = _checked_step(env, action)
                    steps += 1
                    if success or done or steps >= job.horizon:
                        break
                if not (done or success) and steps < job.horizon:
                    obs = env.observation()  # the one render per plan
    except MujocoInstabilityError as err:
        failure = f"{FAILURE_MUJOCO}: {err}"
        pool.discard(job.env_key)
    except Exception as err:  # any agent/env error is the episode's outcome
        failure = f"{FAILURE_EXCEPTION}: {_exception_text(err)}"
    return _finish(record, success, steps, failure, t0)


def _finish(
    record: dict[str, Any], success: bool, steps: int, failure: str | None, t0: float
) -> dict[str, Any]:
    record[REC_SUCCESS] = bool(success) and failure is None
    record[REC_STEPS] = steps
    record[REC_FAILURE] = failure
    record[REC_WALL_TIME] = time.perf_counter() - t0
    return record


def _check_agent(agent: Any) -> None:
    for name in ("reset", "plan"):
        if not callable(getattr(agent, name, None)):
            raise TypeError(
                f"agent_factory() returned {type(agent).__name__}, which has no {name}(); "
                "a RolloutAgent needs reset() and plan(obs)"
            )


# --- worker processes -------------------------------------------------------------------------


def _worker_main(conn: mpc.Connection, cfg: _Config, threads: int) -> None:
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
        ensure_gl_backend()
        agent = pickle.loads(factory)()
        _check_agent(agent)
        if "torch" in sys.modules and not user_threads:
            sys.modules["torch"].set_num_threads(threads)
        pool = EnvPool(cfg.cameras, cfg.image_size)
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

    def __init__(self, n: int, factory: bytes, cfg: _Config) -> None:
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


def _run_processes(
    jobs: list[EpisodeJob], factory: bytes, cfg: _Config, workers: int
) -> Iterator[dict[str, Any]]:
    """Records of ``jobs`` (in completion order) from ``workers`` spawned processes."""
    pending = list(jobs)
    crashes: dict[EpisodeJob, list[str]] = {}
    pool = _WorkerPool(min(workers, len(jobs)), factory, cfg)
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
                        record = _base_record(cfg, job)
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


def _run_local(
    jobs: list[EpisodeJob], factory: Callable[[], RolloutAgent], cfg: _Config
) -> Iterator[dict[str, Any]]:
    ensure_gl_backend()
    agent = factory()
    _check_agent(agent)
    pool = _local_pool(cfg.cameras, cfg.image_size)
    for job in jobs:
        yield run_episode(agent, pool, job, cfg)


# --- results ----------------------------------------------------------------------------------


# The record schema and the one definition of a valid file live in sir_pyg.explain.records
# (sir-explain reads these files). It is imported where used, not at module level: spawned
# workers import this module, and the sir_pyg.explain package pulls in matplotlib (~0.6 s).


def rejected_path(path: str | os.PathLike[str]) -> Path:
    """Where ``drop_invalid_lines`` moves a results file's invalid lines: ``<file>.rejected``."""
    p = Path(path)
    return p.with_name(p.name + ".rejected")


def _scan(path: Path) -> JsonlScan:
    from sir_pyg.explain.records import scan_jsonl

    return scan_jsonl(path)


def _scan_keys(scan: JsonlScan) -> set[EpisodeKey]:
    from sir_pyg.explain.records import episode_key

    return {episode_key(ln.record) for ln in scan.valid if ln.record is not None}


def read_jsonl(path: str | os.PathLike[str]) -> tuple[list[dict[str, Any]], int]:
    """The records of a results file and the byte length of its valid part.

    Valid means what ``sir-explain`` accepts (:func:`sir_pyg.explain.records.scan_jsonl`).
    An unterminated last line that is not valid JSON (a run killed mid-write) is dropped
    with a :class:`UserWarning` and not counted in the valid part.

    Raises:
        sir_pyg.explain.records.RecordError: (a ``ValueError``) the file cannot be read, or
            a bad line other than an interrupted last one: bytes that are not UTF-8 (with
            their byte offset), invalid JSON, a missing or ill-typed key, an episode that
            occurs twice (both lines named); the message names the file and line.
    """
    scan = _scan(Path(path))
    scan.raise_invalid()
    scan.warn_interrupted(stacklevel=2)
    return [dict(ln.obj) for ln in scan.valid if ln.obj is not None], scan.valid_end


def _drop_invalid(scan: JsonlScan) -> int:
    """Append the invalid lines to ``<file>.rejected``, then rewrite the file without them.

    The side file is fsynced before the results file is replaced, so a kill in between
    leaves the lines in both places (a later drop appends them again), never in neither.
    The new file is written next to the old one and moved over it with ``os.replace``, so
    the results file is always either the old or the new one, never a half-written one.
    Returns the new file's size.
    """
    path = scan.path
    bad = scan.invalid
    side = rejected_path(path)
    with open(side, "ab") as f:
        for ln in bad:
            f.write(ln.raw + b"\n")
        f.flush()
        os.fsync(f.fileno())
    keep = b"".join(ln.raw + b"\n" for ln in scan.valid)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(keep)
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(OSError):
            shutil.copymode(path, tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable (POSIX)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    numbers = ", ".join(str(ln.number) for ln in bad)
    warnings.warn(
        f"{path}: moved {len(bad)} invalid line(s) (line {numbers}) to {side}; episodes "
        f"left without a valid line run again. First: {bad[0].error}",
        stacklevel=4,
    )
    return len(keep)


def _read_for_append(
    path: Path, drop_invalid_lines: bool, caller: str
) -> tuple[list[dict[str, Any]], int, set[EpisodeKey]]:
    """A results file about to be appended to: its records, the byte length to keep and
    its episode keys; invalid lines raise, or with ``drop_invalid_lines`` are moved out."""
    scan = _scan(path)
    scan.warn_interrupted(stacklevel=3)
    valid_end = scan.valid_end
    if scan.invalid:
        if not drop_invalid_lines:
            scan.raise_invalid(
                f"; {caller}(..., drop_invalid_lines=True) moves the invalid lines to "
                f"{rejected_path(path)} and runs their episodes again"
            )
        valid_end = _drop_invalid(scan)
    records = [dict(ln.obj) for ln in scan.valid if ln.obj is not None]
    return records, valid_end, _scan_keys(scan)


class _JsonlWriter:
    """Appends records as flushed, fsynced lines; cuts a truncated tail off first.

    Every line is checked with the readers' validation before it is written, and an
    episode already in the file (``keys``) is refused: the file stays one that
    :func:`read_jsonl` and ``sir-explain`` accept.
    """

    def __init__(self, path: Path, valid_end: int, keys: set[EpisodeKey] | None = None) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() and path.stat().st_size > valid_end:
            os.truncate(path, valid_end)
        self.path = path
        self.keys: set[EpisodeKey] = set() if keys is None else set(keys)
        self._f = open(path, "ab")  # noqa: SIM115 - closed in close()
        if valid_end > 0:
            with open(path, "rb") as f:
                f.seek(valid_end - 1)
                if f.read(1) != b"\n":
                    self._f.write(b"\n")

    def encode(self, record: Any) -> tuple[bytes, EpisodeKey]:
        """The record's line and episode key.

        Raises:
            RecordError: a record the readers would refuse (a missing key, an ill-typed or
                non-finite value), named by its episode id.
        """
        from sir_pyg.explain.records import RecordError, episode_key, parse_record

        ep = record.get(REC_EPISODE_ID) if isinstance(record, dict) else None
        where = f"{self.path}: record of episode {ep!r} (not written)"
        if not isinstance(record, dict):
            raise RecordError(f"{where}: expected a dict, got {type(record).__name__}")
        missing = [k for k in RECORD_KEYS if k not in record]
        if missing:
            raise RecordError(f"{where}: rollout record lacks key(s) {missing}")
        try:
            line = json.dumps({k: record[k] for k in RECORD_KEYS})
        except (TypeError, ValueError) as err:
            raise RecordError(f"{where}: not JSON-serializable: {err}") from err
        # Parsed back from its JSON text: what a reader will see (NaN, for one, survives
        # json.dumps but no reader accepts it).
        return line.encode() + b"\n", episode_key(parse_record(json.loads(line), where=where))

    def write(self, record: dict[str, Any]) -> None:
        line, key = self.encode(record)
        self.write_line(line, key)

    def write_line(self, line: bytes, key: EpisodeKey) -> None:
        if key in self.keys:
            from sir_pyg.explain.records import RecordError

            raise RecordError(
                f"{self.path}: episode {key[2]!r} of model {key[0]!r} (train seed {key[1]}) "
                "is already in the file (not written again)"
            )
        self._f.write(line)
        self._f.flush()
        os.fsync(self._f.fileno())
        self.keys.add(key)

    def close(self) -> None:
        self._f.close()


def write_jsonl(
    path: str | os.PathLike[str],
    records: Iterable[dict[str, Any]],
    drop_invalid_lines: bool = False,
) -> list[dict[str, Any]]:
    """Append ``records`` to a results file, skipping episodes already in it.

    Used by the Lightning callback (rank 0 writes what all ranks ran). An episode is its
    (model, training seed, episode id), as for the readers.

    Args:
        path: the JSONL file (created if missing).
        records: the records to append.
        drop_invalid_lines: move invalid lines of the existing file to
            ``<file>.rejected`` instead of raising (see :func:`run`). (default: ``False``)

    Returns:
        The records written.

    Raises:
        sir_pyg.explain.records.RecordError: an invalid existing line (see
            :func:`read_jsonl`; without ``drop_invalid_lines``), or a record the readers
            would refuse (nothing after it is written).
    """
    p = Path(path)
    existing_keys: set[EpisodeKey] = set()
    valid_end = 0
    if p.exists():
        _, valid_end, existing_keys = _read_for_append(p, drop_invalid_lines, "write_jsonl")
    writer = _JsonlWriter(p, valid_end, existing_keys)
    written = []
    try:
        for rec in records:
            line, key = writer.encode(rec)
            if key not in writer.keys:
                writer.write_line(line, key)
                written.append(rec)
    finally:
        writer.close()
    return written


@dataclass
class RolloutResults:
    """Episode records of one or more runs (dicts with the keys :data:`RECORD_KEYS`).

    Attributes:
        records: one dict per episode.
        path: the JSONL file they came from / were written to, if any.
    """

    records: list[dict[str, Any]] = field(default_factory=list)
    path: Path | None = None

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RolloutResults:
        """Read a results JSONL (see :func:`read_jsonl` for what is tolerated).

        Raises:
            FileNotFoundError: no such file.
            sir_pyg.explain.records.RecordError: (a ``ValueError``) an invalid line other
                than an interrupted last one (see :func:`read_jsonl`).
        """
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"no rollout results file {p}")
        return cls(read_jsonl(p)[0], p)

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self.records)

    def select(
        self,
        task: str | None = None,
        distractors: int | None = None,
        model: str | None = None,
        train_seed: int | None = None,
    ) -> RolloutResults:
        """The records matching every given field."""
        want = {
            REC_TASK: task,
            REC_DISTRACTORS: distractors,
            REC_MODEL: model,
            REC_TRAIN_SEED: train_seed,
        }
        keep = [r for r in self.records if all(v is None or r[k] == v for k, v in want.items())]
        return RolloutResults(keep, self.path)

    def success_rate(self, task: str | None = None, distractors: int | None = None) -> float:
        """Fraction of successful episodes (NaN when none match)."""
        recs = self.select(task=task, distractors=distractors).records
        if not recs:
            return math.nan
        return sum(bool(r[REC_SUCCESS]) for r in recs) / len(recs)

    @property
    def tasks(self) -> list[str]:
        """Task ids in order of first appearance."""
        return list(dict.fromkeys(r[REC_TASK] for r in self.records))

    def per_task(self, distractors: int | None = None) -> dict[str, float]:
        """Success rate per task."""
        return {t: self.success_rate(t, distractors) for t in self.tasks}

    def failures(self) -> dict[str, int]:
        """How many episodes ended with each failure kind (the reason's prefix)."""
        out: dict[str, int] = {}
        for r in self.records:
            if r[REC_FAILURE]:
                kind = str(r[REC_FAILURE]).split(":", 1)[0]
                out[kind] = out.get(kind, 0) + 1
        return out

    def by_id(self) -> dict[str, dict[str, Any]]:
        """Records by episode id."""
        return {r[REC_EPISODE_ID]: r for r in self.records}

    def __repr__(self) -> str:
        rate = self.success_rate()
        return (
            f"{type(self).__name__}(episodes={len(self)}, tasks={len(self.tasks)}, "
            f"success={rate:.3f}, path={str(self.path) if self.path else None})"
        )


# --- argument checks --------------------------------------------------------------------------


def resolve_horizons(tasks: Sequence[str], horizons: Mapping[str, int] | None) -> dict[str, int]:
    """Horizon per task: a task id in ``horizons`` first, then its family, then the default.

    Raises:
        ValueError: a key that is neither a task id nor a family, or a horizon < 1.
    """
    given = dict(horizons or {})
    bad = [k for k in given if k not in TASKS and k not in FAMILIES]
    if bad:
        raise ValueError(
            f"horizons: unknown key(s) {bad}; use task ids or families {sorted(FAMILIES)}"
        )
    for k, v in given.items():
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"horizons[{k!r}] must be an integer >= 1, got {v!r}")
    out = {}
    for t in tasks:
        fam = get_task(t).family
        out[t] = int(given.get(t, given.get(fam, DEFAULT_HORIZONS.get(fam, 300))))
    return out


def resolve_seeds(episodes: int, seeds: Sequence[int] | None) -> list[int]:
    """The evaluation seeds: ``range(episodes)`` or ``seeds`` checked.

    Raises:
        ValueError: ``episodes < 1``, a count mismatch, repeated seeds, or a seed outside
            ``[0, MAX_EVAL_SEED)`` (collection seeds start at ``MAX_EVAL_SEED``).
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int | np.integer) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    out = list(range(episodes)) if seeds is None else list(seeds)
    if len(out) != episodes:
        raise ValueError(f"seeds has {len(out)} entries but episodes={episodes}")
    for s in out:
        if isinstance(s, bool) or not isinstance(s, int | np.integer):
            raise ValueError(f"seeds must be integers, got {s!r}")
        if not 0 <= s < MAX_EVAL_SEED:
            raise ValueError(
                f"evaluation seed {s} is outside [0, {MAX_EVAL_SEED}): seeds >= {MAX_EVAL_SEED} "
                "are demo-collection seeds (sir_pyg.envs.collect.episode_seed), and evaluating "
                "on them would test on training scenes"
            )
    if len(set(out)) != len(out):
        raise ValueError(f"seeds must be distinct, got {out}")
    return [int(s) for s in out]


def resolve_distractors(distractors: int | Sequence[int]) -> list[int]:
    """Distractor counts as a list without repeats.

    Raises:
        ValueError: no count, or a count outside ``0..len(DISTRACTOR_OBJECTS)``.
    """
    counts = [distractors] if isinstance(distractors, int | np.integer) else list(distractors)
    if not counts:
        raise ValueError("distractors: give at least one count")
    for d in counts:
        if isinstance(d, bool) or not isinstance(d, int | np.integer):
            raise ValueError(f"distractors must be integers, got {d!r}")
        if not 0 <= d <= len(DISTRACTOR_OBJECTS):
            raise ValueError(f"distractors must be in 0..{len(DISTRACTOR_OBJECTS)}, got {d}")
    return list(dict.fromkeys(int(d) for d in counts))


def _progress(total: int, initial: int, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(
        total=total,
        initial=initial,
        desc="rollouts",
        unit="ep",
        disable=not enabled,
        file=sys.stderr,
        dynamic_ncols=True,
    )


# --- driver -----------------------------------------------------------------------------------


def run(
    agent_factory: Callable[[], RolloutAgent],
    tasks: str | Sequence[str],
    episodes: int,
    seeds: Sequence[int] | None = None,
    distractors: int | Sequence[int] = 0,
    workers: int = 1,
    out: str | os.PathLike[str] | None = None,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    image_size: int = 128,
    horizons: Mapping[str, int] | None = None,
    progress: bool = True,
    model: str = "",
    train_seed: int | None = None,
    save_frames: bool = False,
    processes: bool | None = None,
    drop_invalid_lines: bool = False,
) -> RolloutResults:
    """Evaluate an agent on ``episodes`` seeded episodes of each task and distractor count.

    Args:
        agent_factory: picklable zero-argument callable returning a
            :class:`~sir_pyg.policies.base.RolloutAgent`; every worker calls it once.
        tasks: task ids, family names (``"lift"``) or ``"all"``
            (:func:`~sir_pyg.envs.tasks.resolve_tasks`).
        episodes: episodes per task and distractor count.
        seeds: the evaluation seeds (``episodes`` distinct integers in
            ``[0, 1_000_000)``, shared by every task). (default: ``range(episodes)``)
        distractors: distractor count, or a list of counts (each a separate set of
            episodes). (default: ``0``)
        workers: worker processes (``spawn``); ``1`` runs in this process. (default: ``1``)
        out: JSONL results file, appended to and resumed from: episode ids already in it
            are skipped (their settings are not compared). (default: ``None``, memory)
        cameras: cameras of the agent's observations. (default: the two fixed views)
        image_size: square image side. (default: ``128``)
        horizons: control steps per episode by task id or family, over
            :data:`DEFAULT_HORIZONS`. (default: ``None``)
        progress: tqdm bar on stderr with the running success rate. (default: ``True``)
        model: model name in the records and episode ids. (default: ``""``)
        train_seed: training seed of the model, recorded. (default: ``None``)
        save_frames: save the first camera's RGB at every plan as PNG under
            ``<out folder>/frames/`` (needs ``out``). (default: ``False``)
        processes: run episodes in worker processes even for ``workers=1`` (isolates this
            process from crashes). (default: ``workers > 1``)
        drop_invalid_lines: on resume, move the lines of ``out`` that the readers refuse
            (not UTF-8, invalid JSON, bad values, a repeated episode after its first line)
            to ``<out>.rejected``, rewrite ``out`` without them (atomically: temp file,
            then ``os.replace``) and run their episodes again; without it such a line
            raises. (default: ``False``)

    Returns:
        :class:`RolloutResults` with every requested episode (the resumed ones included),
        in the order task, distractor count, seed.

    Raises:
        ValueError: an unknown task, bad seeds (>= 1_000_000, repeated, wrong count), bad
            distractor counts, horizons, workers, or ``save_frames`` without ``out``.
        sir_pyg.explain.records.RecordError: (a ``ValueError``) ``out`` has an invalid line
            (without ``drop_invalid_lines``; the message names the file, the line and the
            flag), or an episode's record is one the readers would refuse.
        TypeError: ``agent_factory`` is not callable or not picklable (with workers).
        RuntimeError: a worker could not start the agent or the environment.
    """
    names = resolve_tasks(tasks)
    seed_list = resolve_seeds(episodes, seeds)
    counts = resolve_distractors(distractors)
    horizon_of = resolve_horizons(names, horizons)
    if isinstance(workers, bool) or not isinstance(workers, int | np.integer) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if not callable(agent_factory):
        raise TypeError(f"agent_factory must be a zero-argument callable, got {agent_factory!r}")
    if save_frames and out is None:
        raise ValueError("save_frames=True needs out (frames go next to the JSONL file)")
    cams = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    use_processes = workers > 1 if processes is None else bool(processes)
    path = Path(out) if out is not None else None
    cfg = _Config(
        model=str(model),
        train_seed=train_seed,
        cameras=cams,
        image_size=int(image_size),
        save_frames=bool(save_frames),
        out_dir=str(path.parent) if path is not None else None,
    )
    jobs = [EpisodeJob(t, s, d, horizon_of[t]) for t in names for d in counts for s in seed_list]
    order = {cfg.episode_id(j): i for i, j in enumerate(jobs)}

    existing: list[dict[str, Any]] = []
    existing_keys: set[EpisodeKey] = set()
    valid_end = 0
    if path is not None and path.exists():
        existing, valid_end, existing_keys = _read_for_append(path, drop_invalid_lines, "run")
    done = {r[REC_EPISODE_ID]: r for r in existing if r[REC_EPISODE_ID] in order}
    todo = [j for j in jobs if cfg.episode_id(j) not in done]
    results = dict(done)

    factory_bytes = b""
    if todo and use_processes:
        try:
            factory_bytes = pickle.dumps(agent_factory)
        except Exception as err:
            raise TypeError(
                f"agent_factory must be picklable to run in worker processes (spawn): {err}"
            ) from err

    writer = _JsonlWriter(path, valid_end, existing_keys) if path is not None and todo else None
    bar = _progress(len(jobs), len(done), progress)
    wins = sum(bool(r[REC_SUCCESS]) for r in done.values())
    try:
        if todo:
            stream = (
                _run_processes(todo, factory_bytes, cfg, int(workers))
                if use_processes
                else _run_local(todo, agent_factory, cfg)
            )
            for rec in stream:
                if writer is not None:
                    writer.write(rec)
                results[rec[REC_EPISODE_ID]] = rec
                wins += bool(rec[REC_SUCCESS])
                bar.update(1)
                bar.set_postfix_str(f"success {wins / len(results):.3f}")
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    ordered = sorted(results.values(), key=lambda r: order[r[REC_EPISODE_ID]])
    return RolloutResults(ordered, path)
