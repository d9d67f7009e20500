"""Collect scripted-expert demos into a robomimic-layout HDF5 file (resumable).

Each demo slot is one job for a worker process (a :class:`~sir_pyg.worker_pool.WorkerPool`;
``workers=1`` runs the jobs in this process), in two steps on the worker's one
``render=True`` env:

1. **Physics only**: the task family's scripted expert
   (:func:`sir_pyg.envs.experts.run_expert_episode`) runs without observing, recording
   every action and the flattened sim state *before* it (``get_state()``), so step ``t``'s
   observation shows the state action ``t`` was taken in. Only successful episodes are
   kept; a failed attempt is counted and the slot retried with the next attempt's seed (at
   most ``max_attempts`` times).

   ``noise`` > 0 collects DART-style data (Laskey et al., 2017): the env *executes* the
   expert's action plus Gaussian noise on the arm (position) part, clipped to ``[-1, 1]``,
   while the file stores the expert's *clean* action at each visited state as the label.
   The demos thus show how the expert recovers from perturbed states without teaching the
   policy the noise. Each demo's ``ep_meta`` records ``noise`` and
   ``action_labels: "expert"``; the executed actions are not stored (the states are, and
   rendering uses only those).
2. **Re-render**: every saved state of the successful episode is restored
   (``reset(seed)`` then ``set_state`` and ``observation()``), so no failed attempt and no
   expert step pays for rendering.

Results come back to the parent in slot order; it alone writes, one complete and flushed
demo at a time (:class:`~sir_pyg.data.hdf5.DemoWriter`): a killed run keeps every finished
demo. A slot whose worker process dies (or runs past ``slot_timeout``) is run again once in
a new worker, then left empty and listed in the report (a re-run retries it). Both cores
work from the first slot on, and a worker keeps only the env of its current task (a free
worker prefers a slot of the task it has the env of): each robosuite env with an offscreen
renderer holds about 0.5 GB, so keeping one per task would multiply a worker's memory by
the number of tasks; the parent holds no env at all. The physics of a
``render=True`` env is the same, bit for bit, as that of a ``render=False`` one (tested),
and as fast when nothing is observed.

Seeds: demo slot ``episode`` (``0 .. demos_per_task-1``) of ``task`` uses
:func:`episode_seed` ``(task, episode, attempt, seed)``, a hash of the four numbers mapped
into ``[COLLECTION_SEED_OFFSET, 2**31)``. Evaluation uses seeds below
:data:`COLLECTION_SEED_OFFSET` (``1_000_000``), so training demos never share an initial
scene with an evaluation episode, and a slot always yields the same demo whatever the task
list or the order of collection.

Resuming: each demo's ``ep_meta`` carries ``task``, ``episode``, ``attempt`` and ``seed``. On
start the file's ``(task, episode)`` pairs are read and skipped; re-running the same command
continues where a killed run stopped (or adds slots when ``demos_per_task`` grows).

CLI::

    python -m sir_pyg.envs.collect --out data/demos.hdf5 \\
        --tasks lift_red_cube lift_blue_cylinder --demos-per-task 5 --workers 2
    python -m sir_pyg.envs.collect --out data/demos.hdf5          # the default dataset:
        # every task × CLI_DEFAULT_DEMOS_PER_TASK (6) = 126 demos, ~8 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from sir_pyg.data.hdf5 import DemoReader, DemoWriter
from sir_pyg.data.observation import Observation
from sir_pyg.debug import debug_requested
from sir_pyg.envs.make_env import CAMERAS, DEFAULT_CAMERAS, TabletopTask, ensure_gl_backend
from sir_pyg.envs.tasks import FAMILIES, TASKS, resolve_tasks
from sir_pyg.processes import die_with_parent
from sir_pyg.progress import progress_bar
from sir_pyg.worker_pool import Outcome, WorkerPool, WorkerStartupError

__all__ = [
    "COLLECTION_SEED_OFFSET",
    "COLLECTOR",
    "CollectionReport",
    "Episode",
    "TaskCounts",
    "check_collection_settings",
    "collect",
    "collect_in_subprocess",
    "episode_seed",
    "main",
    "resolve_tasks",
]

#: Collection seeds are ``>=`` this; evaluation episodes use seeds below it.
COLLECTION_SEED_OFFSET = 1_000_000
#: ``env_args["env_name"]`` of files written here.
ENV_NAME = "sir_pyg_tabletop"
#: Default demos per task of the CLI. The CLI's default task list is every task (21), so the
#: default dataset is 21 × 6 = 126 demos at 128² with two cameras: about 8 minutes on 2 idle
#: cores with 2 workers. Measured on every task × 2 demos while other jobs loaded the 2 cores
#: (load ~6): 336 s wall, 50 s main-process + 241 s worker CPU = 6.9 CPU-s per demo, i.e.
#: ≈ 15.8 demos/min on 2 idle cores (the lift-only benchmark measured 20.6 with shorter
#: episodes). Raise it with ``--demos-per-task``.
CLI_DEFAULT_DEMOS_PER_TASK = 6
#: Default of ``slot_timeout``: seconds a collection worker may spend on one demo slot
#: before it counts as hung. A slot is at most ``max_attempts`` (5) expert episodes of 200
#: physics-only steps plus re-rendering one episode, and the first slot of a task also
#: makes its env; that is about 7 CPU-seconds per written demo (above) and well under a
#: minute with every attempt failing on a loaded machine. Ten minutes leaves a >10× margin
#: for slower machines; it exists to end a hang, not to bound a slow slot.
SLOT_TIMEOUT_S = 600.0


def episode_seed(task: str, episode: int, attempt: int = 0, seed: int = 0) -> int:
    """The reset/noise seed of attempt ``attempt`` at demo slot ``episode`` of ``task``.

    Deterministic in its arguments, independent of the task list, and in
    ``[COLLECTION_SEED_OFFSET, 2**31)`` (disjoint from evaluation seeds below the offset).
    """
    if min(episode, attempt, seed) < 0:
        raise ValueError(f"episode, attempt and seed must be >= 0, got {episode, attempt, seed}")
    ss = np.random.SeedSequence([seed, zlib.crc32(task.encode()), episode, attempt])
    word = int(ss.generate_state(1, np.uint32)[0])
    return COLLECTION_SEED_OFFSET + word % (2**31 - COLLECTION_SEED_OFFSET)


@dataclass
class Episode:
    """One successful physics-only expert episode (``T`` steps).

    Attributes:
        task: task id.
        episode: demo slot index within the task.
        attempt: which attempt at the slot succeeded.
        seed: the ``reset``/expert-noise seed.
        actions: ``[T, Da]`` actions.
        states: ``[T, S]`` flattened sim states, ``states[t]`` taken before ``actions[t]``.
    """

    task: str
    episode: int
    attempt: int
    seed: int
    actions: np.ndarray
    states: np.ndarray


@dataclass
class TaskCounts:
    """Per-task outcome of one :func:`collect` run.

    Attributes:
        written: demos written by this run.
        failed: failed expert attempts (not written).
        skipped: slots already in the file (from an earlier run).
        missing: slots that failed ``max_attempts`` times and stay empty.
    """

    written: int = 0
    failed: int = 0
    skipped: int = 0
    missing: int = 0


@dataclass
class CollectionReport:
    """What :func:`collect` did; ``str(report)`` is a table.

    Attributes:
        out: the HDF5 file.
        tasks: task id → :class:`TaskCounts`.
        wall_time_s: total seconds.
        physics_time_s: worker seconds in expert rollouts (summed over the workers).
        render_time_s: worker seconds re-rendering the successful episodes (summed).
        workers: collection processes.
        worker_failures: ``"<task> slot <episode>"`` → why that slot stays empty: its
            worker process died (or ran past ``slot_timeout``) on both attempts, e.g.
            ``"worker process died twice (killed by signal SIGKILL; exit code 3)"``. Such
            slots count as missing; running the collection again retries them.
    """

    out: Path
    tasks: dict[str, TaskCounts] = field(default_factory=dict)
    wall_time_s: float = 0.0
    physics_time_s: float = 0.0
    render_time_s: float = 0.0
    workers: int = 1
    worker_failures: dict[str, str] = field(default_factory=dict)

    @property
    def written(self) -> int:
        return sum(c.written for c in self.tasks.values())

    @property
    def failed(self) -> int:
        return sum(c.failed for c in self.tasks.values())

    @property
    def skipped(self) -> int:
        return sum(c.skipped for c in self.tasks.values())

    @property
    def missing(self) -> int:
        return sum(c.missing for c in self.tasks.values())

    @property
    def demos_per_minute(self) -> float:
        """Demos written per minute of wall time."""
        return 60.0 * self.written / self.wall_time_s if self.wall_time_s > 0 else 0.0

    def format_table(self) -> str:
        """A plain-text table: one row per task, then the totals and timings."""
        width = max([len("task"), len("total"), *(len(t) for t in self.tasks)])
        head = f"{'task':<{width}}  {'written':>7}  {'failed':>6}  {'skipped':>7}  {'missing':>7}"
        lines = [head, "-" * len(head)]
        rows = [*self.tasks.items(), ("total", self._totals())]
        for i, (name, cnt) in enumerate(rows):
            if i == len(rows) - 1:
                lines.append("-" * len(head))
            lines.append(
                f"{name:<{width}}  {cnt.written:>7}  {cnt.failed:>6}  {cnt.skipped:>7}  "
                f"{cnt.missing:>7}"
            )
        lines.append(
            f"{self.out}: wall {self.wall_time_s:.1f} s, {self.workers} worker(s) (expert "
            f"rollouts {self.physics_time_s:.1f} s, rendering {self.render_time_s:.1f} s, "
            f"summed over the workers), {self.demos_per_minute:.1f} demos/min"
        )
        lines += [f"{slot}: {why}" for slot, why in self.worker_failures.items()]
        return "\n".join(lines)

    def _totals(self) -> TaskCounts:
        return TaskCounts(self.written, self.failed, self.skipped, self.missing)

    def __str__(self) -> str:
        return self.format_table()


# --- step 1 of a slot: physics-only expert rollouts -----------------------------------------


#: ``ep_meta["collector"]`` of the demos this module writes, and its CLI's module (not
#: ``__name__``: that is ``"__main__"`` under ``python -m``).
COLLECTOR = "sir_pyg.envs.collect"

#: ``ep_meta["action_labels"]`` of demos whose stored actions are the expert's clean actions
#: (executed with ``noise`` added when ``noise`` > 0).
ACTION_LABELS = "expert"


class _RecordingEnv:
    """A proxy of a :class:`TabletopTask` that records ``(state, action)`` at every step.

    ``reset`` clears the record; ``step`` stores ``get_state()`` (before the action) and the
    action it was given (the label), then executes that action with ``N(0, noise²)`` added
    to its first three (position) entries, clipped to ``[-1, 1]``. ``reset(seed)`` also
    re-seeds the noise from ``seed``. Everything else is the wrapped env's.
    """

    def __init__(self, env: TabletopTask, noise: float = 0.0) -> None:
        self._env = env
        self.noise = float(noise)
        self._rng = np.random.default_rng(0)
        self.actions: list[np.ndarray] = []
        self.states: list[np.ndarray] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def reset(self, seed: int | None = None, observe: bool | None = None) -> Observation | None:
        self.actions.clear()
        self.states.clear()
        self._rng = np.random.default_rng(seed)
        return self._env.reset(seed=seed, observe=observe)

    def step(
        self, action: np.ndarray, observe: bool | None = None
    ) -> tuple[Observation | None, float, bool, dict[str, Any]]:
        self.states.append(self._env.get_state().copy())
        label = np.array(action, dtype=np.float64, copy=True)
        self.actions.append(label)
        executed = label.copy()
        if self.noise:
            executed[:3] = np.clip(executed[:3] + self._rng.normal(0.0, self.noise, 3), -1, 1)
        return self._env.step(executed, observe=observe)


def _run_slot(
    env: TabletopTask,
    task: str,
    episode: int,
    seed: int,
    noise: float,
    max_steps: int,
    max_attempts: int,
) -> tuple[Episode | None, int]:
    """Attempts at one slot until one succeeds: ``(episode or None, failed attempts)``."""
    from sir_pyg.envs.experts import run_expert_episode

    rec = _RecordingEnv(env, noise)
    for attempt in range(max_attempts):
        s = episode_seed(task, episode, attempt, seed)
        ok = run_expert_episode(cast(TabletopTask, rec), s, max_steps)
        if ok and rec.actions:
            return (
                Episode(task, episode, attempt, s, np.stack(rec.actions), np.stack(rec.states)),
                attempt,
            )
    return None, max_attempts


# --- the worker: one slot per job ----------------------------------------------------------


@dataclass(frozen=True)
class _Job:
    """One demo slot to fill."""

    task: str
    episode: int
    seed: int
    noise: float
    max_steps: int
    max_attempts: int


@dataclass
class _SlotResult:
    """What a worker returns for a :class:`_Job`: the episode and its observations (``None``
    when every attempt failed), the failed attempts, and the seconds of both steps.
    ``worker_failure`` says why the slot has no result when its worker process died on
    it (twice): then nothing else is set."""

    job: _Job
    failed: int
    episode: Episode | None
    steps: list[Observation] | None
    physics_s: float
    render_s: float
    worker_failure: str | None = None


class _Worker:
    """Fills demo slots on one ``render=True`` env, that of the current task (the previous
    task's env is closed when the task changes: each holds about 0.5 GB)."""

    def __init__(self, cameras: Sequence[str], image_size: int, distractors: int = 0) -> None:
        self.cameras = tuple(cameras)
        self.image_size = image_size
        self.distractors = distractors
        self._task: str | None = None
        self._env: TabletopTask | None = None

    def env(self, task: str) -> TabletopTask:
        if self._env is None or self._task != task:
            self.close()
            from sir_pyg.envs.make_env import make_env

            self._env = make_env(
                task,
                seed=0,
                cameras=self.cameras,
                image_size=self.image_size,
                render=True,
                distractors=self.distractors,
            )
            self._task = task
        return self._env

    def run(self, job: _Job) -> _SlotResult:
        env = self.env(job.task)
        t0 = time.perf_counter()
        ep, failed = _run_slot(
            env, job.task, job.episode, job.seed, job.noise, job.max_steps, job.max_attempts
        )
        t1 = time.perf_counter()
        steps = None if ep is None else self.render(env, ep)
        return _SlotResult(job, failed, ep, steps, t1 - t0, time.perf_counter() - t1)

    @staticmethod
    def render(env: TabletopTask, ep: Episode) -> list[Observation]:
        """Observations at every saved state of ``ep`` (after ``reset(ep.seed)``)."""
        env.reset(seed=ep.seed, observe=False)
        out = []
        for state in ep.states:
            env.set_state(state)
            out.append(env.observation())
        return out

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
        self._env, self._task = None, None


_WORKER: _Worker | None = None


def _init_worker(cameras: Sequence[str], image_size: int, distractors: int = 0) -> None:
    global _WORKER
    ensure_gl_backend()
    _WORKER = _Worker(cameras, image_size, distractors)


def _worker_job(job: _Job) -> _SlotResult:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(job)


def _slot_results(
    jobs: list[_Job],
    cameras: Sequence[str],
    image_size: int,
    workers: int,
    slot_timeout: float | None = None,
    distractors: int = 0,
) -> Iterator[_SlotResult]:
    """One :class:`_SlotResult` per job, in the order of ``jobs`` (so the file's demo order
    does not depend on which worker was faster)."""
    if not jobs:
        return
    if workers <= 1:
        worker = _Worker(cameras, image_size, distractors)
        try:
            for job in jobs:
                yield worker.run(job)
        finally:
            worker.close()
        return
    # Jobs come sorted by task: preferring the task of a worker's previous slot keeps it on
    # the env it has (making one costs seconds; a worker keeps one env at a time).
    ahead: dict[int, Outcome[_Job, _SlotResult]] = {}
    following = 0
    try:
        with WorkerPool(
            min(workers, len(jobs)),
            _init_worker,
            (tuple(cameras), image_size, distractors),
            timeout=slot_timeout,
            name="collection",
            job_name="a demo slot",
        ) as pool:
            for out in pool.run(_worker_job, jobs, key=lambda job: job.task):
                ahead[out.index] = out
                while following in ahead:
                    yield _slot_result(ahead.pop(following))
                    following += 1
    except WorkerStartupError as err:
        died = "died" if err.traceback is None else "could not start"
        raise RuntimeError(
            f"a collection worker process {died} ({err}); the demos written so far are kept, "
            "re-run the same collection to continue (with workers=1 the collection runs in "
            "this process, where its error shows)"
        ) from err


def _slot_result(out: Outcome[_Job, _SlotResult]) -> _SlotResult:
    """The worker's result; a slot whose worker died twice is an empty result saying why;
    an exception raised in the worker is raised here, as collecting in this process would."""
    if out.ok and out.result is not None:
        return out.result
    if out.crashed:
        return _SlotResult(out.job, 0, None, None, 0.0, 0.0, worker_failure=out.failure)
    assert out.error is not None
    raise out.error


# --- driver --------------------------------------------------------------------------------


def existing_slots(out: str | os.PathLike[str]) -> set[tuple[str, int]]:
    """``(task, episode)`` slots of the demos already in ``out`` (empty if it is missing)."""
    return _existing(Path(out))


def _existing(out: Path) -> set[tuple[str, int]]:
    """``(task, episode)`` pairs of the demos already in ``out``."""
    if not out.exists():
        return set()
    done: set[tuple[str, int]] = set()
    with DemoReader(out) as reader:
        for key in reader.demo_keys:
            meta = reader.episode_meta(key)
            ep = meta.raw.get("episode")
            if meta.task is not None and isinstance(ep, int):
                done.add((meta.task, ep))
    return done


def check_collection_settings(
    out: str | os.PathLike[str], noise: float, seed: int | None = None
) -> None:
    """Refuse a demo file whose demos were collected with other action-noise settings or,
    when ``seed`` is given, another base seed (a missing file passes).

    Raises:
        ValueError: naming the file, the first mismatching demo and both settings.
    """
    if not Path(out).exists():
        return
    with DemoReader(out) as reader:
        for key in reader.demo_keys:
            raw = reader.episode_meta(key).raw
            if "collector" not in raw:
                continue  # not written by this collector: nothing to compare
            base = raw.get("base_seed")
            if seed is not None and base is not None and base != seed:
                raise ValueError(
                    f"{out}: demo {key!r} was collected with base seed {base}; this "
                    f"collection asks for seed {seed}. Continuing the file would mix the two "
                    "seeds' episodes under the same slots: use another file, or the same seed."
                )
            have = float(raw.get("noise", 0.0))
            # Before DART labelling, noisy demos stored the executed (noisy) actions.
            labels = raw.get("action_labels", ACTION_LABELS if have == 0 else "executed")
            if have != noise or labels != ACTION_LABELS:
                raise ValueError(
                    f"{out}: demo {key!r} was collected with noise={have} and action labels "
                    f"{labels!r}; this collection asks for noise={noise} with labels "
                    f"{ACTION_LABELS!r}. Mixing them would silently change the dataset: use "
                    "another file, or delete this one to collect it again."
                )


def collect(
    out: str | os.PathLike[str],
    tasks: Sequence[str],
    demos_per_task: int,
    seed: int = 0,
    workers: int = 1,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    image_size: int = 128,
    noise: float = 0.0,
    max_steps: int = 200,
    progress: bool = True,
    max_attempts: int = 5,
    compression: str | None = "lzf",
    on_demo: Callable[[str, Episode], None] | None = None,
    slot_timeout: float | None = SLOT_TIMEOUT_S,
    distractors: int = 0,
) -> CollectionReport:
    """Collect ``demos_per_task`` successful expert demos of each task into ``out``.

    Args:
        out: the HDF5 file (created, or continued: slots already in it are skipped).
        tasks: task ids, family names (``"lift"``) or ``"all"``.
        demos_per_task: demo slots per task (``episode`` 0 .. ``demos_per_task-1``).
        seed: base seed (see :func:`episode_seed`). (default: ``0``)
        workers: collection processes; ``1`` collects in this process. (default: ``1``)
        cameras: cameras rendered per step. (default: the two fixed agent views)
        image_size: square image side. (default: ``128``)
        noise: std of the Gaussian noise added to the executed arm actions (DART-style; the
            stored labels stay the expert's clean actions). (default: ``0.0``)
        max_steps: control steps per attempt. (default: ``200``)
        progress: a tqdm bar on stderr. (default: ``True``)
        max_attempts: attempts per slot before it is left empty. (default: ``5``)
        compression: image compression of :class:`DemoWriter`. (default: ``"lzf"``)
        on_demo: called with ``(demo key, episode)`` after each demo is written.
        slot_timeout: seconds a worker process may spend on one demo slot before it is
            killed as hung (the slot is then retried once, then left empty and listed in
            :attr:`CollectionReport.worker_failures`); ``None``: no limit; unused with
            ``workers=1``. (default: :data:`SLOT_TIMEOUT_S`)
        distractors: unseen distractor objects in every scene (0-9, placed by the
            environment's reset from the episode seed), for held-out quality data such as
            the segmenter's; recorded in the file's ``env_args``, so a file is never
            continued with another count. (default: ``0``)

    Returns:
        The :class:`CollectionReport`.

    Raises:
        ValueError: unknown task or camera, or a non-positive count/size.
        RuntimeError: no headless GL backend, or collection worker processes could not
            start or kept dying while starting (the demos written before are kept).
    """
    t0 = time.perf_counter()
    names = resolve_tasks(tasks)
    cams = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    unknown = [cam for cam in cams if cam not in CAMERAS]
    if unknown or not cams:
        raise ValueError(f"unknown camera(s) {unknown or list(cams)}; choose from {list(CAMERAS)}")
    for what, value in (
        ("demos_per_task", demos_per_task),
        ("workers", workers),
        ("image_size", image_size),
        ("max_steps", max_steps),
        ("max_attempts", max_attempts),
    ):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{what} must be an integer >= 1, got {value!r}")
    if isinstance(distractors, bool) or not isinstance(distractors, int) or distractors < 0:
        raise ValueError(f"distractors must be an integer >= 0, got {distractors!r}")
    if seed < 0 or noise < 0:
        raise ValueError(f"seed and noise must be >= 0, got seed={seed}, noise={noise}")
    if slot_timeout is not None and not slot_timeout > 0:
        raise ValueError(f"slot_timeout must be > 0 seconds or None, got {slot_timeout!r}")
    # Fix the GL backend before robosuite is first imported (spawned workers inherit it).
    ensure_gl_backend()
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    env_args: dict[str, Any] = {
        "env_name": ENV_NAME,
        "cameras": list(cams),
        "image_size": image_size,
    }
    if distractors:  # absent for 0: files written before the option stay continuable
        env_args["distractors"] = distractors
    # Open (and clean) the file first: it checks env_args and drops half-written demos.
    DemoWriter(path, env_args=env_args, compression=compression).close()
    check_collection_settings(path, noise, seed)
    done = _existing(path)
    report = CollectionReport(out=path, workers=workers)
    todo: list[tuple[str, int]] = []
    for task in names:
        counts = report.tasks[task] = TaskCounts()
        for i in range(demos_per_task):
            if (task, i) in done:
                counts.skipped += 1
            else:
                todo.append((task, i))

    jobs = [_Job(task, i, seed, noise, max_steps, max_attempts) for task, i in todo]
    bar = progress_bar(len(jobs), "demos", unit="demo", enabled=progress)
    try:
        with DemoWriter(path, env_args=env_args, compression=compression) as writer:
            for res in _slot_results(jobs, cams, image_size, workers, slot_timeout, distractors):
                counts = report.tasks[res.job.task]
                counts.failed += res.failed
                report.physics_time_s += res.physics_s
                report.render_time_s += res.render_s
                ep = res.episode
                if res.worker_failure is not None:
                    counts.missing += 1
                    slot = f"{res.job.task} slot {res.job.episode}"
                    report.worker_failures[slot] = res.worker_failure
                elif ep is None or res.steps is None:
                    counts.missing += 1
                else:
                    key = writer.append_demo(
                        res.steps,
                        ep.actions,
                        ep.states,
                        extra_meta={
                            "episode": ep.episode,
                            "attempt": ep.attempt,
                            "seed": ep.seed,
                            "base_seed": seed,
                            "noise": noise,
                            "action_labels": ACTION_LABELS,
                            "collector": COLLECTOR,
                        },
                    )
                    counts.written += 1
                    if on_demo is not None:
                        on_demo(key, ep)
                bar.update(1)
                bar.set_postfix_str(f"failed {report.failed}")
    finally:
        bar.close()
    report.wall_time_s = time.perf_counter() - t0
    return report


def collect_in_subprocess(
    out: str | os.PathLike[str],
    tasks: Sequence[str],
    demos_per_task: int,
    seed: int = 0,
    workers: int = 1,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    image_size: int = 128,
    noise: float = 0.0,
    max_steps: int = 200,
    max_attempts: int = 5,
    progress: bool = True,
) -> bool:
    """:func:`collect` in a fresh ``python -m sir_pyg.envs.collect`` process (its progress
    bar and report are passed through); ``True`` when every slot is filled.

    Why a process of its own: spawned workers re-import the parent's ``__main__``. Under
    ``lightning fit`` that is the whole CLI (torch, Lightning, PyG, the model): about 1 GB
    more per collection worker than under the collector's own small CLI.

    Raises:
        RuntimeError: the collection failed or was killed; the message carries its last
            error line and the command (the demos written before are kept: run it again).
    """
    with tempfile.TemporaryDirectory(prefix="sir_pyg_collect_") as tmp:
        result_file = Path(tmp) / "result.json"
        argv = [sys.executable, "-m", COLLECTOR, "--out", os.fspath(out), "--tasks", *tasks]
        argv += ["--demos-per-task", str(demos_per_task), "--seed", str(seed)]
        argv += ["--workers", str(workers), "--cameras", *cameras]
        argv += ["--image-size", str(image_size), "--noise", repr(float(noise))]
        argv += ["--max-steps", str(max_steps), "--max-attempts", str(max_attempts)]
        argv += ["--parent-pid", str(os.getpid()), "--result", os.fspath(result_file)]
        argv += [] if progress else ["--no-progress"]
        code, tail = _run_passing_stderr(argv)
        result = _read_result(result_file)
    shown = argv[: argv.index("--result")] + argv[argv.index("--result") + 2 :]
    command = shlex.join(shown)  # without the temporary result file
    if result is not None and result.get("status") in ("complete", "partial") and code in (0, 1):
        return result["status"] == "complete"
    if result is not None and result.get("status") == "error":
        detail = f": error: {result.get('error', 'unknown error')}"
    else:  # no result: the child crashed, was killed, or exited before collecting
        lines = [ln.strip() for ln in tail.decode(errors="replace").replace("\r", "\n").split("\n")]
        errors = [ln for ln in lines if "error:" in ln or "Error" in ln]
        detail = f": {errors[-1]}" if errors else " (it reported no result)"
    why = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
    raise RuntimeError(
        f"demo collection into {os.fspath(out)!r} failed ({why}){detail}; command: "
        f"{command} (the demos written so far are kept; run it again to continue)"
    )


def _run_passing_stderr(argv: list[str]) -> tuple[int, bytes]:
    """Run ``argv``, passing its stderr through as it comes (tqdm's ``\\r`` updates);
    returns the exit code and the last 8 KiB of stderr."""
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE)
    assert proc.stderr is not None
    tail = b""
    sink = getattr(sys.stderr, "buffer", None)
    try:
        while chunk := os.read(proc.stderr.fileno(), 1 << 16):
            if sink is not None:
                sink.write(chunk)
                sink.flush()
            else:
                sys.stderr.write(chunk.decode(errors="replace"))
            tail = (tail + chunk)[-8192:]
    except BaseException:  # interrupted here (Ctrl-C, an error): stop the collection too
        proc.kill()
        proc.wait()
        raise
    return proc.wait(), tail


