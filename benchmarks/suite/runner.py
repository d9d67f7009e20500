"""Plans the suite's cells and runs them: one after another here, or as SLURM jobs through
submitit.

A cell runs in a process of its own (``python -m benchmarks.suite cell <dir>``): a plain
``lightning fit`` of its row (a child process, resumed from ``last.ckpt``), then its
evaluation episodes (appended to ``rollouts.jsonl``, resumed), then ``metrics.json``. The
working directory of every cell is the profile's run directory, so the demos, pre-trained
encoders and scene-graph caches (``data/`` there) are built once by the first cell that
needs them and shared by the rest.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from benchmarks._machine import machine_info
from benchmarks.suite.cells import (
    COMMITS,
    DONE,
    FIT_DONE,
    FIT_PROCESS,
    REPO,
    SPEC,
    WALL,
    Cell,
    CellSpec,
    atomic_write_json,
    config_digests,
    process_start,
    read_json,
)
from benchmarks.suite.profiles import (
    EXPERIMENTS,
    PREDICTED_EVALUATION,
    ROWS,
    Profile,
    distractor_count,
)

__all__ = [
    "DATA_FILE",
    "ROLLOUTS",
    "LocalLauncher",
    "SubmititLauncher",
    "cell_commits",
    "cell_metrics",
    "execute_cell",
    "export_metrics",
    "lightning_command",
    "plan_cells",
    "prepare_data",
    "run_cells",
    "select_rows",
    "stop_orphan_fit",
    "stop_when_parent_dies",
]

#: The profile's demo file, relative to its run directory.
DATA_FILE = "data/suite.hdf5"
ROLLOUTS = "rollouts.jsonl"
#: Rollouts of a cell's checkpoint on the segmenter's scene graphs (rows ``evaluated_from``).
PREDICTED_ROLLOUTS = "rollouts_predicted.jsonl"
BASE_CONFIGS = ("conf/sir.yaml", "conf/suite/base.yaml")


def _fit_args(profile: Profile, row_name: str, seed: int) -> list[str]:
    row = ROWS[row_name]
    configs = [*BASE_CONFIGS, *(f"conf/{c}" for c in row.configs)]
    args: list[str] = []
    for cfg in configs:
        args += ["-c", cfg]
    epochs = profile.row_epochs(row.kind)
    args += [
        "--seed_everything", str(seed),
        "--trainer.default_root_dir", f"cells/{row_name}/seed{seed}",
        "--trainer.max_epochs", str(epochs),
        "--data.init_args.data_path", DATA_FILE,
        "--collect.tasks", json.dumps(list(profile.tasks)),
        "--collect.demos_per_task", str(profile.demos_per_task),
        *profile.overrides,
        *(profile.image_overrides if row.kind == "image" else ()),
        *row.overrides,
    ]  # fmt: skip
    return args


def _distractor_rows(profile: Profile) -> set[str]:
    """Rows evaluated with distractors: those of the profile's distractor experiments (not
    of the experiments selected for one run, so a cell's plan never depends on ``--only``)."""
    return {
        r
        for e in profile.experiments
        if EXPERIMENTS[e].distractors
        for r in profile.experiment_rows(e)
    }


def _evaluated_rows(profile: Profile) -> dict[str, list[str]]:
    """Trained row → the rows that evaluate its checkpoints with other scene graphs, over
    the profile's experiments (like :func:`_distractor_rows`, independent of ``--only``)."""
    out: dict[str, list[str]] = {}
    for e in profile.experiments:
        for r in profile.experiment_rows(e):
            base = ROWS[r].evaluated_from
            if base is not None and r not in out.get(base, []):
                out.setdefault(base, []).append(r)
    return out


