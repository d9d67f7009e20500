"""The runner against a fake environment of the protocol: no simulator.

:mod:`episode_fakes` holds a numpy environment whose episode of seed ``s`` succeeds at step
``8 + s`` under :class:`~episode_fakes.ConstAgent`; factory settings make it report an
instability at a given step or raise from a step. Records are checked against that rule,
in this process and with two spawned workers.
"""

from __future__ import annotations

import functools
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import episode_fakes
from episode_fakes import (
    ACTION_DIM,
    DISTRACTORS,
    ConstAgent,
    FakeEnvFactory,
    NeverCalledFactory,
    NotAnEnvFactory,
    instruction_of,
)
from test_runner_agents import NanAgent

from sir_pyg.constants import (
    FAILURE_EXCEPTION,
    FAILURE_NAN_ACTION,
    REC_EPISODE_ID,
    REC_PLAN_GRAD_CAM,
    REC_PLANS,
    REC_WALL_TIME,
)
from sir_pyg.envs.protocol import (
    FAILURE_INSTABILITY,
    EnvFactory,
    EnvSpec,
    RolloutEnv,
    conformance_errors,
)
from sir_pyg.eval import episode
from sir_pyg.eval.runner import RECORD_KEYS, RolloutResults, resolve_horizons, run
from sir_pyg.explain.records import parse_record

KW: dict[str, Any] = {"progress": False, "model": "fake", "train_seed": 1}
HORIZON = episode_fakes.TASKS["push_block"].horizon  # 12


def strip(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != REC_WALL_TIME} for r in records]


def expected(seed: int, horizon: int = HORIZON, chunk: int = 4) -> tuple[bool, int, list[int]]:
    """``(success, steps, plan steps)`` of a ConstAgent episode of ``seed``."""
    need = 8 + seed
    steps = min(need, horizon)
    return need <= horizon, steps, list(range(0, steps, chunk))


def _made(folder: Path) -> int:
    return len(list(folder.iterdir()))


@pytest.fixture(autouse=True)
def _fresh_pools() -> Any:
    """In-process runs keep environments per factory between runs: start and end empty."""
    episode.close_envs()
    yield
    episode.close_envs()


# --- the fake conforms -----------------------------------------------------------------------


def test_fake_environment_and_factory_implement_the_protocol() -> None:
    factory = FakeEnvFactory()
    factory.prepare()
    env = factory(EnvSpec("push_block", cameras=("cam",)))
    assert isinstance(env, RolloutEnv) and conformance_errors(env) == []
    assert isinstance(factory, EnvFactory) and conformance_errors(factory, EnvFactory) == []
    assert env.reset(seed=0, observe=False) is None
    for _ in range(7):
        assert env.step(np.full(ACTION_DIM, 0.5)).success is False
    result = env.step(np.full(ACTION_DIM, 0.5), observe=True)
    assert result.success and result.done and result.observation is not None
    _, reward, done, info = result  # gym-style unpacking
    assert (reward, done, info) == (1.0, True, {"success": True})


# --- records ---------------------------------------------------------------------------------


def test_records_follow_the_environment_in_process(tmp_path: Path) -> None:
    out = tmp_path / "results.jsonl"
    made = tmp_path / "made"
    made.mkdir()
    factory = FakeEnvFactory(made_dir=str(made))
    results = run(
        ConstAgent, "push_block", 6, distractors=[0, 2], out=out, env_factory=factory, **KW
    )
    assert len(results) == 12 and _made(made) == 2  # one env per distractor count
    lines = out.read_text().splitlines()
    assert [list(json.loads(x)) for x in lines] == [list(RECORD_KEYS)] * 12
    assert strip([json.loads(x) for x in lines]) == strip(results.records)
    for rec in results:
        seed, d = rec["seed"], rec["distractors"]
        success, steps, plans = expected(seed)
        assert (rec["success"], rec["steps"], rec["failure"]) == (success, steps, None), seed
        assert [p["step"] for p in rec[REC_PLANS]] == plans
        assert rec[REC_EPISODE_ID] == f"fake|1|push_block|{seed}|{d}"
        assert rec["family"] == "push" and rec["instruction"] == instruction_of(seed)
        assert rec["relevant"] == ["block", "robot"]
        assert rec["distractor_names"] == list(DISTRACTORS[:d])
        seen = {n for p in rec[REC_PLANS] for v in p["views"].values() for n in v["names"]}
        assert seen == {"robot", "block", *DISTRACTORS[:d]}
    assert [(r["distractors"], r["seed"]) for r in results] == [
        (d, s) for d in (0, 2) for s in range(6)
    ]
    assert results.success_rate() == 10 / 12 and results.failures() == {}


