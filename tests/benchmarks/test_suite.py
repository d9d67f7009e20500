"""The benchmarks suite: its plan, cells that resume and refuse a changed config, the
launchers (here and submitit's local executor), the report from a fixture of cell results,
and the smoke profile end to end (slow)."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from suite_fakes import fake_execute, fake_metrics  # noqa: E402

from benchmarks.suite import profiles, report, runner  # noqa: E402
from benchmarks.suite.__main__ import main as suite_main  # noqa: E402
from benchmarks.suite.__main__ import status_table  # noqa: E402
from benchmarks.suite.cells import (  # noqa: E402
    Cell,
    CellConfigError,
    CellSpec,
    atomic_write_json,
    process_start,
)
from sir_pyg.envs.tasks import TASKS  # noqa: E402
from sir_pyg.statistics import pooled_wilson  # noqa: E402

SMOKE = profiles.get_profile("smoke")
QUICK = profiles.get_profile("quick")


# -- profiles ----------------------------------------------------------------------------------
def test_every_row_config_exists_and_every_task_is_real() -> None:
    for row in profiles.ROWS.values():
        for cfg in row.configs:
            assert (REPO / "conf" / cfg).is_file(), (row.name, cfg)
    for exp in profiles.EXPERIMENTS.values():
        assert set(exp.rows) <= set(profiles.ROWS), exp.name
    for p in profiles.PROFILES.values():
        assert set(p.tasks) <= set(TASKS), p.name


def test_quick_profile_meets_the_protocol() -> None:
    families = {t.split("_")[0] for t in QUICK.tasks}
    assert len(QUICK.tasks) >= 12 and families == {"lift", "stack", "place", "topple"}
    assert len(QUICK.seeds) == 2 and QUICK.episodes >= 8
    for name in ("main", "sparsification", "distractors", "explanations"):
        assert QUICK.experiment_rows(name) == profiles.EXPERIMENTS[name].rows
    needed = {"label_box", "fusion", "points", "pointcloud"}
    assert needed <= set(QUICK.experiment_rows("features"))


def test_distractor_counts_follow_the_papers_range() -> None:
    counts = [profiles.distractor_count(s) for s in range(14)]
    assert set(counts) == set(range(3, 10)) and counts[:7] == counts[7:]


def test_unknown_names_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"unknown profile 'big'.*quick"):
        profiles.get_profile("big")
    with pytest.raises(ValueError, match=r"unknown experiments \['mian'\]"):
        profiles.select_experiments(QUICK, ["mian"])
    with pytest.raises(ValueError, match=r"rows \['sir'\] are not in experiment 'main'"):
        profiles.Profile(
            "x", tasks=("lift_red_cube",), demos_per_task=1, epochs=1, image_epochs=1,
            episodes=1, seeds=(0,), experiments=("main",), rows={"main": ("sir",)},
        )  # fmt: skip
    assert profiles.select_experiments(QUICK, ["explanations"]) == ["explanations", "distractors"]
    sizes = dict(tasks=("lift_red_cube",), demos_per_task=1, epochs=1, image_epochs=1,
                 episodes=1, seeds=(0,), experiments=("main",))  # fmt: skip
    with pytest.raises(ValueError, match=r"horizons key 'lift_blue_cylinder' is neither a fam"):
        profiles.Profile("x", horizons={"lift_blue_cylinder": 50}, **sizes)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"horizons\['lift'\] must be an int >= 1, got 0"):
        profiles.Profile("x", horizons={"lift": 0}, **sizes)  # type: ignore[arg-type]
    profiles.Profile("x", horizons={"lift_red_cube": 50, "stack": 9}, **sizes)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"pointcloud_epochs must be >= 1, got 0"):
        profiles.Profile("x", pointcloud_epochs=0, **sizes)  # type: ignore[arg-type]
    same = profiles.Profile("x", **sizes)  # type: ignore[arg-type]
    assert same.row_epochs("pointcloud") == same.image_epochs  # unset: the image rows' epochs


def test_dense_baselines_train_fewer_epochs_and_image_rows_at_the_profiles_resolution(
    tmp_path: Path,
) -> None:
    cells = {c.spec.name: c.spec for c in runner.plan_cells(QUICK, ["features", "main"], tmp_path)}

    def arg(name: str, key: str) -> str | None:
        args = list(cells[name].fit_args)
        return args[args.index(key) + 1] if key in args else None

    assert QUICK.image_overrides and QUICK.image_epochs < QUICK.epochs
    assert QUICK.row_epochs("pointcloud") < QUICK.image_epochs  # its steps cost the most
    for name, epochs, resized in (
        ("image/seed0", QUICK.image_epochs, True),
        ("pointcloud/seed0", QUICK.row_epochs("pointcloud"), False),
        ("sir_l1/seed0", QUICK.epochs, False),
    ):
        assert arg(name, "--trainer.max_epochs") == str(epochs), name
        assert (arg(name, QUICK.image_overrides[0]) == QUICK.image_overrides[1]) is resized, name
    # the row's own overrides come last, so a row can still set its own resolution
    args = list(cells["image/seed0"].fit_args)
    assert args.index(QUICK.image_overrides[0]) > args.index("--data.init_args.stride")


def test_horizons_are_part_of_a_cells_plan(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cells = runner.plan_cells(QUICK, ["main"], tmp_path)
    (quick,) = [c for c in cells if c.spec.name == "sir_bce/seed0"]
    assert quick.spec.horizons == QUICK.horizons and QUICK.horizons
    assert CellSpec.from_dict(quick.spec.to_dict()) == quick.spec
    (smoke,) = [c for c in runner.plan_cells(SMOKE, ["main"], tmp_path) if c.spec.row == "sir_l1"]
    assert "horizons" not in smoke.spec.to_dict()  # older specs' fingerprints stay
    spec = quick.spec.to_dict()
    longer = CellSpec.from_dict({**spec, "horizons": {**spec["horizons"], "lift": 200}})
    assert longer.fingerprint() != quick.spec.fingerprint()
    # the evaluation runs with them
    calls: list[dict[str, object]] = []
    monkeypatch.setattr(
        "sir_pyg.pipeline.evaluate.evaluate_checkpoint", lambda *a, **kw: calls.append(kw)
    )
    assert not quick.spec.predicted  # no segmenter is trained for it
    ckpt = quick.dir / "checkpoints" / "last.ckpt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"")
    runner._evaluate(quick)
    assert calls and all(kw["horizons"] == QUICK.horizons for kw in calls)


# -- plan and cells ----------------------------------------------------------------------------
def test_a_row_is_one_cell_per_seed_whatever_selects_it(tmp_path: Path) -> None:
    alone = runner.plan_cells(QUICK, ["main"], tmp_path)
    everything = runner.plan_cells(QUICK, list(QUICK.experiments), tmp_path)
    assert len({c.name for c in everything}) == len(everything)
    assert [c.name for c in alone] == [
        f"{r}/seed{s}" for r in ("image", "fc_graph", "sir_l1", "sir_bce") for s in (0, 1)
    ]
    by_name = {c.name: c.spec.fingerprint() for c in everything}
    # The plan of a cell never depends on --only: a later run reuses what an earlier made.
    assert all(by_name[c.name] == c.spec.fingerprint() for c in alone)
    image = alone[0].spec
    assert set(image.distractor_seeds) == {0, *range(3, 10)}  # a distractors row
    assert sorted(s for seeds in list(image.distractor_seeds.values())[1:] for s in seeds) == list(
        range(QUICK.episodes)
    )
    label_box = next(c for c in everything if c.spec.row == "label_box").spec
    assert set(label_box.distractor_seeds) == {0}  # in no distractor experiment
    args = " ".join(image.fit_args)
    assert "-c conf/sir.yaml -c conf/suite/base.yaml -c conf/baselines/image.yaml" in args
    assert f"--trainer.max_epochs {QUICK.image_epochs}" in args
    assert "--trainer.default_root_dir cells/image/seed0" in args


def test_rows_evaluated_on_predicted_graphs_run_in_the_cells_they_evaluate(
    tmp_path: Path,
) -> None:
    everything = runner.plan_cells(QUICK, list(QUICK.experiments), tmp_path)
    predicted = runner.plan_cells(QUICK, ["predicted"], tmp_path)
    # no cells of their own: the trained rows' cells evaluate for them, whatever --only says
    assert {c.spec.row for c in predicted} == {
        "fc_graph", "sir_l1", "sir_bce", "fc_graph_predicted", "sir_predicted"
    }  # fmt: skip
    by_name = {c.name: c.spec for c in everything}
    for cell in predicted:
        assert by_name[cell.name].fingerprint() == cell.spec.fingerprint()
    sir = by_name["sir_l1/seed0"]
    assert sir.predicted == {"sir_l1_on_predicted": tuple(range(QUICK.episodes))}
    assert "conf/graphs/predicted.yaml" in sir.configs
    # a cell without such rows keeps the spec it had before the field existed
    bce = by_name["sir_bce/seed0"]
    assert not bce.predicted and "predicted" not in bce.to_dict()
    assert "conf/graphs/predicted.yaml" not in bce.configs
    assert CellSpec.from_dict(sir.to_dict()) == sir
    settings = runner.predicted_scene_graph()
    assert settings["segmenter"].endswith(".pt") and 0 < settings["min_confidence"] < 1


def test_image_rows_record_grad_cam_and_the_report_sets_it_beside_sir(tmp_path: Path) -> None:
    cells = {c.name: c.spec for c in runner.plan_cells(QUICK, list(QUICK.experiments), tmp_path)}
    assert cells["image/seed0"].grad_cam and not cells["sir_l1/seed0"].grad_cam
    assert "grad_cam" not in cells["sir_l1/seed0"].to_dict()  # older specs stay valid
    assert CellSpec.from_dict(cells["image/seed0"].to_dict()) == cells["image/seed0"]
    res = tmp_path / "res"
    res.mkdir()
    for cell in runner.plan_cells(QUICK, ["explanations", "distractors"], tmp_path / "root"):
        m = fake_metrics(cell.spec)
        (res / f"{cell.spec.row}_seed{cell.spec.seed}.json").write_text(json.dumps(m))
    results = report.load_results(res, "quick")
    table = report.grad_cam_table(results, ["image"], "sir_l1")
    lines = table.splitlines()
    # a line per (setting, seed): 2 x 2; 12 tasks x 10 maps each, 1 zero map per task
    assert len(lines) == 2 + 4
    assert lines[2] == "| Image | 0 | 0 | 120 | 0.40 | 0.20 | 0.30 | 0.80 |"
    text = report.render_markdown(QUICK, ["explanations"], results)
    assert "Pixel attributions (Grad-CAM" in text and lines[2] in text
    assert report.grad_cam_table(results, ["sir_l1"], "sir_l1") == ""  # none recorded
    # beside both SIR rows: one precision column each, the same seed index
    both = report.grad_cam_table(results, ["image"], ["sir_l1", "sir_bce"]).splitlines()
    assert "SIR (L1, paper) sub-graph precision | SIR (BCE) sub-graph precision |" in both[0]
    assert both[1].count("|") == both[2].count("|") == 10
    assert both[2] == "| Image | 0 | 0 | 120 | 0.40 | 0.20 | 0.30 | 0.80 | 0.80 |"
    assert both[2] in text  # the explanations experiment has both SIR rows


def test_report_pairs_predicted_graph_episodes_with_the_ground_truth_ones(
    tmp_path: Path,
) -> None:
    res = tmp_path / "res"
    res.mkdir()
    for cell in runner.plan_cells(QUICK, ["predicted"], tmp_path / "root"):
        m = fake_metrics(cell.spec, rate=0.75)
        (res / f"{cell.spec.row}_seed{cell.spec.seed}.json").write_text(json.dumps(m))
    results = report.load_results(res, "quick")
    assert results.seeds("sir_l1_on_predicted") == [0, 1]
    gt, pred = results.rate("sir_l1"), results.rate("sir_l1_on_predicted")
    assert gt is not None and pred is not None
    assert pred[0].n == gt[0].n and pred[0].estimate < gt[0].estimate
    diff = results.compare("sir_l1_on_predicted", "sir_l1")
    assert diff is not None and diff.interval.estimate < 0
    text = report.render_markdown(QUICK, ["predicted"], results)
    assert "SIR (L1), evaluated on predicted graphs − SIR (L1, paper)" in text
    # rows evaluated from another row's checkpoints add episodes, not cells
    assert "\n10 cells; commit" in text
    # a cell naming a row that does not evaluate it is refused, naming the file
    m = json.loads((res / "sir_l1_seed0.json").read_text())
    m["predicted"] = {"fc_graph_on_predicted": m["predicted"]["sir_l1_on_predicted"]}
    (res / "sir_l1_seed0.json").write_text(json.dumps(m))
    with pytest.raises(
        ValueError,
        match=r"sir_l1_seed0\.json: 'predicted' holds row "
        r"'fc_graph_on_predicted', which does not evaluate 'sir_l1'",
    ):
        report.load_results(res, "quick")


def _cell(tmp_path: Path, row: str = "sir_l1", seed: int = 0) -> Cell:
    (cell,) = [
        c for c in runner.plan_cells(SMOKE, ["main"], tmp_path) if c.name == f"{row}/seed{seed}"
    ]
    return cell


def test_cell_states_and_a_changed_config_is_refused(tmp_path: Path) -> None:
    cell = _cell(tmp_path)
    assert cell.state() == "missing"
    cell.claim()
    assert cell.state() == "running"
    cell.release()
    assert cell.state() == "missing"
    atomic_write_json(cell.path("running.json"), {"pid": 2**22 + 7, "host": os.uname().nodename})
    assert cell.state() == "missing"  # a dead process's record is stale
    cell.fail("fit", "lightning fit exited with 1")
    assert cell.state() == "failed" and cell.failure()["stage"] == "fit"
    atomic_write_json(cell.path("metrics.json"), fake_metrics(cell.spec))
    assert cell.state() == "done"

    changed = CellSpec.from_dict({**cell.spec.to_dict(), "eval_seeds": [0, 1]})
    with pytest.raises(CellConfigError, match=r"sir_l1/seed0 .*eval_seeds: \[0\] -> \[0, 1\]"):
        Cell(tmp_path, changed).check_spec()
    digests = {**cell.spec.configs, "conf/sir.yaml": "0" * 16}
    with pytest.raises(CellConfigError, match=r"configs changed: \['conf/sir.yaml'\]"):
        Cell(tmp_path, CellSpec.from_dict({**cell.spec.to_dict(), "configs": digests})).claim()
    (cell.path("spec.json")).write_text("{")
    with pytest.raises(ValueError, match=r"spec\.json: .*not valid JSON"):
        cell.check_spec()


class FakeLauncher:
    """Runs cells in this process; ``fail`` rows fail, ``interrupt`` stops the run."""

    def __init__(self, fail: set[str] = frozenset(), interrupt: str | None = None) -> None:
        self.fail, self.interrupt, self.ran = set(fail), interrupt, []

    def run(self, cells, advance) -> None:  # type: ignore[no-untyped-def]
        for cell in cells:
            if cell.spec.row == self.interrupt:
                raise KeyboardInterrupt
            self.ran.append(cell.name)
            if cell.spec.row in self.fail:
                cell.fail("fit", "loss diverged")
            else:
                atomic_write_json(cell.path("metrics.json"), fake_metrics(cell.spec))
            advance(cell)


def test_runs_resume_cell_by_cell_and_retry_only_failures(tmp_path: Path) -> None:
    cells = runner.plan_cells(SMOKE, ["main"], tmp_path / "root")
    results = tmp_path / "results"
    with pytest.raises(KeyboardInterrupt):
        runner.run_cells(cells, results, FakeLauncher(interrupt="sir_l1"), progress=False)
    assert [c.state() for c in cells] == ["done", "done", "missing", "missing"]

    launcher = FakeLauncher(fail={"sir_bce"})
    states = runner.run_cells(cells, results, launcher, progress=False)
    assert launcher.ran == ["sir_l1/seed0", "sir_bce/seed0"]  # nothing done is recomputed
    assert states == {
        "image/seed0": "done", "fc_graph/seed0": "done",
        "sir_l1/seed0": "done", "sir_bce/seed0": "failed",
    }  # fmt: skip
    assert sorted(p.name for p in results.iterdir()) == [
        "fc_graph_seed0.json", "image_seed0.json", "sir_l1_seed0.json",
    ]  # fmt: skip
    table = status_table(cells)
    assert "| sir_bce/seed0 | failed | fit: loss diverged |" in table
    assert "4 cells: 3 done, 1 failed" in table

    again = FakeLauncher()
    runner.run_cells(cells, results, again, progress=False)
    assert again.ran == ["sir_bce/seed0"]


def test_a_fresh_clone_takes_the_exported_results_of_unchanged_cells(tmp_path: Path) -> None:
    cells = runner.plan_cells(SMOKE, ["main"], tmp_path / "root")
    results = tmp_path / "results"
    runner.run_cells(cells, results, FakeLauncher(), progress=False)
    exported = {p.name: p.read_bytes() for p in results.iterdir()}
    # The clone: the same results in git, no run directory; one cell's config has changed.
    clone = runner.plan_cells(SMOKE, ["main"], tmp_path / "clone")
    stale = json.loads((results / "sir_bce_seed0.json").read_text())
    stale["fingerprint"] = "0" * 16
    atomic_write_json(results / "sir_bce_seed0.json", stale)
    launcher = FakeLauncher()
    runner.run_cells(clone, results, launcher, progress=False)
    assert launcher.ran == ["sir_bce/seed0"]  # only the cell whose results are stale
    for cell in clone:
        assert cell.state() == "done" and cell.stored_spec() == cell.spec
    assert (results / "sir_l1_seed0.json").read_bytes() == exported["sir_l1_seed0.json"]
    assert json.loads((results / "sir_bce_seed0.json").read_text())["fingerprint"] == (
        clone[-1].spec.fingerprint()
    )

    (results / "image_seed0.json").write_text('{"row": "image"}')
    with pytest.raises(ValueError, match=r"image_seed0\.json: not a cell's metrics"):
        runner.adopt_exported(runner.plan_cells(SMOKE, ["main"], tmp_path / "other"), results)


def test_inside_a_cell_a_finished_training_is_not_repeated(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cell = _cell(tmp_path)
    cell.dir.mkdir(parents=True)
    atomic_write_json(cell.path("spec.json"), cell.spec.to_dict())
    calls: list[str] = []

    def fit(c: Cell, deadline: float) -> None:
        calls.append("fit")
        c.path("fit.done").write_text("1")

    def evaluate(c: Cell) -> None:
        calls.append("evaluate")
        if calls.count("evaluate") == 1:
            raise RuntimeError("a worker died twice")

    monkeypatch.setattr(runner, "_fit", fit)
    monkeypatch.setattr(runner, "_evaluate", evaluate)
    monkeypatch.setattr(runner, "cell_metrics", lambda c, wall: fake_metrics(c.spec))
    with pytest.raises(RuntimeError, match="a worker died twice"):
        runner.execute_cell(cell.dir)
    assert cell.state() == "failed" and cell.failure()["stage"] == "evaluate"
    runner.execute_cell(cell.dir)
    assert calls == ["fit", "evaluate", "evaluate"] and cell.state() == "done"
    runner.execute_cell(cell.dir)  # done: nothing runs
    assert len(calls) == 3


def test_a_cells_wall_time_sums_its_tries(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A resumed cell reports the seconds of the tries before it, not only its last one's."""
    cell = _cell(tmp_path)
    cell.dir.mkdir(parents=True)
    atomic_write_json(cell.path("spec.json"), cell.spec.to_dict())
    clock = [1000.0]
    monkeypatch.setattr(runner, "time", SimpleNamespace(monotonic=lambda: clock[0]))
    walls: list[dict[str, float]] = []

    def fit(c: Cell, deadline: float) -> None:
        clock[0] += 100.0
        c.path("fit.done").write_text("1")

    tries: list[str] = []

    def evaluate(c: Cell) -> None:
        tries.append("evaluate")
        clock[0] += 30.0 if len(tries) == 1 else 50.0
        if len(tries) == 1:
            raise RuntimeError("a worker died twice")

    def metrics(c: Cell, wall: dict[str, float]) -> dict[str, object]:
        walls.append(wall)
        return fake_metrics(c.spec)

    monkeypatch.setattr(runner, "_fit", fit)
    monkeypatch.setattr(runner, "_evaluate", evaluate)
    monkeypatch.setattr(runner, "cell_metrics", metrics)
    with pytest.raises(RuntimeError):
        runner.execute_cell(cell.dir)
    assert json.loads(cell.path("wall.json").read_text()) == {"fit": 100.0, "evaluate": 30.0}
    runner.execute_cell(cell.dir)  # fit done: only the evaluation runs, for 50 s
    assert walls == [{"fit": 100.0, "evaluate": 80.0}]