def plan_cells(profile: Profile, experiments: Sequence[str], root: Path) -> list[Cell]:
    """The cells of ``experiments`` in ``profile``: one per (row, training seed), each row
    once however many experiments share it, in experiment order. A row that only
    evaluates another's checkpoints (``evaluated_from``) has no cells: that row's cells run
    its episodes, and the row it evaluates is planned with it."""
    wanted = [r for e in experiments for r in profile.experiment_rows(e)]
    rows = list(dict.fromkeys(ROWS[r].evaluated_from or r for r in wanted))
    with_distractors = _distractor_rows(profile)
    evaluated = _evaluated_rows(profile)
    eval_seeds = tuple(range(profile.episodes))
    cells = []
    for row in rows:
        plan: dict[int, tuple[int, ...]] = {0: eval_seeds}
        if row in with_distractors:
            for s in eval_seeds:
                count = distractor_count(s)
                plan[count] = (*plan.get(count, ()), s)
        configs = [*BASE_CONFIGS, *(f"conf/{c}" for c in ROWS[row].configs)]
        predicted = {r: eval_seeds for r in evaluated.get(row, [])}
        if predicted:
            configs.append(f"conf/{PREDICTED_EVALUATION}")
        for seed in profile.seeds:
            spec = CellSpec(
                profile=profile.name,
                row=row,
                seed=seed,
                fit_args=tuple(_fit_args(profile, row, seed)),
                configs=config_digests(configs),
                tasks=profile.tasks,
                eval_seeds=eval_seeds,
                distractor_seeds=plan,
                eval_workers=profile.eval_workers,
                timeout=profile.cell_timeout,
                predicted=predicted,
                grad_cam=ROWS[row].grad_cam,
                horizons=dict(profile.horizons),
            )
            cells.append(Cell(root, spec))
    return cells


def select_rows(cells: Sequence[Cell], rows: Sequence[str]) -> list[Cell]:
    """The cells of ``rows``, in the order of ``rows`` (seeds in plan order): a part of a run,
    e.g. the rows that calibrate a profile first. The report still reads every done cell.

    Raises:
        ValueError: a row that is not a row of the planned experiments (the message lists
            them).
    """
    planned = list(dict.fromkeys(c.spec.row for c in cells))
    unknown = [r for r in rows if r not in planned]
    if unknown:
        raise ValueError(f"rows {unknown} are not in the chosen experiments; their rows: {planned}")
    return [c for r in dict.fromkeys(rows) for c in cells if c.spec.row == r]


# -- one cell ----------------------------------------------------------------------------------
def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _note_commit(cell: Cell, stage: str) -> None:
    """Add the checked-out commit to the commits ``stage`` ran at (``commits.json``): a cell
    resumed after a checkout has run on more than one."""
    path = cell.path(COMMITS)
    commits: dict[str, list[str]] = dict(read_json(path)) if path.exists() else {}
    now = _commit()
    if now not in commits.setdefault(stage, []):
        commits[stage].append(now)
        atomic_write_json(path, commits)


def cell_commits(cell: Cell) -> tuple[str, dict[str, list[str]]]:
    """The commit a cell's results belong to, the first its training ran at (the checked-out
    one where the cell recorded none, as before ``commits.json``), and every commit per
    stage."""
    path = cell.path(COMMITS)
    commits: dict[str, list[str]] = dict(read_json(path)) if path.exists() else {}
    first = (commits.get("fit") or commits.get("evaluate") or [_commit()])[0]
    return first, commits


def _machine() -> str:
    info = machine_info()
    model = info.get("cpu_model", info["arch"])
    if "cpu_family_model" in info:
        model += f" (family/model {info['cpu_family_model']})"
    return f"{model}, {info['cpu_count']} cores"


def lightning_command() -> list[str]:
    """The ``lightning`` entry point of this interpreter's environment (the module where
    the script is not installed)."""
    script = Path(sys.executable).with_name("lightning")
    return [str(script)] if script.exists() else [sys.executable, "-m", "sir_pyg"]


def stop_orphan_fit(cell: Cell, grace: float = 60.0) -> int | None:
    """Stop the training an earlier try of ``cell`` left running.

    The training is started with ``setsid`` (a process group of its own), so a cell
    process killed by a signal it cannot hand on (SIGKILL, the out-of-memory killer) leaves
    it running, and a new try would train a second time into the same checkpoint directory.
    The training's record (``fit.json``: pid, host, start time) tells whether it still runs;
    it gets SIGTERM (Lightning stops after the batch in progress), then SIGKILL after
    ``grace`` seconds.

    Args:
        cell (Cell): the cell.
        grace (float, optional): seconds between SIGTERM and SIGKILL. (default: :obj:`60.0`)

    Returns:
        the process id stopped, or ``None``: no record, the process has ended, or it runs
        on another machine (which this one cannot stop; its record stays).

    Raises:
        ValueError: ``fit.json`` is not such a record (the message names it).
    """
    path = cell.path(FIT_PROCESS)
    if not path.exists():
        return None
    info = read_json(path)
    try:
        pid, host, start = int(info["pid"]), str(info["host"]), info["start"]
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: not a training process record ({err!r}); {info!r}") from None
    if host != socket.gethostname():
        return None
    if start is None or process_start(pid) != start:
        path.unlink(missing_ok=True)
        return None
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 30.0)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pid, sig)  # its group: its data-loader workers too
        deadline = time.monotonic() + wait
        while (running := process_start(pid) == start) and time.monotonic() < deadline:
            time.sleep(0.05)
        if not running:
            break
    else:
        raise RuntimeError(f"training process {pid} of cell {cell.name} survived SIGKILL")
    path.unlink(missing_ok=True)
    return pid


