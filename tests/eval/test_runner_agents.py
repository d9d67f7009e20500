"""Scripted rollout agents for the runner tests (importable by spawned workers).

Workers unpickle these by module name, so they live at module level here. Every agent's
views are computed from the observation (instance names seen by each camera), so records
depend on the rendered frames as a real policy's would. :class:`View` mirrors
:class:`~sir_pyg.policies.base.ViewSubgraph` (same fields, same ``to_json``; checked in
``test_runner.py``) so that spawned workers need not import torch. Nothing here is a test.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from sir_pyg.data.observation import Observation

ACTION_DIM = 7


@dataclass
class View:
    """ViewSubgraph's fields and JSON form, without importing torch."""

    names: list[str]
    kept: list[bool]
    score: list[float]
    weight: list[float]

    def to_json(self) -> dict[str, Any]:
        return {"names": self.names, "kept": self.kept, "score": self.score, "weight": self.weight}


ViewSubgraph = View


def views_of(obs: Observation) -> dict[str, ViewSubgraph]:
    """Per camera: the visible instance names; kept = relevant; score 1/0; weight = score."""
    out = {}
    for cam, frame in obs.cameras.items():
        ids = np.unique(frame.segmentation)
        names = sorted({obs.id_to_name[int(i)] for i in ids if int(i) in obs.id_to_name})
        kept = [n in obs.relevant for n in names]
        score = [1.0 if k else 0.0 for k in kept]
        out[cam] = ViewSubgraph(names=names, kept=kept, score=score, weight=list(score))
    return out


class ZeroAgent:
    """Zero arm motion, gripper open, ``chunk`` actions per plan; counts its calls."""

    def __init__(self, chunk: int = 10) -> None:
        self.chunk = chunk
        self.resets = 0
        self.plans = 0

    def reset(self) -> None:
        self.resets += 1

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]:
        self.plans += 1
        action = np.zeros((self.chunk, ACTION_DIM))
        action[:, -1] = -1.0
        return action, views_of(obs)


class NanAgent(ZeroAgent):
    """Zero actions for ``good`` plans, then a chunk holding one NaN (or inf)."""

    def __init__(self, good: int = 0, value: float = float("nan")) -> None:
        super().__init__()
        self.good, self.value = good, value
        self._n = 0

    def reset(self) -> None:
        self._n = 0

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]:
        chunk, views = super().plan(obs)
        self._n += 1
        if self._n > self.good:
            chunk[3, 1] = self.value
        return chunk, views


class RaisingAgent(ZeroAgent):
    """Raises ``RuntimeError("boom at plan N")`` at its second plan of an episode."""

    def reset(self) -> None:
        self._n = 0

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]:
        self._n += 1
        if self._n == 2:
            raise RuntimeError(f"boom at plan {self._n}")
        return super().plan(obs)


class WrongShapeAgent(ZeroAgent):
    """Returns ``[10, 3]`` chunks (the env takes 7-d actions)."""

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]:
        return np.zeros((10, 3)), views_of(obs)


class CrashAgent(ZeroAgent):
    """Kills its process (``os._exit(3)``) in ``reset`` the first ``crashes`` times overall.

    The count is kept as files in ``marker_dir`` (shared by every worker process).
    """

    def __init__(self, marker_dir: str, crashes: int) -> None:
        super().__init__()
        self.marker_dir, self.crashes = marker_dir, crashes

    def reset(self) -> None:
        d = Path(self.marker_dir)
        n = len(list(d.glob("crash_*")))
        if n < self.crashes:
            (d / f"crash_{n}").touch()
            os._exit(3)


class ReplayAgent:
    """Replays a fixed action sequence in ``chunk``-sized plans (zeros once it runs out)."""

    def __init__(self, actions: np.ndarray, chunk: int = 10) -> None:
        self.actions, self.chunk = np.asarray(actions, dtype=np.float64), chunk
        self._t = 0

    def reset(self) -> None:
        self._t = 0

    def plan(self, obs: Observation) -> tuple[np.ndarray, dict[str, ViewSubgraph]]:
        part = self.actions[self._t : self._t + self.chunk]
        if len(part) < self.chunk:
            pad = np.zeros((self.chunk - len(part), self.actions.shape[1]))
            part = np.concatenate([part, pad])
        self._t += self.chunk
        return part, views_of(obs)


class HeavyFactory:
    """Makes a :class:`ZeroAgent`, carrying ``megabytes`` of payload as a checkpoint's
    weights would (the pickled factory is then larger than a pipe's buffer)."""

    def __init__(self, megabytes: int) -> None:
        self.payload = os.urandom(megabytes << 20)

    def __call__(self) -> ZeroAgent:
        return ZeroAgent()