def test_families_and_horizons_come_from_the_factory() -> None:
    factory = FakeEnvFactory()
    results = run(ConstAgent, "push", 1, seeds=[5], env_factory=factory, **KW)
    assert [r["task"] for r in results] == ["push_block", "push_far"]  # the family, sorted
    # seed 5 needs 13 steps: over push_block's 12, within push_far's 20
    assert [(r["success"], r["steps"]) for r in results] == [(False, 12), (True, 13)]
    assert resolve_horizons(["push_block", "push_far", "wait"], {"push": 9}, factory) == {
        "push_block": 9,
        "push_far": 9,
        "wait": 5,
    }
    assert resolve_horizons(["push_far"], {"push": 9, "push_far": 30}, factory) == {"push_far": 30}
    with pytest.raises(ValueError, match=r"horizons: unknown key\(s\) \['lift'\]"):
        resolve_horizons(["push_far"], {"lift": 9}, factory)


def test_two_workers_give_the_same_records_and_a_second_run_does_nothing(
    tmp_path: Path,
) -> None:
    factory = FakeEnvFactory()
    local = run(
        ConstAgent, ["push_block", "wait"], 4, distractors=[0, 1], env_factory=factory, **KW
    )
    out = tmp_path / "results.jsonl"
    results = run(
        ConstAgent,
        ["push_block", "wait"],
        4,
        distractors=[0, 1],
        workers=2,
        out=out,
        env_factory=factory,
        **KW,
    )
    assert strip(results.records) == strip(local.records)
    # The file holds the records in the order the workers finished them.
    on_disk = sorted(RolloutResults.load(out).records, key=lambda r: r["episode_id"])
    assert strip(on_disk) == strip(sorted(local.records, key=lambda r: r["episode_id"]))
    before = out.read_bytes()
    for workers in (1, 2):  # nothing to do: no agent is made, nothing is written
        again = run(
            NeverCalledFactory(),
            ["push_block", "wait"],
            4,
            distractors=[0, 1],
            workers=workers,
            out=out,
            env_factory=factory,
            **KW,
        )
        assert strip(again.records) == strip(results.records)
        assert out.read_bytes() == before


# --- failures --------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 2])
def test_instability_at_step_k_ends_the_episode_and_discards_the_env(
    tmp_path: Path, workers: int
) -> None:
    made = tmp_path / "made"
    made.mkdir()
    factory = FakeEnvFactory(unstable_at=5, made_dir=str(made))
    results = run(ConstAgent, "push_block", 3, workers=workers, env_factory=factory, **KW)
    for rec in results:
        assert rec["failure"] == f"{FAILURE_INSTABILITY}: state diverged at step 5"
        assert (rec["success"], rec["steps"]) == (False, 4)  # the unstable step is not counted
        assert [p["step"] for p in rec[REC_PLANS]] == [0, 4]
    assert _made(made) == 3  # a fresh env after each instability
    assert results.failures() == {FAILURE_INSTABILITY: 3}


def test_a_step_that_raises_is_an_exception_or_an_instability() -> None:
    (rec,) = run(ConstAgent, "push_block", 1, env_factory=FakeEnvFactory(raise_at=3), **KW)
    assert rec["failure"] == f"{FAILURE_EXCEPTION}: RuntimeError: fake sim broke at step 3"
    assert (rec["success"], rec["steps"]) == (False, 2)
    (rec,) = run(ConstAgent, "push_block", 1, env_factory=FakeEnvFactory(blow_up_at=6), **KW)
    assert rec["failure"] == f"{FAILURE_INSTABILITY}: FloatingPointError: overflow at step 6"
    assert (rec["success"], rec["steps"]) == (False, 5)


class _NanAtSecondPlan(ConstAgent):
    def plan(self, obs: Any) -> Any:
        chunk, views = super().plan(obs)
        if self.plans == 2:
            chunk[1, 0] = np.nan
        return chunk, views


def test_nan_and_wrong_shape_actions_with_any_environment() -> None:
    (rec,) = run(_NanAtSecondPlan, "push_block", 1, env_factory=FakeEnvFactory(), **KW)
    assert (rec["failure"], rec["steps"], len(rec[REC_PLANS])) == (FAILURE_NAN_ACTION, 4, 2)
    seven_d = functools.partial(NanAgent, 1)  # the tabletop's 7-d actions; the fake takes 2
    (rec,) = run(seven_d, "wait", 1, env_factory=FakeEnvFactory(), **KW)
    assert rec["failure"] == (
        f"{FAILURE_EXCEPTION}: ValueError: agent.plan returned an action chunk of shape "
        f"(10, 7); expected [T >= 1, {ACTION_DIM}]"
    )