def _fit(cell: Cell, deadline: float) -> None:
    stop_orphan_fit(cell)
    spec = cell.spec
    args = [a if not a.startswith("conf/") else str(REPO / a) for a in spec.fit_args]
    cmd = [*lightning_command(), "fit", *args, "--ckpt_path", "last"]
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    with open(cell.path("fit.log"), "ab") as log:
        log.write(f"\n$ {' '.join(cmd)}\n".encode())
        log.flush()
        proc = subprocess.Popen(
            cmd, cwd=cell.root, stdout=log, stderr=subprocess.STDOUT, env=env,
            start_new_session=True,
        )  # fmt: skip
        atomic_write_json(
            cell.path(FIT_PROCESS),
            {"pid": proc.pid, "host": socket.gethostname(), "start": process_start(proc.pid)},
        )
        try:
            code = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise TimeoutError(
                f"training ran past the cell's {spec.timeout:.0f} s; last.ckpt is kept and a "
                "rerun resumes from it"
            ) from None
        except BaseException:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
            raise
        finally:
            if proc.poll() is not None:
                cell.path(FIT_PROCESS).unlink(missing_ok=True)
    if code != 0:
        tail = cell.path("fit.log").read_text(errors="replace").strip().splitlines()[-15:]
        raise RuntimeError(f"lightning fit exited with {code}:\n" + "\n".join(tail))
    cell.path(FIT_DONE).write_text(f"{time.time()}\n")


@contextlib.contextmanager
def working_directory(path: Path) -> Iterator[None]:
    """``os.chdir`` for a block (``contextlib.chdir`` needs Python 3.11)."""
    before = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(before)


def predicted_scene_graph() -> dict[str, Any]:
    """The scene-graph settings of :data:`PREDICTED_EVALUATION` (its
    ``data.init_args.scene_graph``).

    Raises:
        ValueError: the file has no such settings.
    """
    import yaml

    path = REPO / "conf" / PREDICTED_EVALUATION
    doc = yaml.safe_load(path.read_text()) or {}
    settings = doc.get("data", {}).get("init_args", {}).get("scene_graph")
    if not isinstance(settings, dict) or "segmenter" not in settings:
        raise ValueError(f"{path}: no data.init_args.scene_graph.segmenter")
    return settings


def _ensure_segmenter(cell: Cell, segmenter: str) -> None:
    """Train the segmenter of :data:`PREDICTED_EVALUATION` (``segmenter``, relative to the run
    directory) on the profile's demos unless it exists (the pretrain stage, as a row trained
    on predicted graphs would)."""
    if (cell.root / segmenter).is_file():
        return
    args = [a if not a.startswith("conf/") else str(REPO / a) for a in cell.spec.fit_args]
    args += ["-c", str(REPO / "conf" / PREDICTED_EVALUATION)]
    with open(cell.path("fit.log"), "ab") as log:
        env = {**_child_env(), "OMP_WAIT_POLICY": "PASSIVE"}  # spinning OpenMP: 10x slower
        proc = subprocess.run(
            [sys.executable, "-m", "sir_pyg.pipeline", "pretrain", *args],
            cwd=cell.root, env=env, stdout=log, stderr=subprocess.STDOUT, check=False,
        )  # fmt: skip
    if proc.returncode != 0:
        tail = cell.path("fit.log").read_text(errors="replace").strip().splitlines()[-15:]
        raise RuntimeError(
            f"training the segmenter exited with {proc.returncode}:\n" + "\n".join(tail)
        )


