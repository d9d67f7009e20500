"""The environment protocol: its value types, the conformance check, and the tabletop
suite's implementation (TabletopTask, TabletopEnvFactory, the MuJoCo instability check)."""

from __future__ import annotations

import importlib.util
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sir_pyg.constants import FAILURE_MUJOCO
from sir_pyg.envs.make_env import (
    DEFAULT_CAMERAS,
    EVAL_HORIZONS,
    MujocoInstabilityError,
    MujocoStability,
    TabletopEnvFactory,
    TabletopTask,
)
from sir_pyg.envs.protocol import (
    FAILURE_INSTABILITY,
    EnvFactory,
    EnvInstabilityError,
    EnvSpec,
    RolloutEnv,
    StepResult,
    TaskInfo,
    conformance_errors,
    resolve_task_names,
)
from sir_pyg.envs.scene import DISTRACTOR_OBJECTS
from sir_pyg.envs.tasks import TASKS, resolve_tasks

needs_robosuite = pytest.mark.skipif(
    importlib.util.find_spec("robosuite") is None, reason="needs robosuite"
)


# --- value types -----------------------------------------------------------------------------


def test_step_result_unpacks_like_a_gym_step_and_reports_success() -> None:
    result = StepResult(None, 1.0, True, {"success": True, "other": 3})
    obs, reward, done, info = result
    assert (obs, reward, done, info) == (None, 1.0, True, {"success": True, "other": 3})
    assert result.success is True and isinstance(result, tuple)
    with pytest.raises(KeyError, match=r"StepResult\.info has no 'success' \(keys \['x'\]\)"):
        _ = StepResult(None, 0.0, False, {"x": 1}).success


def test_instability_failure_text_names_its_kind() -> None:
    assert EnvInstabilityError("diverged").failure == f"{FAILURE_INSTABILITY}: diverged"
    assert FAILURE_INSTABILITY == "instability"
    err = MujocoInstabilityError("Nan in QVEL")
    assert isinstance(err, EnvInstabilityError) and isinstance(err, RuntimeError)
    assert err.failure == f"{FAILURE_MUJOCO}: Nan in QVEL" == "mujoco_instability: Nan in QVEL"


# --- the conformance check -------------------------------------------------------------------


class _Partial:
    task = "t"

    def step(self, a: Any) -> None: ...

    def reset(self, seed: int | None, observe: bool | None = None) -> None: ...

    def close(self, force: bool) -> None: ...


def test_conformance_errors_name_missing_members_and_bad_parameters() -> None:
    errors = conformance_errors(_Partial)
    for name in ("instruction", "relevant", "action_dim", "observation", "is_success"):
        assert f"no member {name!r}" in errors
    assert "no member 'task'" not in errors
    assert "step(): no parameter 'action'" in errors
    assert "reset(): parameter 'seed' needs a default" in errors
    assert "close(): extra parameter 'force' has no default" in errors
    assert conformance_errors(TabletopTask) == []


def test_conformance_counts_instance_attributes_and_annotations() -> None:
    class Annotated:
        task: str  # set in __init__, declared on the class

    class WithInstanceAttr:
        def __init__(self) -> None:
            self.task = "t"

    assert "no member 'task'" not in conformance_errors(Annotated)
    assert "no member 'task'" in conformance_errors(WithInstanceAttr)
    assert "no member 'task'" not in conformance_errors(WithInstanceAttr())


def test_resolve_task_names_ids_families_all() -> None:
    catalog = {
        name: TaskInfo(name, family, "", frozenset(), 10)
        for name, family in (("b1", "b"), ("a2", "a"), ("a1", "a"))
    }
    assert resolve_task_names(catalog, "a") == ["a1", "a2"]
    assert resolve_task_names(catalog, ["b1", "a", "a1"]) == ["b1", "a1", "a2"]
    assert resolve_task_names(catalog, "all") == ["a1", "a2", "b1"]
    with pytest.raises(
        ValueError, match=r"jobs: unknown task or family 'c'; families: \['a', 'b'\]"
    ):
        resolve_task_names(catalog, ["a", "c"], what="jobs")
    with pytest.raises(ValueError, match="tasks: give at least one task id"):
        resolve_task_names(catalog, [])


