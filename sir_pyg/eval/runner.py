"""Parallel, resumable closed-loop rollouts of a :class:`~sir_pyg.policies.base.RolloutAgent`.

>>> results = run(MyAgentFactory(ckpt), ["lift_red_cube"], episodes=50, workers=2,
...               distractors=[0, 3], out="runs/sir/results.jsonl")   # doctest: +SKIP
>>> results.success_rate(), results.per_task()                       # doctest: +SKIP
>>> run(factory, "pnp", 20, env_factory=RoboCasaEnvFactory())          # doctest: +SKIP

The environments come from an environment factory
(:class:`~sir_pyg.envs.protocol.EnvFactory`; default: the tabletop suite's
:class:`~sir_pyg.envs.make_env.TabletopEnvFactory`), which also names the tasks, their
families, default horizons and distractors; the runner uses an environment only through
:class:`~sir_pyg.envs.protocol.RolloutEnv`. Its parts:

- :mod:`sir_pyg.eval.episode`: one episode (:func:`run_episode`), the environment pool, the
  record's static fields;
- :mod:`sir_pyg.eval.workers`: episodes in spawned worker processes
  (:func:`~sir_pyg.eval.workers.iter_records`);
- :mod:`sir_pyg.eval.results`: the JSONL writer and readers, :class:`RolloutResults`;
- this module: :func:`run` and the checks of its arguments.

Every finished episode is appended to a JSONL file as one flushed and fsynced line (keys:
the ``REC_*`` constants of :mod:`sir_pyg.constants`), so a killed run loses no finished
episode; re-running with the same ``out`` skips the episodes already there and drops a
truncated last line (with a warning). A valid file is what ``sir-explain`` reads
(:func:`sir_pyg.explain.records.scan_jsonl` decides for both): a record that would break
that is refused before it is written, and any other bad line (bytes that are not UTF-8,
invalid JSON, a bad value, a repeated episode) stops a resume naming the file and line,
unless ``drop_invalid_lines=True`` moves such lines to ``<out>.rejected`` and runs their
episodes again. Failures end an episode and are recorded in ``failure``: ``"nan_action"``
(NaN/inf in a chunk), the environment's instability (``"mujoco_instability: <msg>"`` for
the tabletop suite: MuJoCo raised, or flagged a bad qpos/qvel/qacc; ``"instability: <msg>"``
by default), ``"exception: <type>: <msg>"`` (the agent or the environment raised),
``"worker_crash: <msg>"`` (the worker process died twice on the episode: it is restarted
and the episode retried once).

Default horizons are the factory's (the tabletop suite's per family,
:data:`DEFAULT_HORIZONS`: ``lift`` 200, ``stack`` 300, ``place`` 300, ``topple`` 150 control
steps at 20 Hz).
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sir_pyg.constants import REC_EPISODE_ID, REC_SUCCESS
from sir_pyg.envs.collect import COLLECTION_SEED_OFFSET
from sir_pyg.envs.make_env import DEFAULT_CAMERAS, MujocoInstabilityError, TabletopEnvFactory
from sir_pyg.envs.make_env import EVAL_HORIZONS as DEFAULT_HORIZONS
from sir_pyg.envs.protocol import EnvFactory, conformance_errors
from sir_pyg.envs.tasks import resolve_tasks
from sir_pyg.eval.episode import (
    ENV_CACHE_SIZE,
    EnvPool,
    EpisodeConfig,
    EpisodeJob,
    base_record,
    close_envs,
    episode_id,
    frame_dir_name,
    iter_local_records,
    run_episode,
)
from sir_pyg.eval.results import (
    RECORD_KEYS,
    JsonlWriter,
    RolloutResults,
    read_for_append,
    read_jsonl,
    rejected_path,
    write_jsonl,
)
from sir_pyg.eval.workers import EPISODE_TIMEOUT_S, MAX_STARTUP_FAILURES, iter_records
from sir_pyg.progress import progress_bar

if TYPE_CHECKING:
    from sir_pyg.explain.records import EpisodeKey
    from sir_pyg.policies.base import RolloutAgent

__all__ = [
    "DEFAULT_CAMERAS",
    "DEFAULT_HORIZONS",
    "ENV_CACHE_SIZE",
    "EPISODE_TIMEOUT_S",
    "MAX_EVAL_SEED",
    "MAX_STARTUP_FAILURES",
    "RECORD_KEYS",
    "EnvPool",
    "EpisodeConfig",
    "EpisodeJob",
    "MujocoInstabilityError",
    "RolloutResults",
    "base_record",
    "close_envs",
    "episode_id",
    "frame_dir_name",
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

#: Evaluation seeds must lie below this (collection seeds start here).
MAX_EVAL_SEED = COLLECTION_SEED_OFFSET


def _env_factory(env_factory: EnvFactory | None) -> EnvFactory:
    if env_factory is None:
        return TabletopEnvFactory()
    errors = conformance_errors(env_factory, EnvFactory)
    if errors:
        raise TypeError(
            f"env_factory {env_factory!r} does not implement EnvFactory: {'; '.join(errors)}"
        )
    return env_factory


# --- argument checks --------------------------------------------------------------------------


def resolve_horizons(
    tasks: Sequence[str],
    horizons: Mapping[str, int] | None,
    env_factory: EnvFactory | None = None,
) -> dict[str, int]:
    """Horizon per task: a task id in ``horizons`` first, then its family, then the task's
    default (:attr:`TaskInfo.horizon <sir_pyg.envs.protocol.TaskInfo.horizon>`).

    Args:
        tasks: task ids of the factory.
        horizons: control steps by task id or family. (``None``: the defaults)
        env_factory: the factory whose tasks these are. (default: the tabletop suite's)

    Raises:
        ValueError: a key that is neither a task id nor a family, or a horizon < 1.
    """
    factory = _env_factory(env_factory)
    catalog = factory.tasks
    families = sorted({info.family for info in catalog.values()})
    given = dict(horizons or {})
    bad = [k for k in given if k not in catalog and k not in families]
    if bad:
        raise ValueError(f"horizons: unknown key(s) {bad}; use task ids or families {families}")
    for k, v in given.items():
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"horizons[{k!r}] must be an integer >= 1, got {v!r}")
    out = {}
    for t in tasks:
        if t not in catalog:
            raise ValueError(f"unknown task {t!r}; choose from {sorted(catalog)}")
        info = catalog[t]
        out[t] = int(given.get(t, given.get(info.family, info.horizon)))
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


def resolve_distractors(
    distractors: int | Sequence[int], env_factory: EnvFactory | None = None
) -> list[int]:
    """Distractor counts as a list without repeats.

    Args:
        distractors: a count or several.
        env_factory: the factory that places them. (default: the tabletop suite's)

    Raises:
        ValueError: no count, or a count outside ``0..env_factory.max_distractors``.
    """
    factory = _env_factory(env_factory)
    counts = [distractors] if isinstance(distractors, int | np.integer) else list(distractors)
    if not counts:
        raise ValueError("distractors: give at least one count")
    top = factory.max_distractors
    for d in counts:
        if isinstance(d, bool) or not isinstance(d, int | np.integer):
            raise ValueError(f"distractors must be integers, got {d!r}")
        if not 0 <= d <= top:
            raise ValueError(f"distractors must be in 0..{top}, got {d}")
    return list(dict.fromkeys(int(d) for d in counts))


# --- driver -----------------------------------------------------------------------------------


def run(
    agent_factory: Callable[[], RolloutAgent],
    tasks: str | Sequence[str],
    episodes: int,
    seeds: Sequence[int] | None = None,
    distractors: int | Sequence[int] = 0,
    workers: int = 1,
    out: str | os.PathLike[str] | None = None,
    cameras: Sequence[str] | None = None,
    image_size: int = 128,
    horizons: Mapping[str, int] | None = None,
    progress: bool = True,
    model: str = "",
    train_seed: int | None = None,
    save_frames: bool = False,
    processes: bool | None = None,
    drop_invalid_lines: bool = False,
    env_factory: EnvFactory | None = None,
    episode_timeout: float | None = EPISODE_TIMEOUT_S,
) -> RolloutResults:
    """Evaluate an agent on ``episodes`` seeded episodes of each task and distractor count.

    Args:
        agent_factory: picklable zero-argument callable returning a
            :class:`~sir_pyg.policies.base.RolloutAgent`; every worker calls it once.
        tasks: task ids, family names (``"lift"``) or ``"all"``
            (:meth:`env_factory.resolve_tasks <sir_pyg.envs.protocol.EnvFactory.resolve_tasks>`).
        episodes: episodes per task and distractor count.
        seeds: the evaluation seeds (``episodes`` distinct integers in
            ``[0, 1_000_000)``, shared by every task). (default: ``range(episodes)``)
        distractors: distractor count, or a list of counts (each a separate set of
            episodes). (default: ``0``)
        workers: worker processes (``spawn``); ``1`` runs in this process. (default: ``1``)
        out: JSONL results file, appended to and resumed from: episode ids already in it
            are skipped (their settings are not compared). (default: ``None``, memory)
        cameras: cameras of the agent's observations. (default: ``None``, the factory's:
            the two fixed views of the tabletop suite)
        image_size: square image side. (default: ``128``)
        horizons: control steps per episode by task id or family, over the factory's
            defaults (:data:`DEFAULT_HORIZONS` for the tabletop suite). (default: ``None``)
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
        env_factory: makes the environments and names their tasks
            (:class:`~sir_pyg.envs.protocol.EnvFactory`; picklable with workers).
            (default: ``None``, :class:`~sir_pyg.envs.make_env.TabletopEnvFactory`)
        episode_timeout: with worker processes, seconds before a running episode counts
            as hung: its worker is killed and the episode retried once, then recorded as a
            ``worker_crash``. ``None``: no limit. (default: :data:`EPISODE_TIMEOUT_S`)

    Returns:
        :class:`RolloutResults` with every requested episode (the resumed ones included),
        in the order task, distractor count, seed.

    Raises:
        ValueError: an unknown task, bad seeds (>= 1_000_000, repeated, wrong count), bad
            distractor counts, horizons, workers, or ``save_frames`` without ``out``.
        sir_pyg.explain.records.RecordError: (a ``ValueError``) ``out`` has an invalid line
            (without ``drop_invalid_lines``; the message names the file, the line and the
            flag), or an episode's record is one the readers would refuse.
        TypeError: ``agent_factory`` is not callable or not picklable (with workers),
            ``env_factory`` does not implement the protocol or is not picklable (with
            workers), or it made an environment that does not.
        RuntimeError: a worker could not start the agent or the environment.
    """
    factory = _env_factory(env_factory)
    names = factory.resolve_tasks(tasks)
    seed_list = resolve_seeds(episodes, seeds)
    counts = resolve_distractors(distractors, factory)
    horizon_of = resolve_horizons(names, horizons, factory)
    if isinstance(workers, bool) or not isinstance(workers, int | np.integer) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if not callable(agent_factory):
        raise TypeError(f"agent_factory must be a zero-argument callable, got {agent_factory!r}")
    if save_frames and out is None:
        raise ValueError("save_frames=True needs out (frames go next to the JSONL file)")
    if cameras is None:
        cams = tuple(factory.default_cameras)
    else:
        cams = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    use_processes = workers > 1 if processes is None else bool(processes)
    path = Path(out) if out is not None else None
    cfg = EpisodeConfig(
        model=str(model),
        train_seed=train_seed,
        cameras=cams,
        image_size=int(image_size),
        save_frames=bool(save_frames),
        out_dir=str(path.parent) if path is not None else None,
        env_factory=factory,
    )
    jobs = [EpisodeJob(t, s, d, horizon_of[t]) for t in names for d in counts for s in seed_list]
    order = {cfg.episode_id(j): i for i, j in enumerate(jobs)}

    existing: list[dict[str, Any]] = []
    existing_keys: set[EpisodeKey] = set()
    valid_end = 0
    if path is not None and path.exists():
        existing, valid_end, existing_keys = read_for_append(path, drop_invalid_lines, "run")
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
        try:
            pickle.dumps(cfg)
        except Exception as err:
            raise TypeError(
                f"env_factory {factory!r} must be picklable to run in worker processes "
                f"(spawn): {err}"
            ) from err

    writer = JsonlWriter(path, valid_end, existing_keys) if path is not None and todo else None
    bar = progress_bar(len(jobs), "rollouts", unit="ep", enabled=progress, initial=len(done))
    wins = sum(bool(r[REC_SUCCESS]) for r in done.values())
    try:
        if todo:
            stream = (
                iter_records(todo, factory_bytes, cfg, int(workers), episode_timeout)
                if use_processes
                else iter_local_records(todo, agent_factory, cfg)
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