def _evaluate(cell: Cell) -> None:
    from sir_pyg.pipeline.evaluate import evaluate_checkpoint

    spec = cell.spec
    ckpt = cell.dir / "checkpoints" / "last.ckpt"
    if not ckpt.is_file():
        raise FileNotFoundError(f"{ckpt}: the training wrote no last.ckpt")
    # (rollouts file, model name, seeds, distractor count, options) of each evaluation.
    runs: list[tuple[str, str, tuple[int, ...], int, dict[str, Any]]] = [
        (ROLLOUTS, spec.row, seeds, count, {"grad_cam": spec.grad_cam})
        for count, seeds in sorted(spec.distractor_seeds.items())
    ]
    if spec.predicted:
        predicted = predicted_scene_graph()
        runs += [
            (PREDICTED_ROLLOUTS, row, seeds, 0, {"scene_graph": predicted})
            for row, seeds in sorted(spec.predicted.items())
        ]
    # The checkpoint names its encoders relative to the run directory, as fit saw them.
    with working_directory(cell.root):
        if spec.predicted:
            _ensure_segmenter(cell, predicted["segmenter"])
        for rollouts, model, seeds, count, options in runs:
            evaluate_checkpoint(
                ckpt,
                cell.path(rollouts),
                tasks=list(spec.tasks),
                episodes=len(seeds),
                seeds=list(seeds),
                distractors=count,
                workers=spec.eval_workers,
                model=model,
                train_seed=spec.seed,
                progress=False,
                horizons=spec.horizons or None,
                **options,
            )


def _episodes(records: Sequence[Any]) -> list[dict[str, Any]]:
    """Every episode's outcome, sorted (the statistics pair rows by episode)."""
    return [
        {
            "task": r.task,
            "family": r.family,
            "eval_seed": r.seed,
            "distractors": r.distractors,
            "success": bool(r.success),
            "failure": r.failure,
            "steps": r.steps,
        }
        for r in sorted(records, key=lambda r: (r.task, r.distractors, r.seed))
    ]


def cell_metrics(cell: Cell, wall: dict[str, float]) -> dict[str, Any]:
    """The cell's results from its rollouts: every episode's outcome (the statistics pair
    rows by episode) and the explanation metrics of the recorded sub-graphs."""
    from sir_pyg.explain.metrics import explanation_metrics, grad_cam_metrics, top_nodes_by_task
    from sir_pyg.explain.records import load_records

    records = load_records(cell.path(ROLLOUTS))
    expected = sum(len(s) for s in cell.spec.distractor_seeds.values()) * len(cell.spec.tasks)
    if len(records) != expected:
        raise RuntimeError(
            f"{cell.path(ROLLOUTS)} holds {len(records)} episodes, the plan {expected}"
        )
    predicted: dict[str, list[dict[str, Any]]] = {}
    if cell.spec.predicted:
        by_row: dict[str, list[Any]] = {}
        for r in load_records(cell.path(PREDICTED_ROLLOUTS)):
            by_row.setdefault(r.model, []).append(r)
        for row, seeds in cell.spec.predicted.items():
            got, want = len(by_row.get(row, [])), len(seeds) * len(cell.spec.tasks)
            if got != want:
                raise RuntimeError(
                    f"{cell.path(PREDICTED_ROLLOUTS)} holds {got} episodes of {row}, the "
                    f"plan {want}"
                )
            predicted[row] = _episodes(by_row[row])
    top = top_nodes_by_task(records)
    commit, commits = cell_commits(cell)
    return {
        "profile": cell.spec.profile,
        "row": cell.spec.row,
        "label": ROWS[cell.spec.row].label,
        "seed": cell.spec.seed,
        "fingerprint": cell.spec.fingerprint(),
        "commit": commit,
        "commits": commits,
        "machine": _machine(),
        "wall_s": wall,
        "episodes": _episodes(records),
        "predicted": predicted,
        "explanations": [m.to_dict() for m in explanation_metrics(records)],
        "grad_cam": [m.to_dict() for m in grad_cam_metrics(records)] if cell.spec.grad_cam else [],
        "top_nodes": {task: views for (_, task), views in top.items()},
    }


