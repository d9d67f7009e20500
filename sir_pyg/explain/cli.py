"""``sir-explain``: build the HTML report and tables of one evaluation run from its JSONL.

Usage::

    sir-explain results.jsonl [more.jsonl ...] --out report_dir [--title T]
        [--max-frames 4] [--max-episodes N] [--decimals 1]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from sir_pyg.explain.records import RecordError, load_records
from sir_pyg.explain.report import build_report

__all__ = ["main", "parser"]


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
        type=int,
        default=None,
        help="episodes given a timeline (default: all)",
    )
    p.add_argument("--decimals", type=int, default=1, help="digits of the success tables")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``sir-explain``.

    Args:
        argv: arguments without the program name (default: ``None``, ``sys.argv[1:]``).

    Returns:
        0 on success, 1 when the records are bad or missing (the reason goes to stderr).
    """
    args = parser().parse_args(argv)
    try:
        records = load_records(args.results)
        if not records:
            raise RecordError(f"no episode records in {', '.join(args.results)}")
        path = build_report(
            records,
            args.out,
            title=args.title,
            max_frames_per_episode=None if args.max_frames < 0 else args.max_frames,
            max_timeline_episodes=args.max_episodes,
            decimals=args.decimals,
        )
    except RecordError as exc:
        print(f"sir-explain: error: {exc}", file=sys.stderr)
        return 1
    print(f"sir-explain: {len(records)} episodes -> {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
