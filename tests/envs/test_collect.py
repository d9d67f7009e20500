"""The demo collector: file layout, re-rendering, resuming, killed runs, workers, bad input."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sir_pyg.envs import collect as collect_mod
from sir_pyg.envs.collect import (
    COLLECTION_SEED_OFFSET,
    CollectionReport,
    collect,
    episode_seed,
    main,
    resolve_tasks,
)

TASKS2 = ["lift_red_cube", "lift_blue_cylinder"]
CAMS = ("agentview_left", "agentview_right")
SIZE = 48


def test_episode_seeds_are_deterministic_and_disjoint_from_evaluation() -> None:
    a = episode_seed("lift_red_cube", 0)
    assert a == episode_seed("lift_red_cube", 0)
    seeds = {episode_seed(t, i, k) for t in TASKS2 for i in range(20) for k in range(3)}
    assert len(seeds) == 2 * 20 * 3
    assert min(seeds) >= COLLECTION_SEED_OFFSET and max(seeds) < 2**31
    assert episode_seed("lift_red_cube", 0, seed=1) != a
    with pytest.raises(ValueError):
        episode_seed("lift_red_cube", -1)


def test_unknown_task_and_camera_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown task or family 'lift_purple_elephant'; families"):
        collect(tmp_path / "x.hdf5", ["lift_purple_elephant"], 1, progress=False)
    with pytest.raises(ValueError, match="unknown camera"):
        collect(tmp_path / "x.hdf5", ["lift_red_cube"], 1, cameras=("nope",), progress=False)
    with pytest.raises(ValueError, match="demos_per_task"):
        collect(tmp_path / "x.hdf5", ["lift_red_cube"], 0, progress=False)
    assert not (tmp_path / "x.hdf5").exists()
    with pytest.raises(SystemExit) as exc:
        main(["--out", str(tmp_path / "x.hdf5"), "--tasks", "lift_purple_elephant"])
    assert exc.value.code == 2
    assert resolve_tasks(["all", "lift_red_cube"]) == sorted(resolve_tasks(["all"]))
    assert resolve_tasks(["lift_red_cube", "lift_red_cube"]) == ["lift_red_cube"]


@pytest.fixture(scope="module")
def resumed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, CollectionReport, Any]:
    """2 tasks × 1 demo, then the same command with 2 demos per task (resumes)."""
    pytest.importorskip("robosuite")
    out = tmp_path_factory.mktemp("collect") / "demos.hdf5"
    kw: dict[str, Any] = {"cameras": CAMS, "image_size": SIZE, "progress": False}
    first = collect(out, TASKS2, 1, **kw)
    second = collect(out, TASKS2, 2, **kw)
    return out, first, second


def test_resume_adds_only_the_missing_demos(resumed: tuple[Path, Any, Any]) -> None:
    from sir_pyg.data.hdf5 import DemoReader

    out, first, second = resumed
    assert {t: (c.written, c.skipped) for t, c in first.tasks.items()} == {
        t: (1, 0) for t in TASKS2
    }
    assert {t: (c.written, c.skipped) for t, c in second.tasks.items()} == {
        t: (1, 1) for t in TASKS2
    }
    assert second.failed == second.missing == 0
    assert "total" in str(second) and "demos/min" in str(second)
    with DemoReader(out) as r:
        pairs = sorted(
            (r.episode_meta(k).task, r.episode_meta(k).raw["episode"]) for k in r.demo_keys
        )
    assert pairs == sorted((t, i) for t in TASKS2 for i in range(2))
    third = collect(out, TASKS2, 2, cameras=CAMS, image_size=SIZE, progress=False)
    assert third.written == 0 and third.skipped == 4


def test_file_is_readable_and_step0_matches_a_direct_render(
    resumed: tuple[Path, Any, Any],
) -> None:
    from sir_pyg.data.hdf5 import DemoReader
    from sir_pyg.envs.make_env import make_env

    out, _, _ = resumed
    with DemoReader(out) as r:
        keys = r.demo_keys
        assert len(keys) == 4
        for key in keys:
            T = r.num_steps(key)
            assert r.actions(key).shape == (T, 7) and r.states(key).shape[0] == T
            obs = list(r.iter_observations(key))  # validates every step
            assert len(obs) == T and set(obs[0].cameras) == set(CAMS)
            assert obs[0].cameras[CAMS[0]].rgb.shape == (SIZE, SIZE, 3)
        key = keys[0]
        meta = r.episode_meta(key).raw
        stored = r.observation(key, 0)
        actions, states = r.actions(key), r.states(key)
    assert meta["seed"] == episode_seed(meta["task"], meta["episode"], meta["attempt"])
    env = make_env(meta["task"], seed=0, cameras=CAMS, image_size=SIZE, render=True)
    try:
        direct = env.reset(seed=meta["seed"])
        assert direct is not None
        np.testing.assert_allclose(env.get_state(), states[0])
        assert dict(direct.id_to_name) == dict(stored.id_to_name)
        for cam in CAMS:
            a, b = direct.cameras[cam], stored.cameras[cam]
            np.testing.assert_array_equal(a.segmentation, b.segmentation)
            np.testing.assert_allclose(a.depth, b.depth, atol=1e-4)
            assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() < 1.0
        # Replaying the stored actions from the reset reaches success.
        for t, action in enumerate(actions):
            np.testing.assert_allclose(env.get_state(), states[t], atol=1e-6)
            env.step(action, observe=False)
        assert env.is_success()
    finally:
        env.close()


def test_killed_run_keeps_finished_demos_and_rerun_completes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("robosuite")
    from sir_pyg.data.hdf5 import DemoReader, DemoWriter
    from sir_pyg.envs import experts

    out = tmp_path / "killed.hdf5"
    kw: dict[str, Any] = {"cameras": CAMS[:1], "image_size": SIZE, "progress": False}
    # The expert's first attempt "fails": counted, and the slot retried with the next seed.
    real = experts.run_expert_episode
    calls = {"n": 0}

    def flaky(*args: Any, **kw: Any) -> bool:
        calls["n"] += 1
        return False if calls["n"] == 1 else real(*args, **kw)

    monkeypatch.setattr(experts, "run_expert_episode", flaky)
    real_append = DemoWriter.append_demo

    def dying(self: DemoWriter, *args: Any, **kw: Any) -> str:
        if len(self) >= 1:
            raise KeyboardInterrupt("killed")
        return real_append(self, *args, **kw)

    monkeypatch.setattr(DemoWriter, "append_demo", dying)
    with pytest.raises(KeyboardInterrupt):
        collect(out, ["lift_red_cube"], 2, **kw)
    with DemoReader(out) as r:
        assert len(r.demo_keys) == 1
        meta = r.episode_meta(r.demo_keys[0]).raw
        assert (meta["episode"], meta["attempt"]) == (0, 1)
        list(r.iter_observations(r.demo_keys[0]))
    monkeypatch.setattr(DemoWriter, "append_demo", real_append)
    report = collect(out, ["lift_red_cube"], 2, **kw)
    counts = report.tasks["lift_red_cube"]
    assert (counts.written, counts.skipped, counts.failed) == (1, 1, 0)
    with DemoReader(out) as r:
        assert len(r.demo_keys) == 2
        assert sorted(r.episode_meta(k).raw["episode"] for k in r.demo_keys) == [0, 1]


def test_always_failing_expert_is_counted_not_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("robosuite")
    from sir_pyg.data.hdf5 import DemoReader
    from sir_pyg.envs import experts

    monkeypatch.setattr(experts, "run_expert_episode", lambda *a, **k: False)
    out = tmp_path / "none.hdf5"
    report = collect(out, ["lift_red_cube"], 2, max_attempts=2, progress=False)
    c = report.tasks["lift_red_cube"]
    assert (c.written, c.failed, c.missing) == (0, 4, 2)
    with DemoReader(out) as r:
        assert r.demo_keys == ()


def test_two_workers_write_the_same_demos(tmp_path: Path, resumed: tuple[Path, Any, Any]) -> None:
    from sir_pyg.data.hdf5 import DemoReader

    ref, _, _ = resumed
    out = tmp_path / "w2.hdf5"
    report = collect(
        out, ["lift_red_cube"], 2, workers=2, cameras=CAMS, image_size=SIZE, progress=False
    )
    assert report.written == 2 and report.workers == 2

    def by_slot(path: Path) -> dict[tuple[Any, Any], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        with DemoReader(path) as r:
            out = {}
            for k in r.demo_keys:
                m = r.episode_meta(k)
                rgb = r.observation(k, -1).cameras[CAMS[1]].rgb
                out[(m.task, m.raw["episode"])] = (r.actions(k), r.states(k), rgb)
            return out

    got, want = by_slot(out), by_slot(ref)
    for slot, (a, s, rgb) in got.items():
        np.testing.assert_array_equal(a, want[slot][0])
        np.testing.assert_array_equal(s, want[slot][1])
        np.testing.assert_array_equal(rgb, want[slot][2])


def test_cli_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("robosuite")
    out = tmp_path / "cli.hdf5"
    argv = ["--out", str(out), "--tasks", "lift_red_cube", "--demos-per-task", "1"]
    argv += ["--workers", "1", "--image-size", "32", "--cameras", "agentview_left"]
    assert main([*argv, "--no-progress"]) == 0
    assert "lift_red_cube" in capsys.readouterr().out
    assert collect_mod.ENV_NAME  # env_args of the file name the environment


@pytest.mark.slow
def test_sigkilled_cli_loses_no_finished_demo(tmp_path: Path) -> None:
    """A real ``kill -9`` of the CLI after its first demo; the re-run completes the set."""
    pytest.importorskip("robosuite")
    import os
    import signal
    import subprocess
    import sys
    import time

    from sir_pyg.data.hdf5 import DemoReader

    out = tmp_path / "sigkill.hdf5"
    argv = [sys.executable, "-m", "sir_pyg.envs.collect", "--out", str(out)]
    argv += ["--tasks", "lift_red_cube", "--demos-per-task", "3", "--workers", "1"]
    argv += ["--image-size", str(SIZE), "--cameras", "agentview_left"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert proc.stderr is not None
    seen, deadline = b"", time.monotonic() + 240
    while b"demos:  33%" not in seen and time.monotonic() < deadline:
        chunk = os.read(proc.stderr.fileno(), 4096)
        if not chunk:
            break
        seen += chunk
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert b"demos:  33%" in seen, seen.decode(errors="replace")[-2000:]
    with DemoReader(out) as r:
        n = len(r.demo_keys)
        assert 1 <= n < 3
        for k in r.demo_keys:
            list(r.iter_observations(k))
    report = collect(
        out, ["lift_red_cube"], 3, cameras=("agentview_left",), image_size=SIZE, progress=False
    )
    assert (report.written, report.skipped) == (3 - n, n)
    with DemoReader(out) as r:
        assert sorted(r.episode_meta(k).raw["episode"] for k in r.demo_keys) == [0, 1, 2]


class _FakeEnv:
    """Stands in for a TabletopTask: counts steps, remembers the executed actions."""

    def __init__(self) -> None:
        self.executed: list[np.ndarray] = []

    def get_state(self) -> np.ndarray:
        return np.full(3, float(len(self.executed)))

    def reset(self, seed: int | None = None, observe: bool | None = None) -> None:
        self.executed.clear()

    def step(
        self, action: np.ndarray, observe: bool | None = None
    ) -> tuple[None, float, bool, dict]:
        self.executed.append(np.array(action))
        return None, 0.0, False, {"success": False}


def test_noisy_collection_executes_noise_but_labels_with_the_expert_action() -> None:
    env = _FakeEnv()
    rec = collect_mod._RecordingEnv(env, noise=0.3)  # type: ignore[arg-type]
    rec.reset(seed=7)
    labels = [np.array([0.2, -0.1, 0.95, 0.0, 0.0, 0.0, 1.0]) for _ in range(50)]
    for a in labels:
        rec.step(a)
    stored, executed = np.stack(rec.actions), np.stack(env.executed)
    np.testing.assert_array_equal(stored, np.stack(labels))  # the labels are the clean actions
    assert not np.allclose(executed[:, :3], stored[:, :3])  # the env got perturbed ones
    np.testing.assert_array_equal(executed[:, 3:], stored[:, 3:])  # rotation, gripper untouched
    assert executed.min() >= -1.0 and executed.max() <= 1.0  # clipped (0.95 + noise)
    assert (executed[:, 2] == 1.0).any()
    noise = executed[:, :2] - stored[:, :2]
    assert 0.15 < noise.std() < 0.45  # N(0, 0.3²)
    # the noise is seeded by the episode seed
    again = _FakeEnv()
    rec2 = collect_mod._RecordingEnv(again, noise=0.3)  # type: ignore[arg-type]
    rec2.reset(seed=7)
    for a in labels:
        rec2.step(a)
    np.testing.assert_array_equal(np.stack(again.executed), executed)
    # no noise: executes exactly the label
    plain = _FakeEnv()
    rec3 = collect_mod._RecordingEnv(plain)  # type: ignore[arg-type]
    rec3.step(labels[0])
    np.testing.assert_array_equal(plain.executed[0], labels[0])


def test_noisy_demos_are_marked_and_not_mixed_with_other_settings(tmp_path: Path) -> None:
    pytest.importorskip("robosuite")
    from sir_pyg.data.hdf5 import DemoReader

    out = tmp_path / "noisy.hdf5"
    kw: dict[str, Any] = {"cameras": CAMS, "image_size": SIZE, "progress": False}
    assert collect(out, ["lift_red_cube"], 1, noise=0.2, **kw).written == 1
    with DemoReader(out) as r:
        (key,) = r.demo_keys
        raw = r.episode_meta(key).raw
        actions = r.actions(key)
    assert raw["noise"] == 0.2 and raw["action_labels"] == "expert"
    assert np.abs(actions).max() <= 1.0
    # the same settings continue the file; other settings are refused, naming file and demo
    assert collect(out, ["lift_red_cube"], 1, noise=0.2, **kw).tasks["lift_red_cube"].skipped == 1
    with pytest.raises(ValueError, match=rf"noisy.hdf5: demo '{key}' was collected with noise=0.2"):
        collect(out, ["lift_red_cube"], 2, noise=0.0, **kw)
    with DemoReader(out) as r:
        assert len(r.demo_keys) == 1  # nothing was added


def test_dying_collection_workers_raise_instead_of_respawning(tmp_path: Path) -> None:
    """Spawned workers cannot re-import a ``python -`` (stdin) main module and die at start;
    the collection must fail with a clear error, not respawn them forever."""
    pytest.importorskip("robosuite")
    import subprocess
    import sys

    script = (
        "from sir_pyg.envs.collect import collect\n"
        f"collect({str(tmp_path / 'd.hdf5')!r}, ['lift_red_cube'], 1, workers=2, "
        f"cameras={CAMS!r}, image_size={SIZE}, progress=False)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-"], input=script, capture_output=True, text=True, timeout=240
    )
    assert proc.returncode != 0
    assert "RuntimeError: a collection worker process died" in proc.stderr


def test_expert_physics_is_the_same_with_and_without_a_renderer() -> None:
    """The workers run the expert on their ``render=True`` env: its states and labels must
    be those of a physics-only (``render=False``) env, bit for bit."""
    pytest.importorskip("robosuite")
    from sir_pyg.envs.make_env import make_env

    episodes = []
    for render in (False, True):
        env = make_env("lift_red_cube", seed=0, render=render, cameras=CAMS[:1], image_size=SIZE)
        try:
            ep, failed = collect_mod._run_slot(env, "lift_red_cube", 0, 0, 0.2, 200, 5)
        finally:
            env.close()
        assert ep is not None
        episodes.append((ep, failed))
    (a, fa), (b, fb) = episodes
    assert (a.seed, a.attempt, fa) == (b.seed, b.attempt, fb)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)


class _CountingEnv:
    """Stands in for a TabletopTask in :class:`collect._Worker`: records closes."""

    def __init__(self, task: str, log: list[str]) -> None:
        self.task, self.log = task, log

    def close(self) -> None:
        self.log.append(f"close {self.task}")


def test_a_worker_keeps_only_the_env_of_its_current_task(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each offscreen-rendering env holds ~0.5 GB: a worker closes the previous task's env
    before making the next one, and reuses the env while the task stays the same."""
    # The package re-exports the function under the submodule's name: import the module.
    make_env_mod = importlib.import_module("sir_pyg.envs.make_env")
    log: list[str] = []

    def fake_make_env(task: str, **kw: Any) -> _CountingEnv:
        assert kw["render"] is True
        log.append(f"make {task}")
        return _CountingEnv(task, log)

    monkeypatch.setattr(make_env_mod, "make_env", fake_make_env)
    worker = collect_mod._Worker(CAMS, SIZE)
    first = worker.env("lift_red_cube")
    assert worker.env("lift_red_cube") is first
    worker.env("lift_blue_cylinder")
    worker.env("lift_red_cube")
    worker.close()
    worker.close()  # idempotent
    assert log == [
        "make lift_red_cube",
        "close lift_red_cube",
        "make lift_blue_cylinder",
        "close lift_blue_cylinder",
        "make lift_red_cube",
        "close lift_red_cube",
    ]