def execute_cell(cell_dir: Path) -> dict[str, Any]:
    """Run the cell in ``cell_dir`` to its end (the body of ``python -m benchmarks.suite
    cell``, and of a submitit job): fit unless done, evaluate, write ``metrics.json``.

    A failure is recorded in ``failed.json`` (stage and reason) and re-raised.
    """
    cell_dir = Path(cell_dir)
    spec = CellSpec.from_dict(read_json(cell_dir / "spec.json"))
    cell = Cell(cell_dir.parents[2], spec)
    if cell.state() == "done":
        return cell.metrics()
    cell.claim()
    # seconds per stage over every try: a kill between or inside stages loses no time
    wall: dict[str, float] = dict(read_json(cell.path(WALL))) if cell.path(WALL).exists() else {}
    stage, start = "fit", time.monotonic()

    def spent(name: str) -> None:
        wall[name] = wall.get(name, 0.0) + time.monotonic() - start
        atomic_write_json(cell.path(WALL), wall)

    deadline = start + spec.timeout
    try:
        if not cell.path(FIT_DONE).exists():
            _note_commit(cell, "fit")
            _fit(cell, deadline)
        spent("fit")
        stage, start = "evaluate", time.monotonic()
        _note_commit(cell, "evaluate")
        _evaluate(cell)
        spent("evaluate")
        stage = "metrics"
        metrics = cell_metrics(cell, dict(wall))
        atomic_write_json(cell.path(DONE), metrics)
        return metrics
    except BaseException as err:
        if stage != "metrics":
            spent(stage)
        reason = "interrupted" if isinstance(err, KeyboardInterrupt) else f"{err}"
        if not isinstance(err, (KeyboardInterrupt, TimeoutError, RuntimeError)):
            reason = f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=8)}"
        cell.fail(stage, reason)
        raise
    finally:
        cell.release()


def export_metrics(cell: Cell, results: Path) -> Path:
    """Copy a done cell's ``metrics.json`` to ``<results>/<row>_seed<k>.json`` (the raw
    per-cell JSON kept in git)."""
    out = results / f"{cell.spec.row}_seed{cell.spec.seed}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(cell.path(DONE), out)
    return out


def adopt_exported(cells: Sequence[Cell], results: Path) -> list[Cell]:
    """Mark done the cells whose exported metrics (``<results>/<row>_seed<k>.json``, kept in
    git) answer their current spec: a fresh clone has the results but not ``runs/``, and a
    finished cell is never recomputed. A file whose fingerprint differs is left alone (the
    cell runs again and replaces it).

    Returns:
        the cells adopted.

    Raises:
        ValueError: an exported file is not a cell's metrics (the message names it).
        CellConfigError: the cell's directory was made with another config.
    """
    adopted = []
    for cell in cells:
        out = results / f"{cell.spec.row}_seed{cell.spec.seed}.json"
        if cell.path(DONE).exists() or not out.is_file():
            continue
        metrics = read_json(out)
        if not isinstance(metrics, dict) or "fingerprint" not in metrics:
            raise ValueError(f"{out}: not a cell's metrics (no 'fingerprint')")
        if metrics["fingerprint"] != cell.spec.fingerprint():
            continue
        cell.check_spec()
        cell.dir.mkdir(parents=True, exist_ok=True)
        if not cell.path(SPEC).exists():
            atomic_write_json(
                cell.path(SPEC), {**cell.spec.to_dict(), "fingerprint": cell.spec.fingerprint()}
            )
        atomic_write_json(cell.path(DONE), metrics)
        adopted.append(cell)
    return adopted


# -- many cells --------------------------------------------------------------------------------
def _child_env() -> dict[str, str]:
    env = {**os.environ}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    return env


def _record_death(cell: Cell, code: int | str) -> None:
    """Record a cell whose process ended without writing its own result."""
    if cell.state() in ("failed", "done"):
        return
    log = cell.path("cell.log")
    tail = log.read_text(errors="replace").strip().splitlines()[-10:] if log.exists() else []
    cell.fail("cell", f"the cell process ended with {code}:\n" + "\n".join(tail))


@contextlib.contextmanager
def _removed(path: str) -> Iterator[None]:
    """Delete the directory ``path`` when the block ends, however it ends."""
    try:
        yield
    finally:
        shutil.rmtree(path, ignore_errors=True)


