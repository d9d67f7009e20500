"""A numpy-only environment of the protocol, its factory and agents for ``test_episode.py``.

Spawned workers unpickle these by module name, so they live at module level here. The
environment is deterministic: every step adds the action's sum to a running total, and the
task succeeds once the total exceeds ``threshold + seed``; with :class:`ConstAgent` (0.5 in
both action components) an episode of seed ``s`` succeeds at step ``8 + s``. Nothing here is
a test.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from test_runner_agents import ViewSubgraph, views_of  # same folder, on sys.path

from sir_pyg.data.observation import CameraFrame, Observation
from sir_pyg.envs.protocol import (
    EnvInstabilityError,
    EnvSpec,
    StepResult,
    TaskInfo,
    resolve_task_names,
)

ACTION_DIM = 2
CAMERA = "cam"
ROBOT, BLOCK = "robot", "block"
DISTRACTORS = ("crate", "ball")
#: Task id → description; ``push_block`` ends after 12 steps, ``push_far`` after 20.
TASKS: Mapping[str, TaskInfo] = MappingProxyType(
    {
        "push_block": TaskInfo(
            "push_block", "push", "push the block", frozenset({ROBOT, BLOCK}), 12
        ),
        "push_far": TaskInfo(
            "push_far", "push", "push the block far", frozenset({ROBOT, BLOCK}), 20
        ),
        "wait": TaskInfo("wait", "idle", "wait", frozenset({ROBOT}), 5),
    }
)
#: Set by :meth:`FakeEnvFactory.prepare`; a :class:`FakeEnv` refuses to exist without it.
PREPARED = False


def instruction_of(seed: int) -> str:
    """The instruction the environment words for episode ``seed`` (it varies per episode)."""
    return "push the block" if seed % 2 == 0 else "shove the block"


class FakeEnv:
    """A :class:`~sir_pyg.envs.protocol.RolloutEnv` in numpy: see the module docstring.

    Args:
        spec: the episode spec.
        factory: the factory that made it (its failure settings).
    """

    def __init__(self, spec: EnvSpec, factory: FakeEnvFactory) -> None:
        if not PREPARED:
            raise RuntimeError("FakeEnvFactory.prepare() was not called in this process")
        self.spec, self.factory = spec, factory
        self.seed, self.t, self.total = 0, 0, 0.0
        self.renders = 0
        self._unstable = False
        self.closed = False

    @property
    def task(self) -> str:
        return self.spec.task

    @property
    def instruction(self) -> str:
        return instruction_of(self.seed)

    @property
    def relevant(self) -> frozenset[str]:
        return TASKS[self.spec.task].relevant

    @property
    def action_dim(self) -> int:
        return ACTION_DIM

    def reset(self, seed: int | None = None, observe: bool | None = None) -> Observation | None:
        self.seed = 0 if seed is None else int(seed)
        self.t, self.total, self._unstable = 0, 0.0, False
        return self.observation() if observe is None or observe else None

    def step(self, action: np.ndarray, observe: bool | None = None) -> StepResult:
        self.t += 1
        if self.t == self.factory.raise_at:
            raise RuntimeError(f"fake sim broke at step {self.t}")
        if self.t == self.factory.blow_up_at:
            raise FloatingPointError(f"overflow at step {self.t}")
        self.total += float(np.sum(action))
        if self.t == self.factory.unstable_at:
            self._unstable = True
        success = self.is_success()
        obs = self.observation() if observe else None
        return StepResult(obs, float(success), success, {"success": success})

    def observation(self) -> Observation:
        self.renders += 1
        n = 2 + self.spec.distractors  # robot, block, distractors: one column each
        seg = np.zeros((4, 4), dtype=np.int32)
        seg[:, :n] = np.arange(1, n + 1)
        frame = CameraFrame(
            rgb=np.full((4, 4, 3), (self.seed * 10 + self.t) % 256, dtype=np.uint8),
            depth=np.ones((4, 4), dtype=np.float32),
            segmentation=seg,
            intrinsics=np.eye(3),
            extrinsics=np.eye(4),
        )
        names = {1: ROBOT, 2: BLOCK}
        names.update({3 + i: d for i, d in enumerate(DISTRACTORS[: self.spec.distractors])})
        return Observation(
            cameras={cam: frame for cam in self.spec.cameras},
            id_to_name=names,
            instruction=self.instruction,
            task=self.task,
            relevant=self.relevant,
        )

    def is_success(self) -> bool:
        return self.total > self.factory.threshold + self.seed

    def instability(self, error: BaseException | None = None) -> EnvInstabilityError | None:
        if error is not None:
            if isinstance(error, FloatingPointError):
                return EnvInstabilityError(f"{type(error).__name__}: {error}")
            return None
        if self._unstable:
            self._unstable = False
            return EnvInstabilityError(f"state diverged at step {self.t}")
        return None

    def close(self) -> None:
        self.closed = True


@dataclass(frozen=True)
class FakeEnvFactory:
    """Makes :class:`FakeEnv` environments.

    Args:
        threshold: success once the action total exceeds ``threshold + seed``.
            (default: ``7.5``)
        unstable_at: the step after which :meth:`FakeEnv.instability` reports.
            (default: ``None``, never)
        raise_at: the step that raises ``RuntimeError``. (default: ``None``, none)
        blow_up_at: the step that raises ``FloatingPointError`` (an instability).
            (default: ``None``, none)
        made_dir: a folder receiving one file per environment made (counted across
            processes). (default: ``None``)
    """

    threshold: float = 7.5
    unstable_at: int | None = None
    raise_at: int | None = None
    blow_up_at: int | None = None
    made_dir: str | None = None

    @property
    def tasks(self) -> Mapping[str, TaskInfo]:
        return TASKS

    @property
    def default_cameras(self) -> tuple[str, ...]:
        return (CAMERA,)

    @property
    def max_distractors(self) -> int:
        return len(DISTRACTORS)

    def resolve_tasks(self, names: str | Sequence[str], what: str = "tasks") -> list[str]:
        return resolve_task_names(TASKS, names, what)

    def distractor_names(self, count: int) -> list[str]:
        if not 0 <= count <= len(DISTRACTORS):
            raise ValueError(f"distractors must be in 0..{len(DISTRACTORS)}, got {count}")
        return list(DISTRACTORS[:count])

    def prepare(self) -> None:
        global PREPARED
        PREPARED = True

    def __call__(self, spec: EnvSpec) -> FakeEnv:
        if self.made_dir is not None:
            (Path(self.made_dir) / f"{spec.task}.{os.getpid()}.{uuid.uuid4().hex}").touch()
        return FakeEnv(spec, self)


@dataclass(frozen=True)
class NotAnEnvFactory(FakeEnvFactory):
    """Makes something that is not an environment."""

    def __call__(self, spec: EnvSpec) -> Any:  # type: ignore[override]
        return object()


class ConstAgent:
    """The same action (``value`` in every component) ``chunk`` times per plan."""

    def __init__(self, value: float = 0.5, chunk: int = 4) -> None:
        self.value, self.chunk = value, chunk
        self.resets = self.plans = 0

    def reset(self) -> None:
        self.resets += 1

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]:
        self.plans += 1
        return np.full((self.chunk, ACTION_DIM), self.value), views_of(obs)


class NeverCalledFactory:
    """An agent factory that fails when called: a run with nothing to do never calls it."""

    def __call__(self) -> ConstAgent:
        raise AssertionError("agent factory called although every episode is in the file")


class StallingAgent(ConstAgent):
    """:class:`ConstAgent` that never returns from a plan of an odd seed's episode (a
    worker stuck alive: the parent must time it out, not wait for it)."""

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]:
        if obs.instruction == instruction_of(1):
            import time

            time.sleep(3600)
        return super().plan(obs)


class ForkThenDieAgent(ConstAgent):
    """:class:`ConstAgent` whose worker, in an odd seed's episode, forks a child that holds the
    worker's descriptors (sockets, exit sentinel) and then SIGKILLs itself: the death is
    then invisible to a parent that waits only for end-of-file or the sentinel."""

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]:
        if obs.instruction == instruction_of(1):
            import signal
            import time

            if os.fork() == 0:  # the child keeps every inherited descriptor open
                time.sleep(60)
                os._exit(0)
            os.kill(os.getpid(), signal.SIGKILL)
        return super().plan(obs)
