"""``python -m benchmarks.suite run|status|report|cell``: the benchmarks suite's command.

    run     run every cell of the profile's experiments that is not done (resumes)
    status  every cell as done / running / missing / failed
    report  the tables, plots and docs/results.md from the cells' results on disk
    cell    run one cell (what ``run`` starts for each cell; a submitit job's body)

An expected error is one line ``<prog>: error: ...`` and exit status 2.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from benchmarks.suite.profiles import Profile

PROG = "python -m benchmarks.suite"


def _parser() -> argparse.ArgumentParser:
    from benchmarks.suite.profiles import EXPERIMENTS, PROFILES

    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--profile", default="quick", help=f"one of {sorted(PROFILES)}")
        q.add_argument(
            "--only",
            default=None,
            help=f"comma-separated experiments (default: the profile's): {list(EXPERIMENTS)}",
        )
        q.add_argument(
            "--rows",
            default=None,
            help="comma-separated rows: only these cells of the chosen experiments, in this "
            "order (default: every row)",
        )
        q.add_argument("--root", default=None, help="run directory (runs/suite/<profile>)")
        q.add_argument(
            "--results",
            default=None,
            help="per-cell JSON folder (benchmarks/results/suite/<profile>)",
        )

    run = sub.add_parser("run", help="run the cells that are not done")
    common(run)
    run.add_argument("--launcher", choices=("local", "submitit"), default="local")
    run.add_argument("--partition", default=None, help="SLURM partition (submitit)")
    run.add_argument("--gpus-per-cell", type=int, default=0, help="GPUs per job (submitit)")
    run.add_argument("--cpus-per-cell", type=int, default=2, help="CPUs per job (submitit)")
    run.add_argument(
        "--cluster", default=None, help="submitit cluster: slurm (default where present), local"
    )
    run.add_argument("--no-report", action="store_true", help="do not rebuild the report")
    run.add_argument("--no-progress", action="store_true")
    status = sub.add_parser("status", help="the state of every cell")
    common(status)
    report = sub.add_parser("report", help="tables and figures from the results on disk")
    common(report)
    report.add_argument("--doc", default=None, help="markdown output (docs/results.md)")
    report.add_argument("--figures", default=None, help="figure folder (docs/figures)")
    cell = sub.add_parser("cell", help="run one cell")
    cell.add_argument("dir", help="the cell's directory (with its spec.json)")
    cell.add_argument(
        "--parent",
        type=int,
        default=None,
        help="stop as on Ctrl-C once this process (the `run` that started the cell) is gone",
    )
    cell.add_argument(
        "--scratch",
        default=None,
        help="the cell's temporary directory, which `run` removes after the cell; the cell "
        "removes it itself where `run` is gone (with --parent)",
    )
    return p


def _paths(args: argparse.Namespace) -> tuple[Path, Path]:
    from benchmarks.suite.cells import REPO

    root = Path(args.root) if args.root else REPO / "runs" / "suite" / args.profile
    results = (
        Path(args.results)
        if args.results
        else REPO / "benchmarks" / "results" / "suite" / args.profile
    )
    return root, results


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    from benchmarks.suite.cells import CellConfigError

    try:
        return _dispatch(args)
    except (ValueError, FileNotFoundError, CellConfigError, RuntimeError) as err:
        print(f"{PROG} {args.command}: error: {err}", file=sys.stderr)
        return 2


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _dispatch(args: argparse.Namespace) -> int:
    from benchmarks.suite import profiles, runner

    # a SLURM time limit and `kill` send SIGTERM: it is taken as Ctrl-C, so a cell records
    # why it stopped and the time its stages spent, and `run` hands the interruption on to
    # the cell it is running (the cell is started in its own process group, so a signal to
    # `run` alone does not reach it)
    signal.signal(signal.SIGTERM, _interrupt)
    if args.command == "cell":
        if args.parent is not None:
            runner.stop_when_parent_dies(args.parent)
        try:
            runner.execute_cell(Path(args.dir))
        finally:
            if args.scratch and args.parent is not None and os.getppid() != args.parent:
                shutil.rmtree(args.scratch, ignore_errors=True)
        return 0
    profile = profiles.get_profile(args.profile)
    only = [e.strip() for e in args.only.split(",") if e.strip()] if args.only else None
    experiments = profiles.select_experiments(profile, only)
    root, results = _paths(args)
    cells = runner.plan_cells(profile, experiments, root)
    if args.rows:
        cells = runner.select_rows(cells, [r.strip() for r in args.rows.split(",") if r.strip()])
    if args.command == "status":
        runner.adopt_exported(cells, results)
        print(status_table(cells))
        return 0
    if args.command == "run":
        launcher: runner.LocalLauncher | runner.SubmititLauncher
        if args.launcher == "submitit":
            launcher = runner.SubmititLauncher(
                root / "submitit",
                partition=args.partition,
                gpus_per_cell=args.gpus_per_cell,
                cpus_per_cell=args.cpus_per_cell,
                timeout_min=int(profile.cell_timeout / 60) + 30,
                cluster=args.cluster,
            )
        else:
            launcher = runner.LocalLauncher()
        states = runner.run_cells(cells, results, launcher, progress=not args.no_progress)
        print(status_table(cells))
        if not args.no_report:
            _report(profile, experiments, results, None, None, root)
        return 0 if all(s == "done" for s in states.values()) else 1
    _report(profile, experiments, results, args.doc, args.figures, root)
    return 0


def _report(
    profile: Profile,
    experiments: Sequence[str],
    results: Path,
    doc: str | None,
    figures: str | None,
    root: Path | None = None,
) -> None:
    from benchmarks.suite import report

    report.write_report(
        profile,
        experiments,
        results,
        doc=Path(doc) if doc else None,
        figures=Path(figures) if figures else None,
        root=root,
    )


def status_table(cells: Sequence[object]) -> str:
    """One line per cell: its name, state and, for a failure, the stage and first line."""
    from benchmarks.suite.cells import Cell

    lines = ["| cell | state | detail |", "|---|---|---|"]
    counts: dict[str, int] = {}
    for cell in cells:
        assert isinstance(cell, Cell)
        state = cell.state()
        counts[state] = counts.get(state, 0) + 1
        detail = ""
        if state == "failed":
            info = cell.failure() or {}
            reason = str(info.get("reason", "")).strip().splitlines()
            detail = f"{info.get('stage', '?')}: {reason[0] if reason else ''}"
        elif state == "done":
            wall = cell.metrics().get("wall_s", {})
            detail = f"{sum(wall.values()) / 60:.1f} min"
        elif state == "running":
            info = cell.running() or {}
            detail = f"pid {info.get('pid')} on {info.get('host')}"
        lines.append(f"| {cell.name} | {state} | {detail} |")
    summary = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
    return "\n".join(lines) + f"\n{len(cells)} cells: {summary}"


if __name__ == "__main__":
    sys.exit(main())