def stop_when_parent_dies(parent: int, interval: float = 1.0) -> threading.Thread:
    """Send this process SIGTERM (which the suite's command takes as Ctrl-C: the cell
    records "interrupted", keeps its last checkpoint and stops its training) once process
    ``parent`` is no longer its parent. A cell runs in a process group of its own, so a
    ``run`` killed by a signal it cannot handle (SIGKILL, the out-of-memory killer) would
    otherwise leave the cell running on, writing into a directory a rerun then uses.

    Args:
        parent (int): the process id of the ``run`` that started this cell.
        interval (float, optional): seconds between two looks at the parent.
            (default: :obj:`1.0`)
    """
    if interval <= 0:
        raise ValueError(f"interval must be positive, got {interval}")

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        os.kill(os.getpid(), signal.SIGTERM)

    thread = threading.Thread(target=watch, name=f"parent-{parent}-watch", daemon=True)
    thread.start()
    return thread


class LocalLauncher:
    """Runs the cells one after another, each in a child process of this machine. Before a
    cell starts, the data stages of its row run (:func:`prepare_data`: demos, encoders,
    scene-graph cache, shared by the rows that use them), so the cell's time limit covers
    its training alone; a failing data stage fails that cell (stage ``data``) and the run
    goes on."""

    def run(self, cells: Sequence[Cell], advance: Callable[[Cell], None]) -> None:
        for cell in cells:
            cell.dir.mkdir(parents=True, exist_ok=True)
            if cell.state() != "done" and not cell.path(FIT_DONE).exists():
                try:
                    prepare_data([cell])
                except RuntimeError as err:
                    cell.fail("data", str(err))
                    advance(cell)
                    continue
            # The cell's temporary files (PyG writes each MessagePassing class's generated
            # module to one per process, never deleted) go with the cell's processes.
            tmp = tempfile.mkdtemp(prefix=f"sir_pyg_{cell.spec.row}_seed{cell.spec.seed}_")
            with open(cell.path("cell.log"), "ab") as log, _removed(tmp):
                proc = subprocess.Popen(
                    [sys.executable, "-m", "benchmarks.suite", "cell", str(cell.dir),
                     "--parent", str(os.getpid()), "--scratch", tmp],
                    cwd=REPO, env={**_child_env(), "TMPDIR": tmp}, stdout=log,
                    stderr=subprocess.STDOUT, start_new_session=True,
                )  # fmt: skip
                try:
                    code: int | str = proc.wait(timeout=cell.spec.timeout * 2 + 600)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                    code = "a kill past twice the cell's timeout"
                except BaseException:
                    # Ctrl-C: the cell writes failed.json ("interrupted") and keeps last.ckpt.
                    os.killpg(proc.pid, signal.SIGINT)
                    try:
                        proc.wait(timeout=60)
                    except subprocess.TimeoutExpired:
                        os.killpg(proc.pid, signal.SIGKILL)
                    raise
            if code != 0:
                # a cell process killed outright leaves its children running: those in its
                # group (evaluation workers, the segmenter's training) and its training,
                # which has a group of its own
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, signal.SIGKILL)
                stop_orphan_fit(cell)
                _record_death(cell, code)
            advance(cell)

    def __repr__(self) -> str:
        return "LocalLauncher()"


class SubmititLauncher:
    """Submits each cell as one job through submitit (SLURM, or its local executor).

    Before submitting, the data stages of every row run here, one after another, so the
    jobs find the shared demos, encoders and caches and never build them twice at once.

    Args:
        folder: submitit's log folder.
        partition: SLURM partition. (default: ``None``)
        gpus_per_cell: GPUs per job (DDP inside a cell). (default: ``0``)
        cpus_per_cell: CPUs per job. (default: ``2``)
        timeout_min: minutes per job. (default: ``60``)
        cluster: ``None`` (submitit picks SLURM where it is), ``"local"`` or ``"debug"``.
            (default: ``None``)
        prepare: run the data stages before submitting. (default: ``True``)
        function: what a job runs with the cell's directory. (default:
            :func:`execute_cell`)
    """

    def __init__(
        self,
        folder: Path,
        partition: str | None = None,
        gpus_per_cell: int = 0,
        cpus_per_cell: int = 2,
        timeout_min: int = 60,
        cluster: str | None = None,
        prepare: bool = True,
        function: Callable[[Path], Any] | None = None,
    ) -> None:
        self.folder = Path(folder)
        self.function = function or execute_cell
        self.partition = partition
        self.gpus_per_cell = int(gpus_per_cell)
        self.cpus_per_cell = int(cpus_per_cell)
        self.timeout_min = int(timeout_min)
        self.cluster = cluster
        self.prepare = prepare

    def executor(self) -> Any:
        try:
            import submitit
        except ImportError as err:  # pragma: no cover - submitit is in the suite's extras
            raise RuntimeError("--launcher submitit needs submitit (pip install submitit)") from err
        ex = submitit.AutoExecutor(folder=str(self.folder), cluster=self.cluster)
        params: dict[str, Any] = {"timeout_min": self.timeout_min, "name": "sir_pyg-suite"}
        if ex.cluster == "slurm":
            params.update(
                slurm_partition=self.partition,
                slurm_gpus_per_node=self.gpus_per_cell or None,
                slurm_cpus_per_task=self.cpus_per_cell,
            )
        ex.update_parameters(**{k: v for k, v in params.items() if v is not None})
        return ex

    def run(self, cells: Sequence[Cell], advance: Callable[[Cell], None]) -> None:
        if self.prepare:
            prepare_data(cells)
        ex = self.executor()
        for cell in cells:
            cell.dir.mkdir(parents=True, exist_ok=True)
        jobs = [(cell, ex.submit(self.function, cell.dir)) for cell in cells]
        for cell, job in jobs:
            try:
                job.result()
            except Exception as err:  # the job's own failure is in failed.json
                _record_death(cell, f"job {job.job_id}: {type(err).__name__}: {err}")
            advance(cell)

    def __repr__(self) -> str:
        return (
            f"SubmititLauncher(partition={self.partition!r}, gpus_per_cell="
            f"{self.gpus_per_cell}, cluster={self.cluster!r})"
        )