def test_a_cell_keeps_the_commit_its_training_ran_at(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A cell trained at one commit and resumed at another belongs to the first; both are
    kept per stage."""
    cell = _cell(tmp_path)
    cell.dir.mkdir(parents=True)
    atomic_write_json(cell.path("spec.json"), cell.spec.to_dict())
    head = ["aaa1111"]
    monkeypatch.setattr(runner, "_commit", lambda: head[0])
    # before commits.json existed: the checked-out commit
    assert runner.cell_commits(cell) == ("aaa1111", {})

    def fit(c: Cell, deadline: float) -> None:
        c.path("fit.done").write_text("1")

    def evaluate(c: Cell) -> None:
        if head[0] == "aaa1111":
            raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_fit", fit)
    monkeypatch.setattr(runner, "_evaluate", evaluate)
    monkeypatch.setattr(
        runner,
        "cell_metrics",
        lambda c, wall: {**fake_metrics(c.spec), "commit": runner.cell_commits(c)},
    )
    with pytest.raises(KeyboardInterrupt):
        runner.execute_cell(cell.dir)
    head[0] = "bbb2222"
    metrics = runner.execute_cell(cell.dir)
    assert metrics["commit"] == (
        "aaa1111",
        {"fit": ["aaa1111"], "evaluate": ["aaa1111", "bbb2222"]},
    )
    assert json.loads(cell.path("commits.json").read_text()) == metrics["commit"][1]


def test_sigterm_stops_a_cell_as_ctrl_c_does(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SLURM's time limit and `kill` send SIGTERM: the cell records it as an interruption."""

    def execute(cell_dir: Path) -> None:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises before this ends
        raise AssertionError("SIGTERM was not handled")

    monkeypatch.setattr(runner, "execute_cell", execute)
    before = signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(KeyboardInterrupt, match="signal 15"):
            suite_main(["cell", str(tmp_path)])
    finally:
        signal.signal(signal.SIGTERM, before)


def test_sigterm_on_a_run_stops_its_cell_as_ctrl_c_does(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`kill <run>` reaches the cell: it runs in its own process group, so the run hands
    the interruption on."""
    marker = tmp_path / "cell_saw"
    child = (
        "import pathlib, sys, time\n"
        f"out = pathlib.Path({str(marker)!r})\n"
        "out.write_text('started')\n"
        "try:\n    time.sleep(60)\nexcept KeyboardInterrupt:\n"
        "    out.write_text('interrupted')\n    sys.exit(1)\n"
    )
    real_popen = subprocess.Popen

    def popen(args: list[str], **kwargs: object) -> subprocess.Popen:
        if args[1:4] == ["-m", "benchmarks.suite", "cell"]:  # the cell: a stand-in
            args = [sys.executable, "-c", child]
        return real_popen(args, **kwargs)  # type: ignore[call-overload]

    def terminate_when_started() -> None:
        while not marker.exists():
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(runner.subprocess, "Popen", popen)
    monkeypatch.setattr(runner, "prepare_data", lambda cells: None)

    def unhandled(signum: int, frame: object) -> None:
        raise AssertionError("`run` left SIGTERM to its default (the cell would run on)")

    before = signal.signal(signal.SIGTERM, unhandled)  # not the default: it ends pytest
    threading.Thread(target=terminate_when_started, daemon=True).start()
    try:
        with pytest.raises(KeyboardInterrupt, match="signal 15"):
            suite_main(["run", "--profile", "smoke", "--only", "main", "--rows", "sir_l1",
                        "--root", str(tmp_path / "root"), "--results", str(tmp_path / "res"),
                        "--no-progress", "--no-report"])  # fmt: skip
    finally:
        signal.signal(signal.SIGTERM, before)
    assert marker.read_text() == "interrupted"


def test_a_local_cell_gets_a_temporary_directory_removed_after_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    marker = tmp_path / "cell_saw"
    child = (
        "import pathlib, tempfile\n"
        "d = pathlib.Path(tempfile.mkdtemp())\n"
        "(d / 'template.py').write_text('x = 1')\n"
        f"pathlib.Path({str(marker)!r}).write_text(str(d))\n"
    )
    real_popen = subprocess.Popen
    envs: list[dict[str, str]] = []

    def popen(args: list[str], **kwargs: Any) -> subprocess.Popen:
        envs.append(kwargs["env"])
        return real_popen([sys.executable, "-c", child], **kwargs)

    monkeypatch.setattr(runner.subprocess, "Popen", popen)
    monkeypatch.setattr(runner, "prepare_data", lambda cells: None)
    cell = runner.plan_cells(SMOKE, ["main"], tmp_path / "root")[0]
    runner.LocalLauncher().run([cell], advance=lambda c: None)
    made = Path(marker.read_text())
    tmp = Path(envs[0]["TMPDIR"])
    assert made.parent == tmp
    assert tmp.name.startswith(f"sir_pyg_{cell.spec.row}_seed{cell.spec.seed}_")
    assert not tmp.exists()  # removed with what the cell's processes left in it


def test_a_cell_whose_run_is_killed_stops_as_on_ctrl_c(tmp_path: Path) -> None:
    """SIGKILL cannot be handed on: the cell (in its own session) sees its parent gone and
    stops through the same SIGTERM path as a `kill`."""
    marker = tmp_path / "cell_saw"
    child = (
        "import pathlib, signal, sys, time\n"
        f"sys.path.insert(0, {str(REPO)!r})\n"
        "from benchmarks.suite import runner\n"
        f"out = pathlib.Path({str(marker)!r})\n"
        "def stop(signum, frame):\n    raise KeyboardInterrupt(signum)\n"
        "signal.signal(signal.SIGTERM, stop)\n"
        "parent = int(sys.argv[1])\n"
        "runner.stop_when_parent_dies(parent, interval=0.05)\n"
        "out.write_text('started')\n"
        "try:\n    time.sleep(60)\nexcept KeyboardInterrupt as err:\n"
        "    out.write_text(f'interrupted by {err}')\n"
    )
    # the `run` stand-in starts the cell as LocalLauncher does and is then killed
    run = (
        "import os, subprocess, sys, time\n"
        f"subprocess.Popen([sys.executable, '-c', {child!r}, str(os.getpid())],"
        " start_new_session=True)\n"
        "time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", run])
    try:
        deadline = time.monotonic() + 60
        while not marker.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert marker.read_text() == "started"
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 30
    while marker.read_text() == "started" and time.monotonic() < deadline:
        time.sleep(0.05)
    assert marker.read_text() == f"interrupted by {int(signal.SIGTERM)}"


def test_local_cells_watch_the_run_that_started_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    argv: list[list[str]] = []
    real_popen = subprocess.Popen

    def popen(args: list[str], **kwargs: Any) -> subprocess.Popen:
        argv.append(list(args))
        return real_popen([sys.executable, "-c", "pass"], **kwargs)

    monkeypatch.setattr(runner.subprocess, "Popen", popen)
    monkeypatch.setattr(runner, "prepare_data", lambda cells: None)
    cell = runner.plan_cells(SMOKE, ["main"], tmp_path / "root")[0]
    runner.LocalLauncher().run([cell], advance=lambda c: None)
    assert argv[0][-4:-2] == ["--parent", str(os.getpid())]
    assert argv[0][-2] == "--scratch" and Path(argv[0][-1]).name.startswith("sir_pyg_")

    watch = runner.stop_when_parent_dies
    with pytest.raises(ValueError, match="interval must be positive, got 0"):
        watch(os.getppid(), interval=0)
    watched: list[int] = []
    monkeypatch.setattr(runner, "stop_when_parent_dies", watched.append)
    monkeypatch.setattr(runner, "execute_cell", lambda d: None)
    before = signal.getsignal(signal.SIGTERM)
    try:
        assert suite_main(["cell", str(cell.dir)]) == 0
        assert watched == []  # a submitit job's cell has no `run` to watch
        assert suite_main(["cell", str(cell.dir), "--parent", "4321"]) == 0
    finally:
        signal.signal(signal.SIGTERM, before)
    assert watched == [4321]


def test_a_cell_removes_its_scratch_directory_where_its_run_is_gone(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cell = _cell(tmp_path / "root")
    monkeypatch.setattr(runner, "stop_when_parent_dies", lambda parent: None)
    monkeypatch.setattr(runner, "execute_cell", lambda d: None)
    scratch = tmp_path / "scratch"
    before = signal.getsignal(signal.SIGTERM)
    try:
        for parent, kept in ((os.getppid(), True), (4321, False)):
            scratch.mkdir(exist_ok=True)
            (scratch / "template.py").write_text("x = 1")
            args = ["cell", str(cell.dir), "--parent", str(parent), "--scratch", str(scratch)]
            assert suite_main(args) == 0
            assert scratch.exists() is kept, parent  # `run` alive: it removes the directory
    finally:
        signal.signal(signal.SIGTERM, before)


def _sleeper(ignore_sigterm: bool = False) -> subprocess.Popen:
    """A stand-in for a cell's training: a process in a session of its own."""
    code = "import signal, time\n"
    if ignore_sigterm:
        code += "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
    code += "print('up', flush=True)\ntime.sleep(120)\n"
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, start_new_session=True
    )
    assert proc.stdout is not None and proc.stdout.readline() == b"up\n"
    return proc


def _record_fit(cell: Cell, pid: int, **change: Any) -> None:
    record = {"pid": pid, "host": socket.gethostname(), "start": process_start(pid)}
    atomic_write_json(cell.path("fit.json"), {**record, **change})


def test_a_new_try_stops_the_training_an_earlier_try_left_running(tmp_path: Path) -> None:
    cell = _cell(tmp_path)
    cell.dir.mkdir(parents=True)
    assert runner.stop_orphan_fit(cell) is None  # no record
    for ignore_sigterm, signum in ((False, signal.SIGTERM), (True, signal.SIGKILL)):
        proc = _sleeper(ignore_sigterm)
        try:
            _record_fit(cell, proc.pid)
            assert runner.stop_orphan_fit(cell, grace=0.5) == proc.pid
            assert proc.wait(timeout=10) == -signum
            assert not cell.path("fit.json").exists()
        finally:
            proc.kill()
            proc.wait()


def test_a_training_record_stops_only_the_process_it_names(tmp_path: Path) -> None:
    cell = _cell(tmp_path)
    cell.dir.mkdir(parents=True)
    proc = _sleeper()
    try:
        # the same pid with another start time: the id was reused, the training has ended
        _record_fit(cell, proc.pid, start="1")
        assert runner.stop_orphan_fit(cell, grace=0.5) is None
        assert not cell.path("fit.json").exists()
        # another machine's training cannot be stopped from here; its record stays
        _record_fit(cell, proc.pid, host="another-host")
        assert runner.stop_orphan_fit(cell, grace=0.5) is None
        assert cell.path("fit.json").exists()
        assert proc.poll() is None
    finally:
        proc.kill()
        proc.wait()
    _record_fit(cell, proc.pid)  # reaped: no start time
    assert runner.stop_orphan_fit(cell) is None and not cell.path("fit.json").exists()
    atomic_write_json(cell.path("fit.json"), {"pid": "twelve"})
    with pytest.raises(ValueError, match=r"fit\.json: not a training process record"):
        runner.stop_orphan_fit(cell)


def test_a_training_is_recorded_while_it_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cell = _cell(tmp_path)
    cell.dir.mkdir(parents=True)
    seen = tmp_path / "seen"
    fit = (
        "import json, os, pathlib, sys\n"
        f"record = json.loads(pathlib.Path({str(cell.path('fit.json'))!r}).read_text())\n"
        f"pathlib.Path({str(seen)!r}).write_text(json.dumps(record['pid'] == os.getpid()))\n"
    )
    monkeypatch.setattr(runner, "lightning_command", lambda: [sys.executable, "-c", fit])
    orphan = _sleeper()
    try:
        _record_fit(cell, orphan.pid)
        runner._fit(cell, time.monotonic() + 60)
        assert orphan.wait(timeout=10) == -signal.SIGTERM  # stopped before the new training
    finally:
        orphan.kill()
        orphan.wait()
    assert json.loads(seen.read_text()) is True
    assert cell.path("fit.done").exists() and not cell.path("fit.json").exists()


def test_a_cell_killed_outright_has_its_training_stopped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The cell process starts a training in its own session (recorded) and a worker in
    its group, and dies of SIGKILL; the launcher stops both before the next cell."""
    pid_file = tmp_path / "fit_pid"
    sleeper = "import time; time.sleep(120)"
    child = (
        "import json, os, pathlib, signal, socket, subprocess, sys\n"
        f"sys.path.insert(0, {str(REPO)!r})\n"
        "from benchmarks.suite.cells import atomic_write_json, process_start\n"
        f"proc = subprocess.Popen([sys.executable, '-c', {sleeper!r}], start_new_session=True)\n"
        "cell_dir = pathlib.Path(sys.argv[1])\n"
        "atomic_write_json(cell_dir / 'fit.json', {'pid': proc.pid, 'host': socket.gethostname(),"
        " 'start': process_start(proc.pid)})\n"
        f"worker = subprocess.Popen([sys.executable, '-c', {sleeper!r}])\n"
        f"pathlib.Path({str(pid_file)!r}).write_text(f'{{proc.pid}} {{worker.pid}}')\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    real_popen = subprocess.Popen

    def popen(args: list[str], **kwargs: Any) -> subprocess.Popen:
        return real_popen([sys.executable, "-c", child, args[4]], **kwargs)

    monkeypatch.setattr(runner.subprocess, "Popen", popen)
    monkeypatch.setattr(runner, "prepare_data", lambda cells: None)
    cell = runner.plan_cells(SMOKE, ["main"], tmp_path / "root")[0]
    try:
        runner.LocalLauncher().run([cell], advance=lambda c: None)
        fit, worker = map(int, pid_file.read_text().split())
        deadline = time.monotonic() + 10  # the worker's SIGKILL is not waited for
        while process_start(worker) is not None and time.monotonic() < deadline:
            time.sleep(0.05)
        # both stopped (an unreaped zombie counts)
        assert process_start(fit) is None and process_start(worker) is None
    finally:
        if pid_file.exists():
            for pid in map(int, pid_file.read_text().split()):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
    failure = cell.failure()
    assert failure is not None and failure["stage"] == "cell"
    assert f"ended with {-signal.SIGKILL}" in failure["reason"]
    assert not cell.path("fit.json").exists()


def test_submitit_local_executor_runs_the_cells(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("submitit")
    here = str(Path(__file__).resolve().parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(REPO), here]))
    cells = runner.plan_cells(SMOKE, ["bc_transformer"], tmp_path / "root")
    launcher = runner.SubmititLauncher(
        tmp_path / "submitit", cluster="local", prepare=False, timeout_min=5,
        function=fake_execute,
    )  # fmt: skip
    states = runner.run_cells(cells, tmp_path / "results", launcher, progress=False)
    assert set(states.values()) == {"done"}
    for cell in cells:
        assert json.loads(cell.path("job_ran").read_text()) == {"row": cell.spec.row}
    assert len(list((tmp_path / "results").glob("*.json"))) == len(cells)


# -- report ------------------------------------------------------------------------------------
def _fixture(folder: Path, root: Path) -> dict[str, dict]:
    """Two seeds of four rows with known outcomes (QUICK's plans)."""
    folder.mkdir(parents=True)
    out = {}
    rates = {"image": 0.25, "fc_graph": 0.5, "sir_l1": 0.75, "sir_bce": 0.75}
    for cell in runner.plan_cells(QUICK, ["main"], root):
        m = fake_metrics(cell.spec, rate=rates[cell.spec.row], drop=0.25)
        (folder / f"{cell.spec.row}_seed{cell.spec.seed}.json").write_text(json.dumps(m))
        out[cell.name] = m
    return out


def test_report_tables_carry_episodes_and_intervals(tmp_path: Path) -> None:
    data = _fixture(tmp_path / "res", tmp_path / "root")
    results = report.load_results(tmp_path / "res", "quick")
    found = results.rate("sir_l1")
    assert found is not None
    interval, per_seed = found
    counts = {}
    for seed in (0, 1):
        eps = [e for e in data[f"sir_l1/seed{seed}"]["episodes"] if e["distractors"] == 0]
        counts[seed] = (sum(e["success"] for e in eps), len(eps))
    assert interval == pooled_wilson(counts)
    assert interval.n == 2 * len(QUICK.tasks) * QUICK.episodes
    assert per_seed == {s: k / n for s, (k, n) in counts.items()}

    same = results.compare("sir_bce", "sir_l1")
    assert same is not None and same.interval.estimate == 0 and not same.distinguishable()
    better = results.compare("sir_l1", "image")
    assert better is not None and better.interval.estimate > 0
    drop = results.drop("image")
    assert drop is not None and drop.interval.n == 2 * len(QUICK.tasks) * QUICK.episodes

    doc = report.write_report(
        QUICK, ["main", "distractors"], tmp_path / "res", doc=tmp_path / "results.md",
        figures=tmp_path / "fig",
    )  # fmt: skip
    text = doc.read_text()
    assert f"(n={interval.n})" in text and "± 0.0" not in text
    assert "SIR (BCE) − SIR (L1, paper): 0.0 pp" in text
    assert "not distinguishable at this N" in text
    assert "| Image | " in text and "drop (0 − 3-9)" in text
    assert (tmp_path / "fig" / "suite_quick_main.png").stat().st_size > 1000
    summary = json.loads((tmp_path / "res" / "summary.json").read_text())
    assert summary["experiments"]["main"]["success"]["sir_l1"]["n"] == interval.n


def test_readings_go_under_their_tables_and_say_when_the_table_moved_on(tmp_path: Path) -> None:
    data = _fixture(tmp_path / "res", tmp_path / "root")
    main_cells = sorted(n for n in data if n.split("/")[0] in profiles.EXPERIMENTS["main"].rows)
    readings = tmp_path / "res" / report.READINGS
    readings.write_text(
        "## main\n"
        f"cells: {' '.join(main_cells)}\n\nSIR above Image here.\n\n"
        "## distractors\ncells: image/seed0\n\nImage drops.\n"
    )
    got = report.load_readings(readings)
    assert got["main"] == report.Reading(frozenset(main_cells), "SIR above Image here.")
    doc = report.write_report(
        QUICK, ["main", "distractors"], tmp_path / "res", doc=tmp_path / "results.md",
        figures=tmp_path / "fig",
    )  # fmt: skip
    text = doc.read_text()
    main, distractors = text.split("## Unseen distractor objects")
    assert "SIR above Image here." in main and "Image drops." in distractors
    assert "written for other cells" not in main  # the cells it read are the table's
    assert "written for other cells than the table's: the table now also has" in distractors
    assert report.load_readings(tmp_path / "none.md") == {}
    for bad, match in (
        ("## mian\ncells: sir_l1/seed0\n", r"readings\.md:1: unknown experiment 'mian'"),
        ("## main\nSIR wins\n", r"readings\.md:2: a reading starts with 'cells: "),
        ("## main\ncells: sir/seed0\n", r"readings\.md:2: 'sir/seed0' is not a cell"),
        ("## main\n", r"the reading of 'main' has no 'cells:' line"),
        ("intro\n## main\ncells: sir_l1/seed0\n", r"readings\.md:1: text before the first"),
        ("## main\ncells: sir_l1/seed0\n## main\ncells: sir_l1/seed0\n", "has a reading alr"),
    ):
        readings.write_text(bad)
        with pytest.raises(ValueError, match=match):
            report.load_readings(readings)


def test_report_refuses_foreign_files(tmp_path: Path) -> None:
    _fixture(tmp_path / "res", tmp_path / "root")
    with pytest.raises(ValueError, match=r"a cell of profile 'quick', not 'smoke'"):
        report.load_results(tmp_path / "res", "smoke")
    (tmp_path / "res" / "x_seed0.json").write_text('{"row": "x", "episodes": []}')
    with pytest.raises(ValueError, match=r"x_seed0\.json: a cell of profile None"):
        report.load_results(tmp_path / "res", "quick")


def test_command_line_errors_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert suite_main(["status", "--profile", "big"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "python -m benchmarks.suite status: error: unknown profile 'big'; profiles: "
        "['paper', 'quick', 'smoke']"
    ]
    assert suite_main(["status", "--profile", "smoke", "--only", "main,nope"]) == 2
    assert "unknown experiments ['nope']" in capsys.readouterr().err
    assert suite_main(["status", "--profile", "smoke", "--only", "main", "--rows", "topk"]) == 2
    assert "rows ['topk'] are not in the chosen experiments" in capsys.readouterr().err


def test_rows_select_cells_in_the_order_given(tmp_path: Path) -> None:
    cells = runner.plan_cells(QUICK, ["main", "sparsification"], tmp_path)
    chosen = runner.select_rows(cells, ["topk", "sir_bce", "topk"])
    assert [(c.spec.row, c.spec.seed) for c in chosen] == [("topk", s) for s in QUICK.seeds] + [
        ("sir_bce", s) for s in QUICK.seeds
    ]
    # the same cells (same directories and plans) as the full plan's
    full = {c.name: c.spec.fingerprint() for c in cells}
    assert all(full[c.name] == c.spec.fingerprint() for c in chosen)


# -- end to end --------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(3600)  # its two suite runs may take 3000 s and 600 s
def test_smoke_profile_end_to_end(tmp_path: Path) -> None:
    """The smoke profile's main experiment: real collection, training and rollouts."""
    root, res = tmp_path / "root", tmp_path / "res"
    cmd = [sys.executable, "-m", "benchmarks.suite", "run", "--profile", "smoke", "--only",
           "main", "--root", str(root), "--results", str(res), "--no-progress"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=3000)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "4 cells: 4 done" in done.stdout
    metrics = json.loads((res / "sir_l1_seed0.json").read_text())
    clean = [e for e in metrics["episodes"] if e["distractors"] == 0]
    assert len(clean) == len(SMOKE.tasks) * SMOKE.episodes
    # SIR (L1) is a row of the distractors experiment too: its cell ran both settings
    assert len(metrics["episodes"]) == 2 * len(clean)
    assert metrics["explanations"], "SIR's rollouts record its sub-graphs"
    again = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "4 cells: 4 done" in again.stdout


def test_the_explanations_page_is_built_from_the_cells_rollouts(tmp_path: Path) -> None:
    sys.path.insert(0, str(REPO / "tests" / "explain"))
    from explain_factory import record_dict

    root, res = tmp_path / "root", tmp_path / "res"
    res.mkdir()
    assert report.explanations_html(QUICK, root, tmp_path / "page.html") is None  # nothing run
    for cell in runner.plan_cells(QUICK, ["explanations", "distractors"], root):
        m = fake_metrics(cell.spec)
        (res / f"{cell.spec.row}_seed{cell.spec.seed}.json").write_text(json.dumps(m))
    rollouts = root / "cells" / "sir_l1" / "seed0" / runner.ROLLOUTS
    rollouts.parent.mkdir(parents=True)
    lines = [
        json.dumps(record_dict(episode_id=f"e{i}", model="sir_l1", seed=i, success=i % 2 == 0))
        for i in range(3)
    ]
    rollouts.write_text("\n".join(lines) + "\n")
    doc = report.write_report(
        QUICK, ["explanations", "distractors"], res, doc=tmp_path / "results.md",
        figures=tmp_path / "fig", root=root,
    )  # fmt: skip
    page = tmp_path / "fig" / "suite_quick_explanations.html"
    html = page.read_text()
    assert "sir_l1" in html and "lift_red_cube" in html
    assert "(fig/suite_quick_explanations.html)" in doc.read_text()
    assert sorted(p.name for p in (tmp_path / "fig").iterdir() if "explanations" in p.name) == [
        "suite_quick_explanations.html"
    ]  # the page alone: its figures are inlined


def test_local_launcher_prepares_each_rows_data_before_its_cell(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Data stages run outside the cell's time limit; one that fails fails its cell only."""
    cells = runner.plan_cells(SMOKE, ["main"], tmp_path / "root")
    order: list[str] = []

    def prepare(batch: list[Cell]) -> None:
        (cell,) = batch
        order.append(f"data {cell.name}")
        if cell.spec.row == "fc_graph":
            raise RuntimeError("the data stages of row fc_graph failed (1):\nno GL")

    class Proc:
        def __init__(self, cmd: list[str], **kwargs: object) -> None:
            cell = next(c for c in cells if str(c.dir) == cmd[4])
            order.append(f"cell {cell.name}")
            atomic_write_json(cell.path("metrics.json"), fake_metrics(cell.spec))

        def wait(self, timeout: float | None = None) -> int:
            return 0

    monkeypatch.setattr(runner, "prepare_data", prepare)
    monkeypatch.setattr(runner.subprocess, "Popen", Proc)
    states = runner.run_cells(cells, tmp_path / "res", runner.LocalLauncher(), progress=False)
    assert order[:2] == [f"data {cells[0].name}", f"cell {cells[0].name}"]
    assert "cell fc_graph/seed0" not in order
    assert states["fc_graph/seed0"] == "failed"
    failure = next(c for c in cells if c.spec.row == "fc_graph").failure()
    assert failure is not None and failure["stage"] == "data" and "no GL" in failure["reason"]
    assert sum(s == "done" for s in states.values()) == len(cells) - 1


def test_the_explanations_page_of_more_cells_is_kept_when_a_clone_has_fewer_rollouts(
    tmp_path: Path,
) -> None:
    """A fresh clone holds the committed results of cells whose rollouts stayed on another
    machine: its few rollouts must not overwrite the page built from all of them."""
    sys.path.insert(0, str(REPO / "tests" / "explain"))
    from explain_factory import record_dict

    root, page = tmp_path / "root", tmp_path / "page.html"

    tasks = ["lift_red_cube", "lift_orange_ball", "topple_blue_cylinder"]  # QUICK's order

    def rollouts(row: str, seed: int) -> None:
        path = root / "cells" / row / f"seed{seed}" / runner.ROLLOUTS
        path.parent.mkdir(parents=True, exist_ok=True)
        lines = [json.dumps(record_dict(episode_id=f"{row}{seed}{i}", model=row, seed=i,
                                        task=task, family=task.split("_")[0]))
                 for i, task in enumerate(tasks)]  # fmt: skip
        path.write_text("\n".join(lines) + "\n")

    rollouts("sir_l1", 0)
    rollouts("sir_l1", 1)
    assert report.explanations_html(QUICK, root, page) == page
    assert report.page_cells(page) == ["sir_l1/seed0", "sir_l1/seed1"]
    built = page.read_text()
    graphs = sorted(re.findall(r'<img alt="explanation/([^"]+)"', built))
    assert graphs == ["sir_l1/lift_red_cube", "sir_l1/topple_blue_cylinder"]  # a family's first

    shutil.rmtree(root)  # another machine: only a TopK cell's rollouts
    rollouts("topk", 0)
    assert report.explanations_html(QUICK, root, page) == page
    assert page.read_text() == built, "the page of two SIR cells was overwritten"

    rollouts("sir_l1", 0)
    rollouts("sir_l1", 1)  # every cell the page saw, and one more: rebuilt
    report.explanations_html(QUICK, root, page)
    assert report.page_cells(page) == ["sir_l1/seed0", "sir_l1/seed1", "topk/seed0"]

    unmarked = tmp_path / "unmarked.html"
    unmarked.write_text("<html><head></head><body>old</body></html>")
    assert report.page_cells(unmarked) is None
    report.explanations_html(QUICK, root, unmarked, done=["threshold/seed0", "topk/seed0"])
    assert "old" in unmarked.read_text(), "a done cell without rollouts here: kept"
    report.explanations_html(QUICK, root, unmarked, done=["topk/seed0"])
    assert report.page_cells(unmarked) == ["sir_l1/seed0", "sir_l1/seed1", "topk/seed0"]
    assert "without rollouts" not in unmarked.read_text()

    partial = tmp_path / "partial.html"  # the finished cells it lacks are named on it
    report.explanations_html(QUICK, root, partial, done=["sir_bce/seed1", "topk/seed0"])
    assert report.page_cells(partial) == ["sir_l1/seed0", "sir_l1/seed1", "topk/seed0"]
    body = partial.read_text().split("<body>", 1)[1]
    assert body.startswith("<p><b>Finished cells without rollouts") and "sir_bce/seed1" in body


def test_ablation_rows_build_on_sir_bce_and_are_compared_with_it() -> None:
    # SIR (L1, paper) sits at FC-Graph's floor in the quick profile: ablating it measures
    # nothing, so every row that varies one part of SIR stacks its file on SIR (BCE)'s
    ablations = ("label_box", "crop", "fusion", "points", "bc_sir", "sir_proprio",
                 "sir_shared", "sir_predicted")  # fmt: skip
    for name in ablations:
        configs = profiles.ROWS[name].configs
        assert configs[0] == profiles.ROWS["sir_bce"].configs[0] == "variants/sir.yaml", name
        assert "variants/sir_l1.yaml" not in configs, name
    pairs = {p for e in ("features", "fidelity", "predicted") for p in report.COMPARISONS[e]}
    for name in ("label_box", "fusion", "points", "sir_proprio", "sir_shared", "sir_predicted"):
        assert (name, "sir_bce") in pairs or ("sir_bce", name) in pairs, name
    for exp in ("features", "predicted", "distractors"):
        assert "sir_bce" in profiles.EXPERIMENTS[exp].rows, exp
    assert "sir_bce" in QUICK.experiment_rows("features")