def _read_result(path: Path) -> dict[str, Any] | None:
    """The child's outcome, or ``None`` when it wrote none (or an unreadable one)."""
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def _write_result(path: Path, **result: Any) -> None:
    """Write the outcome atomically: a reader sees the whole result or none."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(result), encoding="utf-8")
    os.replace(tmp, path)


# --- CLI -----------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sir_pyg.envs.collect",
        description="Collect scripted-expert demos (per demo slot, in worker processes: a "
        "physics-only expert rollout, then re-rendering of its saved states) into a "
        "robomimic-layout HDF5 file. Resumable: "
        "re-run the same command to continue a killed run.",
    )
    p.add_argument("--out", type=Path, required=True, help="HDF5 file (created or continued)")
    p.add_argument(
        "--tasks",
        nargs="+",
        default=["all"],
        help=f"task ids, family names ({', '.join(FAMILIES)}) or 'all' (tasks: {', '.join(TASKS)})",
    )
    p.add_argument("--demos-per-task", type=int, default=CLI_DEFAULT_DEMOS_PER_TASK)
    p.add_argument("--seed", type=int, default=0, help="base seed of the collection seeds")
    p.add_argument(
        "--workers", type=int, default=min(2, os.cpu_count() or 1), help="collection processes"
    )
    p.add_argument("--cameras", nargs="+", default=list(DEFAULT_CAMERAS), choices=CAMERAS)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--noise", type=float, default=0.0, help="expert action-noise std")
    p.add_argument("--max-steps", type=int, default=200, help="control steps per attempt")
    p.add_argument("--max-attempts", type=int, default=5, help="attempts per demo slot")
    p.add_argument(
        "--distractors",
        type=int,
        default=0,
        help="unseen distractor objects per scene (0-9; held-out quality data)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.add_argument(
        "--slot-timeout",
        type=float,
        default=SLOT_TIMEOUT_S,
        help="seconds a worker may spend on one demo slot before it is killed as hung "
        "(retried once, then left empty); 0 for no limit",
    )
    # Set by collect_in_subprocess: exit when that process dies (Linux).
    p.add_argument("--parent-pid", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument(
        "--result",
        type=Path,
        default=None,
        help="write the outcome here as JSON ({'status': 'complete' | 'partial' | 'error', "
        "...}); an exit code alone cannot tell a partial collection from a crash",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sir_pyg.envs.collect``; prints the report table."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.parent_pid is not None:
        die_with_parent(args.parent_pid)
    try:
        tasks = resolve_tasks(args.tasks)
    except ValueError as err:
        parser.error(str(err))

    def outcome(**result: Any) -> None:
        if args.result is not None:
            _write_result(args.result, **result)

    try:
        report = collect(
            args.out,
            tasks,
            args.demos_per_task,
            seed=args.seed,
            workers=args.workers,
            cameras=args.cameras,
            image_size=args.image_size,
            noise=args.noise,
            max_steps=args.max_steps,
            progress=not args.no_progress,
            max_attempts=args.max_attempts,
            slot_timeout=args.slot_timeout or None,
            distractors=args.distractors,
        )
    except Exception as err:  # every failure is reported as one, never as "partial"
        message = f"{type(err).__name__}: {err}" if not isinstance(err, ValueError) else str(err)
        outcome(status="error", error=message)
        if debug_requested():
            raise
        print(f"error: {message}", file=sys.stderr)
        return 2
    print(report)
    status = "complete" if report.missing == 0 else "partial"
    outcome(status=status, written=report.written, missing=report.missing)
    return 0 if report.missing == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