def prepare_data(cells: Sequence[Cell]) -> None:
    """Collect the demos, pre-train the encoders and build the scene-graph cache of each
    row (``python -m sir_pyg.pipeline cache``), once per row, one after another.

    Raises:
        RuntimeError: a stage failed (the message has the end of its output).
    """
    seen: set[str] = set()
    for cell in cells:
        if cell.spec.row in seen:
            continue
        seen.add(cell.spec.row)
        args = [a if not a.startswith("conf/") else str(REPO / a) for a in cell.spec.fit_args]
        cell.root.mkdir(parents=True, exist_ok=True)
        env = {**_child_env(), "OMP_WAIT_POLICY": "PASSIVE"}  # as the cells' own processes
        proc = subprocess.run(
            [sys.executable, "-m", "sir_pyg.pipeline", "cache", *args],
            cwd=cell.root, env=env, capture_output=True, text=True, check=False,
        )  # fmt: skip
        if proc.returncode != 0:
            raise RuntimeError(
                f"the data stages of row {cell.spec.row} failed ({proc.returncode}):\n"
                + "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
            )


def run_cells(
    cells: Sequence[Cell],
    results: Path,
    launcher: LocalLauncher | SubmititLauncher | None = None,
    progress: bool = True,
) -> dict[str, str]:
    """Run every cell that is not done; a failed one is tried again (once per call), its
    failure kept when it fails again, and the suite goes on.

    Args:
        cells: the planned cells.
        results: where done cells' metrics are exported (:func:`export_metrics`).
        launcher: how cells run. (default: :class:`LocalLauncher`)
        progress: a bar over the cells, with the cell running, elapsed and time left.

    Returns:
        cell name → state after the run.

    Raises:
        CellConfigError: a cell directory was made with another config (checked for every
            cell before any runs).
    """
    from sir_pyg.progress import progress_bar

    launcher = launcher or LocalLauncher()
    adopt_exported(cells, results)
    for cell in cells:
        cell.check_spec()
        if not cell.path("spec.json").exists():
            cell.dir.mkdir(parents=True, exist_ok=True)
            atomic_write_json(
                cell.path("spec.json"),
                {**cell.spec.to_dict(), "fingerprint": cell.spec.fingerprint()},
            )
    todo = [c for c in cells if c.state() in ("missing", "failed")]
    bar = progress_bar(total=len(todo), desc="cells", unit="cell", enabled=progress)
    if todo:
        bar.set_postfix_str(todo[0].name)

    def advance(cell: Cell) -> None:
        bar.update(1)
        i = todo.index(cell) + 1
        bar.set_postfix_str(todo[i].name if i < len(todo) else "")
        if cell.state() == "done":
            export_metrics(cell, results)

    try:
        launcher.run(todo, advance)
    finally:
        bar.close()
    states: dict[str, str] = {}
    for cell in cells:
        states[cell.name] = cell.state()
        if states[cell.name] == "done":
            export_metrics(cell, results)
    return states
