"""One rollout episode against any :class:`~sir_pyg.envs.protocol.RolloutEnv`.

:func:`run_episode` resets a reused environment (one per task, distractor count and horizon
in each process, from :class:`EnvPool`) with the episode's seed, asks the agent for an action
chunk, executes the whole chunk open loop (stopping early on success, ``done`` or the
horizon), renders one observation and plans again. Rendering happens once per plan and
never between plans. After every step the environment's instability check runs
(:meth:`~sir_pyg.envs.protocol.RolloutEnv.instability`).

It never raises for the agent's or the physics' failures: they end the episode and are its
record's ``failure``: ``"nan_action"`` (NaN/inf in a chunk), the environment's instability
text (``"<kind>: <message>"``: ``"mujoco_instability: …"`` for the tabletop suite,
``"instability: …"`` by default), ``"exception: <type>: <message>"`` (the agent or the
environment raised). Only an environment that cannot be made propagates.
"""

from __future__ import annotations

import contextlib
import re
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sir_pyg.constants import (
    FAILURE_EXCEPTION,
    FAILURE_NAN_ACTION,
    REC_DISTRACTOR_NAMES,
    REC_DISTRACTORS,
    REC_EPISODE_ID,
    REC_FAILURE,
    REC_FAMILY,
    REC_INSTRUCTION,
    REC_MODEL,
    REC_PLAN_FRAME,
    REC_PLAN_GRAD_CAM,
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
from sir_pyg.envs.make_env import TabletopEnvFactory
from sir_pyg.envs.protocol import (
    EnvFactory,
    EnvInstabilityError,
    EnvSpec,
    RolloutEnv,
    conformance_errors,
)
from sir_pyg.processes import no_full_gc

if TYPE_CHECKING:
    from sir_pyg.data.observation import Observation
    from sir_pyg.policies.base import RolloutAgent

__all__ = [
    "ENV_CACHE_SIZE",
    "EnvPool",
    "EpisodeConfig",
    "EpisodeJob",
    "base_record",
    "check_agent",
    "close_envs",
    "episode_id",
    "frame_dir_name",
    "iter_local_records",
    "local_pool",
    "run_episode",
]

#: Environments kept open per process (least recently used ones are closed). One: jobs come
#: grouped by environment, and each robosuite env with an offscreen renderer holds about
#: 0.5 GB that closing it does not all return (a process that kept the five lift tasks'
#: envs grew to 3.4 GB, one that closes on switching stays near 1.7 GB), while re-making
#: an env costs a few seconds per task and run.
ENV_CACHE_SIZE = 1


def episode_id(model: str, train_seed: int | None, task: str, seed: int, distractors: int) -> str:
    """The record id ``"<model>|<train_seed>|<task>|<seed>|<distractors>"``."""
    return f"{model}|{train_seed}|{task}|{seed}|{distractors}"


def frame_dir_name(ep_id: str) -> str:
    """The folder name (under ``frames/``) of an episode's PNGs: unsafe characters → ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", ep_id)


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
class EpisodeConfig:
    """What every process running episodes needs besides the agent (picklable).

    Attributes:
        model: model name in the records and episode ids.
        train_seed: training seed of the model, recorded.
        cameras: cameras of every observation.
        image_size: square image side.
        save_frames: save the first camera's RGB at every plan (under ``out_dir``).
        out_dir: the folder of the results file (``None``: in memory).
        env_factory: makes the environments and describes their tasks.
            (default: :class:`~sir_pyg.envs.make_env.TabletopEnvFactory`)
    """

    model: str
    train_seed: int | None
    cameras: tuple[str, ...]
    image_size: int
    save_frames: bool
    out_dir: str | None
    env_factory: EnvFactory = field(default_factory=TabletopEnvFactory)

    def episode_id(self, job: EpisodeJob) -> str:
        """The record id of ``job``."""
        return episode_id(self.model, self.train_seed, job.task, job.seed, job.distractors)


def base_record(cfg: EpisodeConfig, job: EpisodeJob) -> dict[str, Any]:
    """A record with the episode's static fields filled (from the factory's
    :class:`~sir_pyg.envs.protocol.TaskInfo`) and the outcome empty."""
    info = cfg.env_factory.tasks[job.task]
    return {
        REC_EPISODE_ID: cfg.episode_id(job),
        REC_MODEL: cfg.model,
        REC_TRAIN_SEED: cfg.train_seed,
        REC_TASK: job.task,
        REC_FAMILY: info.family,
        REC_INSTRUCTION: info.instruction,
        REC_SEED: job.seed,
        REC_DISTRACTORS: job.distractors,
        REC_DISTRACTOR_NAMES: list(cfg.env_factory.distractor_names(job.distractors)),
        REC_RELEVANT: sorted(info.relevant),
        REC_SUCCESS: False,
        REC_STEPS: 0,
        REC_WALL_TIME: 0.0,
        REC_FAILURE: None,
        REC_PLANS: [],
    }


# --- environments -----------------------------------------------------------------------------


class EnvPool:
    """Open environments by ``(task, distractors, horizon)``, least recently used closed first.

    Args:
        cameras: cameras of every observation.
        image_size: square image side.
        capacity: environments kept open. (default: :data:`ENV_CACHE_SIZE`)
        factory: makes the environments. (default:
            :class:`~sir_pyg.envs.make_env.TabletopEnvFactory`)
    """

    def __init__(
        self,
        cameras: Sequence[str],
        image_size: int,
        capacity: int = ENV_CACHE_SIZE,
        factory: EnvFactory | None = None,
    ) -> None:
        self.cameras = tuple(cameras)
        self.image_size = int(image_size)
        self.capacity = int(capacity)
        self.factory: EnvFactory = TabletopEnvFactory() if factory is None else factory
        self._envs: OrderedDict[tuple[str, int, int], RolloutEnv] = OrderedDict()

    def get(self, key: tuple[str, int, int]) -> RolloutEnv:
        """The environment of ``key`` (made on first use).

        Raises:
            TypeError: the factory made something that is not a
                :class:`~sir_pyg.envs.protocol.RolloutEnv` (its missing members named).
        """
        if key in self._envs:
            self._envs.move_to_end(key)
            return self._envs[key]
        # Free the evicted env's memory before the new env allocates its own.
        while self._envs and len(self._envs) >= self.capacity:
            _, old = self._envs.popitem(last=False)
            old.close()
        task, distractors, horizon = key
        spec = EnvSpec(task, distractors, horizon, self.cameras, self.image_size)
        env = self.factory(spec)
        errors = conformance_errors(env)
        if errors:
            with contextlib.suppress(Exception):
                env.close()
            raise TypeError(
                f"env_factory {self.factory!r} returned {type(env).__name__!r}, which does "
                f"not implement RolloutEnv: {'; '.join(errors)}"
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
            f"factory={self.factory!r}, open={list(self._envs)})"
        )


# In-process runs (``workers=1``) keep their environments between calls of ``run``.
_LOCAL_POOLS: dict[tuple[EnvFactory, tuple[str, ...], int], EnvPool] = {}


def local_pool(cameras: tuple[str, ...], image_size: int, factory: EnvFactory) -> EnvPool:
    """This process's pool of ``factory``'s environments for ``cameras`` and ``image_size``.

    Raises:
        TypeError: ``factory`` is not hashable.
    """
    try:
        key = (factory, cameras, image_size)
        pool = _LOCAL_POOLS.get(key)
    except TypeError as err:
        raise TypeError(
            f"env_factory {factory!r} must be hashable (a frozen dataclass, say): in-process "
            f"runs keep its environments open between run() calls ({err})"
        ) from err
    if pool is None:
        pool = _LOCAL_POOLS[key] = EnvPool(cameras, image_size, factory=factory)
    return pool


def close_envs() -> None:
    """Close the environments that in-process runs keep open between ``run`` calls."""
    for pool in _LOCAL_POOLS.values():
        pool.close()
    _LOCAL_POOLS.clear()


# --- one episode ------------------------------------------------------------------------------


def _exception_text(err: BaseException) -> str:
    msg = str(err).strip().splitlines()
    return f"{type(err).__name__}: {msg[0] if msg else ''}".rstrip(": ")


def _save_frame(cfg: EpisodeConfig, ep_id: str, step: int, obs: Observation) -> str:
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


def _checked_step(env: RolloutEnv, action: np.ndarray) -> tuple[bool, bool]:
    """One physics-only step: ``(success, done)``; raises the env's
    :class:`~sir_pyg.envs.protocol.EnvInstabilityError`."""
    try:
        result = env.step(action, observe=False)
    except EnvInstabilityError:
        raise
    except Exception as err:
        unstable = env.instability(err)
        if unstable is None:
            raise
        raise unstable from err
    unstable = env.instability()
    if unstable is not None:
        raise unstable
    return result.success, bool(result.done)


def run_episode(
    agent: RolloutAgent, pool: EnvPool, job: EpisodeJob, cfg: EpisodeConfig
) -> dict[str, Any]:
    """Run one episode and return its record (never raises for agent or physics failures).

    The record's instruction and relevant names are the environment's after the reset
    (episodes of one task may word it differently: RoboCasa's kitchens).

    Raises:
        Exception: only when the environment cannot be made (e.g. no GL backend).
    """
    record = base_record(cfg, job)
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
            record[REC_INSTRUCTION] = str(env.instruction)
            record[REC_RELEVANT] = sorted(env.relevant)
            while not (done or success) and steps < job.horizon:
                assert obs is not None
                chunk, views = agent.plan(obs)
                plan: dict[str, Any] = {
                    REC_PLAN_STEP: steps,
                    REC_PLAN_VIEWS: {str(v): sub.to_json() for v, sub in views.items()},
                }
                # Optional per-plan attributions (PolicyAgent(grad_cam=True)); other agents
                # have no such attribute, so the RolloutAgent protocol is unchanged.
                grad_cam = getattr(agent, "last_grad_cam", None)
                if grad_cam is not None:
                    plan[REC_PLAN_GRAD_CAM] = {str(cam): dict(x) for cam, x in grad_cam.items()}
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
    except EnvInstabilityError as err:
        failure = err.failure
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


def check_agent(agent: Any) -> None:
    """Raise a :class:`TypeError` unless ``agent`` has ``reset()`` and ``plan(obs)``."""
    for name in ("reset", "plan"):
        if not callable(getattr(agent, name, None)):
            raise TypeError(
                f"agent_factory() returned {type(agent).__name__}, which has no {name}(); "
                "a RolloutAgent needs reset() and plan(obs)"
            )


def iter_local_records(
    jobs: list[EpisodeJob], factory: Callable[[], RolloutAgent], cfg: EpisodeConfig
) -> Iterator[dict[str, Any]]:
    """Records of ``jobs`` run in this process, in order (environments kept between calls:
    :func:`local_pool`, :func:`close_envs`)."""
    cfg.env_factory.prepare()
    agent = factory()
    check_agent(agent)
    pool = local_pool(cfg.cameras, cfg.image_size, cfg.env_factory)
    for job in jobs:
        yield run_episode(agent, pool, job, cfg)