def test_a_slot_whose_worker_dies_twice_is_left_empty_and_listed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The pool path with stand-in worker functions (standard library only: the workers
    start in a fraction of a second): results in slot order, the dead slot empty with the
    reason; then what the collection records for it."""
    import _pool_jobs

    monkeypatch.setattr(collect_mod, "_init_worker", _pool_jobs.noop_init)
    monkeypatch.setattr(collect_mod, "_worker_job", _pool_jobs.slot_or_die)
    slots = [_pool_jobs.Slot("a", 0), _pool_jobs.Slot("a", 1), _pool_jobs.Slot("b", 0)]
    got = list(collect_mod._slot_results(slots, CAMS, SIZE, workers=2, slot_timeout=60))  # type: ignore[arg-type]
    assert got[0] == ("a", 0) and got[2] == ("b", 0)
    dead = got[1]
    assert isinstance(dead, collect_mod._SlotResult) and dead.job == slots[1]
    reason = "worker process died twice (killed by signal SIGKILL; killed by signal SIGKILL)"
    assert (dead.worker_failure, dead.episode, dead.steps) == (reason, None, None)

    def dead_slots(jobs: list[Any], *_: Any) -> Any:
        return (collect_mod._SlotResult(j, 0, None, None, 0.0, 0.0, reason) for j in jobs)

    monkeypatch.setattr(collect_mod, "_slot_results", dead_slots)
    out = tmp_path / "dead.hdf5"
    report = collect(out, ["lift_red_cube"], 2, workers=2, progress=False)
    counts = report.tasks["lift_red_cube"]
    assert (counts.written, counts.missing, counts.failed) == (0, 2, 0)
    assert report.worker_failures == {
        "lift_red_cube slot 0": reason,
        "lift_red_cube slot 1": reason,
    }
    assert f"lift_red_cube slot 1: {reason}" in str(report)
    assert collect_mod.existing_slots(out) == set()  # a re-run collects both again


def test_distractor_scenes_are_collected_and_never_mixed_with_plain_ones(tmp_path: Path) -> None:
    pytest.importorskip("robosuite")
    from sir_pyg.data.hdf5 import DemoReader
    from sir_pyg.envs.scene import DISTRACTOR_OBJECTS

    out = tmp_path / "distractors.hdf5"
    kw: dict[str, Any] = {"cameras": CAMS, "image_size": SIZE, "progress": False}
    assert collect(out, ["lift_red_cube"], 1, distractors=3, **kw).written == 1
    with DemoReader(out) as r:
        (key,) = r.demo_keys
        meta = r.episode_meta(key)
        names = set(meta.id_to_name.values())
        seg = r.observation(key, 0).cameras[CAMS[0]].segmentation
    wanted = {o.name for o in DISTRACTOR_OBJECTS[:3]}
    assert wanted <= names, names
    assert meta.relevant == frozenset({"red_cube", "robot", "gripper"})
    assert not wanted & meta.relevant
    # at least one distractor is visible in the first view's segmentation
    visible = {meta.id_to_name.get(int(i)) for i in np.unique(seg)}
    assert visible & wanted
    # the count is part of the file's environment: continuing with another is refused
    with pytest.raises(ValueError, match="env_args"):
        collect(out, ["lift_red_cube"], 2, **kw)
    with pytest.raises(ValueError, match="distractors must be an integer >= 0, got -1"):
        collect(tmp_path / "bad.hdf5", ["lift_red_cube"], 1, distractors=-1, **kw)
