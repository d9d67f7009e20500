"""``sir-explain``: build the HTML report and tables of one evaluation run from its JSONL.

Usage::

    sir-explain results.jsonl [more.jsonl ...] --out report_dir [--title T]
        [--max-frames 4] [--max-episodes N] [--decimals 1] [--debug]

An expected error (a bad or unreadable JSONL file, a repeated episode, ``--out`` naming a
file, a report that cannot be written) is one line ``sir-explain: error: ...`` on stderr
and exit status 2, as for bad arguments; ``--debug`` adds the traceback.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

from sir_pyg.explain.records import EpisodeRecord, RecordError, load_records
from sir_pyg.explain.report import build_report

__all__ = ["EXIT_ERROR", "main", "parser"]

#: Exit status of an expected error (argparse's status for bad arguments).
EXIT_ERROR = 2


class _UserError(Exception):
    """An expected error of the command's input or output, reported as one line."""


def _non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def parser() -> argparse.ArgumentParser:
    """The command-line parser of ``sir-explain``."""
    p = argparse.ArgumentParser(
        prog="sir-explain",
        description="Success tables, explanation graphs and metrics, plots and a "
        "self-contained HTML report from rollout episode records (JSONL).",
    )
    p.add_argument("results", nargs="+", help="episode-record JSONL files of the run")
    p.add_argument("--out", required=True, help="output directory (created if needed)")
    p.add_argument("--title", default=None, help="report title")
    p.add_argument(
        "--max-frames",
        type=int,
        default=4,
        help="camera frames shown per episode (default: 4; negative: all)",
    )
    p.add_argument(
        "--max-episodes",
        type=_non_negative,
        default=None,
        help="episodes given a timeline (default: all)",
    )
    p.add_argument("--decimals", type=_non_negative, default=1, help="digits of the success tables")
    p.add_argument("--debug", action="store_true", help="print the traceback of an error as well")
    return p


def _one_line(exc: BaseException) -> str:
    # A message spanning lines (an OS error text, a path with a newline) must not break
    # the one-line contract scripts rely on.
    return " ".join(str(exc).splitlines()) or type(exc).__name__


def _report(args: argparse.Namespace) -> tuple[list[EpisodeRecord], Path]:
    out = Path(args.out)
    # Checked before reading: a file there would only fail in mkdir after all the work.
    if out.exists() and not out.is_dir():
        raise _UserError(f"--out {out}: exists and is not a directory")
    records = load_records(args.results)
    if not records:
        raise _UserError(f"no episode records in {', '.join(args.results)}")
    try:
        path = build_report(
            records,
            out,
            title=args.title,
            max_frames_per_episode=None if args.max_frames < 0 else args.max_frames,
            max_timeline_episodes=args.max_episodes,
            decimals=args.decimals,
        )
    except OSError as exc:  # e.g. a parent of --out is a file, no permission, disk full
        raise _UserError(f"cannot write the report to {out}: {exc}") from exc
    return records, path


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``sir-explain``.

    Args:
        argv: arguments without the program name (default: ``None``, ``sys.argv[1:]``).

    Returns:
        0 on success, :data:`EXIT_ERROR` (2) on an expected error: bad, unreadable or
        empty records, ``--out`` naming a file, a report that cannot be written (one line
        ``sir-explain: error: ...`` on stderr; the traceback too with ``--debug``).
        Bad arguments exit with status 2 through argparse.
    """
    args = parser().parse_args(argv)
    try:
        records, path = _report(args)
    except (RecordError, _UserError) as exc:
        if args.debug:
            traceback.print_exc(file=sys.stderr)
        print(f"sir-explain: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
    print(f"sir-explain: {len(records)} episodes -> {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
