"""Stage 6 of the main job: the explanation report (HTML, tables, plots) of the rollouts
the evaluation wrote (:func:`sir_pyg.explain.report.build_report`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from sir_pyg.explain.report import build_report


def rollout_files(rollouts: str | Path) -> list[Path]:
    """The JSONL files of ``rollouts`` (a file, or a folder: its ``*.jsonl``, sorted)."""
    path = Path(rollouts)
    if path.is_dir():
        return sorted(p for p in path.glob("*.jsonl") if p.is_file())
    if path.is_file():
        return [path]
    raise FileNotFoundError(f"rollouts {str(path)!r}: no such file or folder")


def report_rollouts(
    rollouts: Sequence[str | Path] | str | Path,
    out: str | Path,
    title: str | None = None,
    max_frames_per_episode: int | None = 4,
) -> Path:
    """Build the report of the rollout files (or folders of them) into ``out``; returns the
    path of ``report.html``. Idempotent: it is rebuilt from the files each time, and
    replaces the report that was there.

    Raises:
        FileNotFoundError: a rollout file or folder is missing.
        ValueError: the files hold no episode (or an invalid one; the message names the
            file and line).
    """
    sources = [rollouts] if isinstance(rollouts, (str, Path)) else list(rollouts)
    files = [f for src in sources for f in rollout_files(src)]
    if not files:
        raise ValueError(f"rollouts {[str(s) for s in sources]}: no *.jsonl file")
    return build_report(files, out, title=title, max_frames_per_episode=max_frames_per_episode)