class _GradCamAgent(ConstAgent):
    """:class:`ConstAgent` that leaves a Grad-CAM summary of each plan (its plan count as
    the share), as ``PolicyAgent(grad_cam=True)`` does."""

    def plan(self, obs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        chunk, views = super().plan(obs)
        self.last_grad_cam = {"cam": {"share": self.plans / 10, "relevant_area": 0.25}}
        return chunk, views


def test_an_agents_grad_cam_summary_is_recorded_with_its_plan() -> None:
    (rec,) = run(_GradCamAgent, "push_block", 1, env_factory=FakeEnvFactory(), **KW)
    plans = rec[REC_PLANS]
    assert len(plans) == len(expected(0)[2]) == 2
    assert [p[REC_PLAN_GRAD_CAM] for p in plans] == [
        {"cam": {"share": share, "relevant_area": 0.25}} for share in (0.1, 0.2)
    ]
    parsed = parse_record(json.loads(json.dumps(rec)))
    assert [p.grad_cam["cam"].share for p in parsed.plans if p.grad_cam] == [0.1, 0.2]
    (plain,) = run(ConstAgent, "push_block", 1, env_factory=FakeEnvFactory(), **KW)
    assert all(REC_PLAN_GRAD_CAM not in p for p in plain[REC_PLANS])  # agents without it


# --- bad factories ---------------------------------------------------------------------------


def test_a_factory_that_makes_no_environment_is_named() -> None:
    with pytest.raises(
        TypeError, match=r"returned 'object', which does not implement RolloutEnv: no member"
    ):
        run(ConstAgent, "wait", 1, env_factory=NotAnEnvFactory(), **KW)
    with pytest.raises(RuntimeError, match=r"(?s)a rollout worker failed.*does not implement"):
        run(ConstAgent, "wait", 1, processes=True, env_factory=NotAnEnvFactory(), **KW)


def test_bad_env_factory_arguments() -> None:
    with pytest.raises(TypeError, match=r"does not implement EnvFactory: no member 'tasks'"):
        run(ConstAgent, "wait", 1, env_factory=object(), **KW)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"unknown task or family 'lift_red_cube'.*push_far"):
        run(ConstAgent, "lift_red_cube", 1, env_factory=FakeEnvFactory(), **KW)
    with pytest.raises(ValueError, match=r"distractors must be in 0\.\.2, got 3"):
        run(ConstAgent, "wait", 1, distractors=3, env_factory=FakeEnvFactory(), **KW)

    class LocalFactory(FakeEnvFactory):  # a local class cannot be pickled
        pass

    with pytest.raises(TypeError, match=r"env_factory .* must be picklable"):
        run(ConstAgent, "wait", 1, workers=2, env_factory=LocalFactory(), **KW)


def test_the_runner_imports_no_simulator(tmp_path: Path) -> None:
    """With a fake environment neither robosuite nor MuJoCo is imported, and no module of
    sir_pyg.eval names their internals."""
    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from episode_fakes import ConstAgent, FakeEnvFactory\n"
        "from sir_pyg.eval.runner import run\n"
        "r = run(ConstAgent, 'push_block', 2, env_factory=FakeEnvFactory(), progress=False)\n"
        "assert [x['steps'] for x in r] == [8, 9]\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('mujoco', 'robosuite')))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert proc.stdout.strip() == "[]"
    root = Path(episode.__file__).parent
    for path in sorted(root.glob("*.py")):
        text = path.read_text()
        for word in ("import mujoco", "import robosuite", "from robosuite", "from mujoco", ".sim."):
            assert word not in text, f"{path.name} uses {word!r}"


def test_fake_env_is_made_only_after_prepare(tmp_path: Path) -> None:
    """Workers run the factory's prepare() before making the agent and the environment
    (FakeEnv refuses to exist in a process that skipped it)."""
    results = run(ConstAgent, "wait", 2, workers=2, env_factory=FakeEnvFactory(), **KW)
    assert [(r["failure"], r["steps"]) for r in results] == [(None, 5), (None, 5)]


# --- workers that never answer ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("agent", "reason"),
    [
        (episode_fakes.StallingAgent, "timed out after 4 s"),
        (episode_fakes.ForkThenDieAgent, "killed by signal SIGKILL"),
    ],
)
def test_a_worker_that_hangs_or_dies_unseen_is_recorded_not_waited_for(
    agent: type, reason: str
) -> None:
    """Two rollout workers; in seed 1's episode one worker either hangs alive or dies with
    its descriptors held open by a forked child (so no end-of-file and no sentinel tell
    the parent). The run ends anyway: seed 1 is retried once, then recorded as a worker
    crash with both reasons; seed 0 and every other task finish normally."""
    start = time.monotonic()
    results = run(
        agent,
        ["push_block", "wait"],
        2,
        workers=2,
        env_factory=FakeEnvFactory(),
        episode_timeout=4.0,
        **KW,
    )
    assert time.monotonic() - start < 120
    by_key = {(r["task"], r["seed"]): r for r in results}
    for task in ("push_block", "wait"):
        assert by_key[(task, 0)]["failure"] is None
        failure = by_key[(task, 1)]["failure"]
        assert failure.startswith("worker_crash: worker process died twice"), failure
        assert failure.count(reason) == 2, failure
