"""Rollout runner: records, resume, failures, rendering schedule, worker processes.

Real robosuite episodes, kept short (32 × 32 images, 60-step lift horizon); in-process runs
share their environments through the runner's process-wide pool.
"""

from __future__ import annotations

import functools
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("robosuite")

from sir_pyg.constants import (
    FAILURE_EXCEPTION,
    FAILURE_MUJOCO,
    FAILURE_NAN_ACTION,
    FAILURE_WORKER_CRASH,
    REC_EPISODE_ID,
    REC_PLAN_FRAME,
    REC_PLANS,
    REC_WALL_TIME,
)
from sir_pyg.envs.make_env import DEFAULT_CAMERAS, TabletopEnvFactory, TabletopTask
from sir_pyg.envs.scene import DISTRACTOR_OBJECTS
from sir_pyg.envs.tasks import TASKS
from sir_pyg.eval import episode, runner
from sir_pyg.eval.runner import (
    DEFAULT_HORIZONS,
    RECORD_KEYS,
    RolloutResults,
    read_jsonl,
    resolve_horizons,
    run,
    write_jsonl,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_runner_agents import (
    CrashAgent,
    NanAgent,
    RaisingAgent,
    ReplayAgent,
    View,
    WrongShapeAgent,
    ZeroAgent,
)

TASK = "lift_red_cube"
HORIZON = 60
KW: dict[str, Any] = {"image_size": 32, "horizons": {TASK: HORIZON}, "progress": False}
AGENTS: list[ZeroAgent] = []


def make_zero() -> ZeroAgent:
    agent = ZeroAgent(10)
    AGENTS.append(agent)
    return agent


def strip(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != REC_WALL_TIME} for r in records]


@pytest.fixture(scope="module")
def zero_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """2 seeds × distractors {0, 2} of zero actions, frames saved, calls counted."""
    out = tmp_path_factory.mktemp("zero") / "results.jsonl"
    observations, observe_flags = [0], []
    real_obs, real_step = TabletopTask.observation, TabletopTask.step

    def counting_obs(self: TabletopTask) -> Any:
        observations[0] += 1
        return real_obs(self)

    def recording_step(self: TabletopTask, action: Any, observe: bool | None = None) -> Any:
        observe_flags.append(observe)
        return real_step(self, action, observe=observe)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(TabletopTask, "observation", counting_obs)
        mp.setattr(TabletopTask, "step", recording_step)
        results = run(
            make_zero,
            [TASK],
            2,
            distractors=[0, 2],
            out=out,
            model="sir",
            train_seed=7,
            save_frames=True,
            **KW,
        )
    return {
        "results": results,
        "out": out,
        "observations": observations[0],
        "observe_flags": observe_flags,
        "agent": AGENTS[-1],
    }


# --- records ---------------------------------------------------------------------------------


def test_view_mirror_matches_viewsubgraph() -> None:
    from sir_pyg.policies.base import PlanRecord, ViewSubgraph

    args = (["a", "b"], [True, False], [0.9, 0.1], [0.9, 0.0])
    assert View(*args).to_json() == ViewSubgraph(*args).to_json()
    plan = PlanRecord(step=3, views={"left": ViewSubgraph(*args)}).to_json()
    assert set(plan) == {"step", "views"}


