"""Embedded simulator suite: language-conditioned robosuite tabletop tasks.

``make_env(task, seed, ...)`` gives a seeded task whose observations follow
:mod:`sir_pyg.data.observation`. robosuite is imported only when an env is made
(``pip install sir_pyg[sim]``).
"""

from __future__ import annotations

from sir_pyg.envs.make_env import CAMERAS, TabletopTask, make_env
from sir_pyg.envs.tasks import FAMILIES, TASKS, TaskSpec, get_task, resolve_tasks

__all__ = [
    "CAMERAS",
    "FAMILIES",
    "TASKS",
    "TabletopTask",
    "TaskSpec",
    "get_task",
    "make_env",
    "resolve_tasks",
]
