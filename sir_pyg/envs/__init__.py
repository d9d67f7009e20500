"""Embedded simulator suite: language-conditioned robosuite tabletop tasks.

``make_env(task, seed, ...)`` gives a seeded task whose observations follow
:mod:`sir_pyg.data.observation`. robosuite is imported only when an env is made
(``pip install sir_pyg[sim]``). :mod:`sir_pyg.envs.protocol` is the environment protocol the
rollout runner evaluates (:class:`TabletopTask` and the RoboCasa adapter implement it).
"""

from __future__ import annotations

from sir_pyg.envs.make_env import (
    CAMERAS,
    MujocoInstabilityError,
    TabletopEnvFactory,
    TabletopTask,
    make_env,
)
from sir_pyg.envs.protocol import (
    EnvFactory,
    EnvInstabilityError,
    EnvSpec,
    RolloutEnv,
    StepResult,
    TaskInfo,
    conformance_errors,
)
from sir_pyg.envs.tasks import FAMILIES, TASKS, TaskSpec, get_task, resolve_tasks

__all__ = [
    "CAMERAS",
    "FAMILIES",
    "TASKS",
    "EnvFactory",
    "EnvInstabilityError",
    "EnvSpec",
    "MujocoInstabilityError",
    "RolloutEnv",
    "StepResult",
    "TabletopEnvFactory",
    "TabletopTask",
    "TaskInfo",
    "TaskSpec",
    "conformance_errors",
    "get_task",
    "make_env",
    "resolve_tasks",
]