def test_records_schema_and_values(zero_run: dict[str, Any]) -> None:
    results: RolloutResults = zero_run["results"]
    lines = zero_run["out"].read_text().splitlines()
    assert len(lines) == len(results) == 4
    spec = TASKS[TASK]
    for line, rec in zip(lines, results, strict=True):
        on_disk = json.loads(line)
        assert list(on_disk) == list(RECORD_KEYS)
        assert strip([on_disk]) == strip([rec])
        d, seed = rec["distractors"], rec["seed"]
        assert rec[REC_EPISODE_ID] == f"sir|7|{TASK}|{seed}|{d}"
        assert (rec["model"], rec["train_seed"], rec["task"]) == ("sir", 7, TASK)
        assert rec["family"] == "lift" and rec["instruction"] == spec.instruction
        assert rec["distractor_names"] == [o.name for o in DISTRACTOR_OBJECTS[:d]]
        assert rec["relevant"] == sorted(spec.relevant)
        assert rec["success"] is False and rec["failure"] is None
        assert rec["steps"] == HORIZON
        assert isinstance(rec[REC_WALL_TIME], float) and rec[REC_WALL_TIME] > 0
        # one plan per 10-step chunk, at the control step it was made
        assert [p["step"] for p in rec[REC_PLANS]] == list(range(0, HORIZON, 10))
        for plan in rec[REC_PLANS]:
            assert set(plan["views"]) == {"agentview_left", "agentview_right"}
            for view in plan["views"].values():
                n = len(view["names"])
                assert n > 0 and len(view["kept"]) == len(view["score"]) == n
                assert {nm for nm, k in zip(view["names"], view["kept"], strict=True) if k} <= set(
                    spec.relevant
                )
    # (task, seed, distractors) order, seeds 0..episodes-1
    assert [(r["distractors"], r["seed"]) for r in results] == [(0, 0), (0, 1), (2, 0), (2, 1)]
    # distractors appear in the scene the agent saw
    seen = {
        n for p in results.records[2][REC_PLANS] for v in p["views"].values() for n in v["names"]
    }
    assert seen & {o.name for o in DISTRACTOR_OBJECTS[:2]}


def test_frames_saved_per_plan(zero_run: dict[str, Any]) -> None:
    from PIL import Image

    root = zero_run["out"].parent
    for rec in zero_run["results"]:
        safe = runner.frame_dir_name(rec[REC_EPISODE_ID])
        for plan in rec[REC_PLANS]:
            assert plan[REC_PLAN_FRAME] == f"frames/{safe}/{plan['step']}.png"
            img = np.asarray(Image.open(root / plan[REC_PLAN_FRAME]))
            assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 0
    assert "|" not in runner.frame_dir_name("a|b c/d") and "/" not in runner.frame_dir_name("a/b")