# --- the tabletop factory --------------------------------------------------------------------


def test_tabletop_factory_describes_the_suite() -> None:
    factory = TabletopEnvFactory()
    assert isinstance(factory, EnvFactory) and conformance_errors(factory, EnvFactory) == []
    assert pickle.loads(pickle.dumps(factory)) == factory and hash(factory) == hash(
        TabletopEnvFactory()
    )
    assert set(factory.tasks) == set(TASKS)
    for name, info in factory.tasks.items():
        spec = TASKS[name]
        assert (info.name, info.family, info.instruction, info.relevant) == (
            name,
            spec.family,
            spec.instruction,
            spec.relevant,
        )
        assert info.horizon == EVAL_HORIZONS[spec.family]
    for names in ("lift", "all", ["place", "lift_red_cube"]):
        assert factory.resolve_tasks(names) == resolve_tasks(names)
        assert resolve_task_names(factory.tasks, names) == resolve_tasks(names)
    assert factory.default_cameras == DEFAULT_CAMERAS
    assert factory.max_distractors == len(DISTRACTOR_OBJECTS)
    assert factory.distractor_names(3) == [o.name for o in DISTRACTOR_OBJECTS[:3]]
    assert factory.distractor_names(0) == []
    with pytest.raises(ValueError, match=r"distractors must be in 0\.\.9, got 10"):
        factory.distractor_names(10)


# --- TabletopTask ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def physics_env() -> Any:
    pytest.importorskip("robosuite")
    from sir_pyg.envs.make_env import make_env

    env = make_env("lift_red_cube", seed=0, render=False, horizon=50)
    yield env
    env.close()


@needs_robosuite
def test_tabletop_task_implements_the_protocol(physics_env: TabletopTask) -> None:
    env = physics_env
    assert isinstance(env, RolloutEnv) and conformance_errors(env) == []
    assert env.reset(seed=0, observe=False) is None
    result = env.step(np.zeros(env.action_dim), observe=False)
    assert isinstance(result, StepResult) and result.observation is None
    assert result.success is env.is_success() is False and result.done is False
    assert env.instability() is None


@needs_robosuite
def test_tabletop_instability_reads_mujoco_warnings(
    physics_env: TabletopTask, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    env = physics_env
    env.reset(seed=0, observe=False)
    env.step(np.zeros(env.action_dim), observe=False)
    assert env.instability() is None
    env.env.sim.data.qvel[:] = 1e30
    env.step(np.zeros(env.action_dim), observe=False)
    found = env.instability()
    assert isinstance(found, MujocoInstabilityError)
    assert found.failure.startswith(f"{FAILURE_MUJOCO}: Nan, Inf or huge value in QVEL")
    env.reset(seed=0, observe=False)  # a reset takes a new baseline
    env.step(np.zeros(env.action_dim), observe=False)
    assert env.instability() is None


def test_mujoco_errors_are_classified_by_module_or_text() -> None:
    class FatalError(Exception):
        pass

    FatalError.__module__ = "mujoco._errors"
    found = MujocoStability.classify(FatalError("mj_stackAlloc: insufficient memory"))
    assert found is not None
    assert found.failure == f"{FAILURE_MUJOCO}: FatalError: mj_stackAlloc: insufficient memory"
    found = MujocoStability.classify(ValueError("qacc went NaN"))
    assert found is not None and found.failure == f"{FAILURE_MUJOCO}: ValueError: qacc went NaN"
    assert MujocoStability.classify(ValueError("action has the wrong shape")) is None


def test_tabletop_factory_makes_a_rendering_env_of_the_spec() -> None:
    pytest.importorskip("robosuite")
    env = TabletopEnvFactory()(EnvSpec("lift_red_cube", 2, 40, ("agentview_left",), 32))
    try:
        assert isinstance(env, TabletopTask) and env.render and env.env.horizon == 40
        assert env.cameras == ("agentview_left",) and env.image_size == (32, 32)
        obs = env.reset(seed=0, observe=True)
        assert obs is not None and obs.cameras["agentview_left"].rgb.shape == (32, 32, 3)
        names = set(obs.id_to_name.values())
        assert {o.name for o in DISTRACTOR_OBJECTS[:2]} <= names
    finally:
        env.close()