def test_renders_once_per_plan_and_steps_without_rendering(zero_run: dict[str, Any]) -> None:
    results = zero_run["results"]
    plans = sum(len(r[REC_PLANS]) for r in results)
    assert zero_run["observations"] == plans == 4 * (HORIZON // 10)
    assert zero_run["agent"].plans == plans and zero_run["agent"].resets == 4
    assert len(zero_run["observe_flags"]) == 4 * HORIZON
    assert set(zero_run["observe_flags"]) == {False}


def test_results_load_and_rates(zero_run: dict[str, Any]) -> None:
    loaded = RolloutResults.load(zero_run["out"])
    assert strip(loaded.records) == strip(zero_run["results"].records)
    assert loaded.success_rate() == 0.0 and loaded.per_task() == {TASK: 0.0}
    assert len(loaded.select(distractors=2)) == 2 and loaded.failures() == {}
    assert np.isnan(loaded.success_rate(task="lift_green_cube"))
    assert "episodes=4" in repr(loaded)
    with pytest.raises(FileNotFoundError, match="no rollout results file"):
        RolloutResults.load(zero_run["out"].parent / "missing.jsonl")


# --- resume ----------------------------------------------------------------------------------


def test_resume_skips_finished_and_drops_truncated_line(
    zero_run: dict[str, Any], tmp_path: Path
) -> None:
    out = tmp_path / "results.jsonl"
    shutil.copy(zero_run["out"], out)
    data = out.read_bytes()
    last_start = data.rstrip(b"\n").rfind(b"\n") + 1
    out.write_bytes(data[: last_start + (len(data) - last_start) // 2])  # killed mid-write
    n_agents = len(AGENTS)
    with pytest.warns(UserWarning, match="unterminated last line"):
        results = run(
            make_zero, [TASK], 3, distractors=[0, 2], out=out, model="sir", train_seed=7, **KW
        )
    assert len(AGENTS) == n_agents + 1 and AGENTS[-1].resets == 3  # (2, 1), (0, 2), (2, 2)
    lines = out.read_text().splitlines()
    ids = [json.loads(x)[REC_EPISODE_ID] for x in lines]
    assert len(ids) == len(set(ids)) == len(results) == 6
    old = {r[REC_EPISODE_ID]: r for r in zero_run["results"].records[:3]}
    for rec in results:  # finished episodes are the old records, untouched
        if rec[REC_EPISODE_ID] in old:
            assert rec == old[rec[REC_EPISODE_ID]]
    # the re-run episode equals the one lost (same seed, same scene, same actions)
    lost = zero_run["results"].records[3]
    redo = results.by_id()[lost[REC_EPISODE_ID]]
    assert {k: v for k, v in redo.items() if k not in (REC_WALL_TIME, REC_PLANS)} == {
        k: v for k, v in lost.items() if k not in (REC_WALL_TIME, REC_PLANS)
    }
    # nothing left to do: no agent is even made
    again = run(make_zero, [TASK], 3, distractors=[0, 2], out=out, model="sir", train_seed=7, **KW)
    assert len(AGENTS) == n_agents + 1 and strip(again.records) == strip(results.records)
    assert out.read_text().count("\n") == 6


def test_read_jsonl_errors_and_duplicates(zero_run: dict[str, Any], tmp_path: Path) -> None:
    """Bad lines raise as in sir-explain (one validation: sir_pyg.explain.records), a
    repeated episode too; write_jsonl appends only new episodes."""
    good = zero_run["out"].read_text().splitlines()
    bad = tmp_path / "bad.jsonl"
    bad.write_text(good[0] + "\n{not json\n" + good[1] + "\n")
    with pytest.raises(ValueError, match=r"bad\.jsonl:2: invalid JSON"):
        read_jsonl(bad)
    rec = json.loads(good[0])
    del rec["steps"]
    bad.write_text(json.dumps(rec) + "\n")
    with pytest.raises(ValueError, match=r"bad\.jsonl:1: key 'steps': missing"):
        read_jsonl(bad)
    dup = tmp_path / "dup.jsonl"
    dup.write_text(good[0] + "\n" + good[0] + "\n" + good[1])  # no final newline: kept
    first = json.loads(good[0])["episode_id"]
    with pytest.raises(
        ValueError,
        match=rf"dup\.jsonl:2: key 'episode_id': episode {re.escape(repr(first))} .*"
        rf"already read at {re.escape(str(dup))}:1",
    ):
        read_jsonl(dup)
    ok = tmp_path / "ok.jsonl"
    ok.write_text(good[0] + "\n" + good[1])  # no final newline: a complete record, kept
    records, end = read_jsonl(ok)
    assert len(records) == 2 and end == ok.stat().st_size
    # write_jsonl appends only new ids and repairs the missing newline
    recs = [json.loads(x) for x in good]
    written = write_jsonl(ok, recs)
    assert [r[REC_EPISODE_ID] for r in written] == [r[REC_EPISODE_ID] for r in recs[2:]]
    assert len(read_jsonl(ok)[0]) == 4


def test_resume_drops_a_garbage_line_and_reruns_its_episode(
    zero_run: dict[str, Any], tmp_path: Path
) -> None:
    """A garbage line in the middle stops a resume (naming file, line and flag); with
    drop_invalid_lines it goes to <file>.rejected and its episode runs again."""
    out = tmp_path / "results.jsonl"
    lines = zero_run["out"].read_text().splitlines()
    out.write_text("\n".join([lines[0], lines[1][:50] + "#garbage", lines[2], lines[3]]) + "\n")
    before = out.read_bytes()
    kw = {"distractors": [0, 2], "out": out, "model": "sir", "train_seed": 7, **KW}
    n_agents = len(AGENTS)
    with pytest.raises(
        ValueError, match=r"results\.jsonl:2: invalid JSON.*drop_invalid_lines=True"
    ):
        run(make_zero, [TASK], 2, **kw)
    assert out.read_bytes() == before and len(AGENTS) == n_agents
    with pytest.warns(UserWarning, match=r"moved 1 invalid line\(s\) \(line 2\)"):
        results = run(make_zero, [TASK], 2, drop_invalid_lines=True, **kw)
    assert len(AGENTS) == n_agents + 1 and AGENTS[-1].resets == 1
    assert (out.parent / "results.jsonl.rejected").read_text() == lines[1][:50] + "#garbage\n"
    # the re-run episode equals the one lost (frames are not saved this time)
    assert [{k: v for k, v in r.items() if k != REC_PLANS} for r in strip(results.records)] == [
        {k: v for k, v in r.items() if k != REC_PLANS} for r in strip(zero_run["results"].records)
    ]
    ids = [json.loads(x)[REC_EPISODE_ID] for x in out.read_text().splitlines()]
    assert sorted(ids) == sorted(r[REC_EPISODE_ID] for r in results)


# --- failures --------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_nan_or_inf_action_is_a_failure(value: float) -> None:
    (rec,) = run(functools.partial(NanAgent, 1, value), [TASK], 1, **KW)
    assert rec["failure"] == FAILURE_NAN_ACTION and rec["success"] is False
    assert rec["steps"] == 10 and [p["step"] for p in rec[REC_PLANS]] == [0, 10]


def test_agent_exceptions_are_recorded() -> None:
    raising, wrong = run(RaisingAgent, [TASK], 1, **KW), run(WrongShapeAgent, [TASK], 1, **KW)
    assert raising.records[0]["failure"] == f"{FAILURE_EXCEPTION}: RuntimeError: boom at plan 2"
    assert raising.records[0]["steps"] == 10
    assert wrong.records[0]["failure"].startswith(
        f"{FAILURE_EXCEPTION}: ValueError: agent.plan returned an action chunk of shape (10, 3)"
    )
    assert wrong.records[0]["steps"] == 0 and len(wrong.records[0][REC_PLANS]) == 1


def test_no_full_garbage_collection_while_planning() -> None:
    """The control loop runs under processes.no_full_gc; thresholds come back afterwards."""
    import gc

    seen: list[int] = []

    class GcAgent(ZeroAgent):
        def plan(self, obs: Any) -> Any:
            seen.append(gc.get_threshold()[2])
            return super().plan(obs)

    before = gc.get_threshold()
    (rec,) = run(GcAgent, [TASK], 1, **KW)
    assert rec["failure"] is None and len(seen) == len(rec[REC_PLANS]) > 1
    assert min(seen) > 10**6 > before[2]
    assert gc.get_threshold() == before


def test_mujoco_instability_is_recorded(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    real_step = TabletopTask.step
    calls = [0]
    discarded: list[Any] = []

    def exploding_step(self: TabletopTask, action: Any, observe: bool | None = None) -> Any:
        calls[0] += 1
        if calls[0] == 3:
            self.env.sim.data.qvel[:] = 1e30
        return real_step(self, action, observe=observe)

    monkeypatch.setattr(TabletopTask, "step", exploding_step)
    monkeypatch.setattr(runner.EnvPool, "discard", lambda self, key: discarded.append(key))
    (rec,) = run(ZeroAgent, [TASK], 1, **KW)
    assert rec["failure"].startswith(f"{FAILURE_MUJOCO}: Nan, Inf or huge value in QVEL")
    assert rec["steps"] == 2 and discarded == [(TASK, 0, HORIZON)]

    def raising_step(self: TabletopTask, action: Any, observe: bool | None = None) -> Any:
        import mujoco

        raise mujoco.FatalError("mj_stackAlloc: insufficient memory")

    monkeypatch.setattr(TabletopTask, "step", raising_step)
    (rec,) = run(ZeroAgent, [TASK], 1, **KW)
    assert rec["failure"] == f"{FAILURE_MUJOCO}: FatalError: mj_stackAlloc: insufficient memory"
    monkeypatch.setattr(TabletopTask, "step", real_step)
    (rec,) = run(ZeroAgent, [TASK], 1, **KW)  # the env recovers on reset
    assert rec["failure"] is None and rec["steps"] == HORIZON


class _RecordingEnv:
    """Delegates to a TabletopTask and records the actions stepped."""

    def __init__(self, env: TabletopTask) -> None:
        self._env, self.actions = env, []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def step(self, action: Any, observe: bool | None = None) -> Any:
        self.actions.append(np.array(action, dtype=np.float64))
        return self._env.step(action, observe=observe)


def test_env_pool_of_one_renders_after_switching_environments() -> None:
    """With room for one env, switching (task, distractors) closes the old env before the
    new one is made: closed afterwards, it freed the GL context the new env renders with
    (depth outside [0, 1], robosuite's assertion; seen with capacity 1)."""
    pool = runner.EnvPool(("agentview_left",), 32, capacity=1)
    try:
        for key in [(TASK, 0, HORIZON), (TASK, 2, HORIZON), (TASK, 0, HORIZON)]:
            obs = pool.get(key).reset(seed=0, observe=True)
            assert obs is not None and len(pool) == 1
            depth = obs.cameras["agentview_left"].depth
            assert np.isfinite(depth).all() and (depth > 0).all()
    finally:
        pool.close()
    assert len(pool) == 0


def test_replayed_expert_succeeds() -> None:
    from sir_pyg.envs.experts import run_expert_episode

    env = episode.local_pool(DEFAULT_CAMERAS, 32, TabletopEnvFactory()).get((TASK, 0, HORIZON))
    rec_env = _RecordingEnv(env)
    assert run_expert_episode(rec_env, 1, HORIZON)  # type: ignore[arg-type]
    actions = np.stack(rec_env.actions)
    (rec,) = run(functools.partial(ReplayAgent, actions), [TASK], 1, seeds=[1], **KW)
    assert rec["success"] is True and rec["failure"] is None
    assert rec["steps"] == len(actions) < HORIZON
    assert len(rec[REC_PLANS]) == -(-len(actions) // 10)  # stops mid-chunk on success


# --- argument checks -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"seeds": [0, 1_000_000]}, r"evaluation seed 1000000 is outside \[0, 1000000\)"),
        ({"seeds": [3, 3]}, "seeds must be distinct"),
        ({"seeds": [0]}, "seeds has 1 entries but episodes=2"),
        ({"tasks": ["lift_purple_blob"]}, "unknown task or family 'lift_purple_blob'"),
        ({"tasks": []}, "tasks: give at least one task id"),
        ({"episodes": 0}, "episodes must be an integer >= 1"),
        ({"distractors": [0, 10]}, "distractors must be in 0..9, got 10"),
        ({"horizons": {"lifting": 5}}, r"horizons: unknown key\(s\) \['lifting'\]"),
        ({"horizons": {"lift": 0}}, r"horizons\['lift'\] must be an integer >= 1"),
        ({"workers": 0}, "workers must be an integer >= 1"),
        ({"save_frames": True}, "save_frames=True needs out"),
    ],
)
def test_bad_arguments(kwargs: dict[str, Any], match: str) -> None:
    args = {"tasks": [TASK], "episodes": 2, **kwargs}
    with pytest.raises(ValueError, match=match):
        run(ZeroAgent, progress=False, **args)


def test_unpicklable_factory_and_not_an_agent() -> None:
    with pytest.raises(TypeError, match="must be picklable"):
        run(lambda: ZeroAgent(), [TASK], 1, workers=2, progress=False)
    with pytest.raises(TypeError, match=r"returned object, which has no reset\(\)"):
        run(object, [TASK], 1, progress=False)


def test_horizons_resolve_task_over_family_over_default() -> None:
    tasks = ["lift_red_cube", "lift_green_cube", "stack_red_cube_green_cube"]
    assert resolve_horizons(tasks, None) == {t: DEFAULT_HORIZONS[TASKS[t].family] for t in tasks}
    got = resolve_horizons(tasks, {"lift": 50, "lift_green_cube": 7})
    assert got == {"lift_red_cube": 50, "lift_green_cube": 7, tasks[2]: DEFAULT_HORIZONS["stack"]}
    assert set(DEFAULT_HORIZONS) == {t.family for t in TASKS.values()}


# --- worker processes ------------------------------------------------------------------------


def test_two_workers_give_the_same_records(zero_run: dict[str, Any], tmp_path: Path) -> None:
    from PIL import Image

    out = tmp_path / "results.jsonl"
    results = run(
        ZeroAgent, [TASK], 2, workers=2, out=out, model="sir", train_seed=7, save_frames=True, **KW
    )
    assert strip(results.records) == strip(zero_run["results"].records[:2])
    for rec in results:
        for plan in rec[REC_PLANS]:
            mine = np.asarray(Image.open(tmp_path / plan[REC_PLAN_FRAME]))
            ref = np.asarray(Image.open(zero_run["out"].parent / plan[REC_PLAN_FRAME]))
            np.testing.assert_array_equal(mine, ref)


def test_crashed_worker_is_restarted_and_episode_retried_once(tmp_path: Path) -> None:
    markers = tmp_path / "markers"
    markers.mkdir()
    out = tmp_path / "results.jsonl"
    # crashes 1 and 2 hit seed 0 (recorded), crash 3 hits seed 1 (its retry runs)
    factory = functools.partial(CrashAgent, str(markers), 3)
    results = run(factory, [TASK], 2, workers=1, processes=True, out=out, **KW)
    first, second = results.records
    assert first["failure"] == (
        f"{FAILURE_WORKER_CRASH}: worker process died twice (exit code 3; exit code 3)"
    )
    assert first["steps"] == 0 and first["plans"] == [] and first["success"] is False
    assert second["failure"] is None and second["steps"] == HORIZON
    assert len(list(markers.iterdir())) == 3
    assert [r[REC_EPISODE_ID] for r in RolloutResults.load(out)] == [
        r[REC_EPISODE_ID] for r in results
    ]


class _FailingFactory:
    def __call__(self) -> ZeroAgent:
        raise OSError("checkpoint missing.ckpt not found")


def test_worker_start_up_failure_raises() -> None:
    with pytest.raises(RuntimeError, match=r"checkpoint missing\.ckpt not found"):
        run(_FailingFactory(), [TASK], 1, workers=1, processes=True, **KW)


_UNGUARDED_SCRIPT = """
import sys
sys.path.insert(0, {agents!r})
from test_runner_agents import HeavyFactory
from sir_pyg.eval.runner import run
# No `if __name__ == "__main__":` guard: every spawned worker re-runs this and dies.
run(HeavyFactory(8), [{task!r}], 2, workers=2, image_size=32, progress=False)
"""


def test_workers_dying_at_start_up_raise_instead_of_hanging(tmp_path: Path) -> None:
    """Spawned workers of a script without the main guard die while starting; with a
    factory larger than a pipe buffer the parent used to block forever in spawn's write
    of the process arguments. It must raise, naming the likely cause."""
    script = tmp_path / "job.py"
    agents = str(Path(__file__).parent)
    script.write_text(_UNGUARDED_SCRIPT.format(agents=agents, task=TASK))
    proc = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    assert proc.returncode != 0
    assert "rollout workers died before running an episode" in proc.stderr
    assert "__main__" in proc.stderr


_KILL_SCRIPT = """
import functools, sys, time
sys.path.insert(0, {agents!r})
from test_runner_agents import ZeroAgent
from sir_pyg.eval.runner import run
if __name__ == "__main__":
    run(ZeroAgent, [{task!r}], 6, out={out!r}, image_size=32, horizons={{{task!r}: 20}},
        progress=False)
"""


@pytest.mark.slow
def test_killed_run_loses_no_finished_episode(tmp_path: Path) -> None:
    out = tmp_path / "results.jsonl"
    script = tmp_path / "job.py"
    agents = str(Path(__file__).parent)
    script.write_text(_KILL_SCRIPT.format(agents=agents, task=TASK, out=str(out)))
    proc = subprocess.Popen([sys.executable, str(script)], cwd=tmp_path)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not out.exists() or out.read_text().count("\n") < 2):
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    kept = read_jsonl(out)[0]
    assert 2 <= len(kept) < 6
    results = run(ZeroAgent, [TASK], 6, out=out, image_size=32, horizons={TASK: 20}, progress=False)
    ids = [json.loads(x)[REC_EPISODE_ID] for x in out.read_text().splitlines()]
    assert len(ids) == len(set(ids)) == len(results) == 6
    assert strip(kept) == strip(results.records[: len(kept)])
