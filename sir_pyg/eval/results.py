"""Rollout records and results files: the JSONL writer and reader, :class:`RolloutResults`.

Every finished episode is appended to a JSONL file as one flushed and fsynced line (keys:
:data:`RECORD_KEYS`, the ``REC_*`` constants of :mod:`sir_pyg.constants`), so a killed run
loses no finished episode; a resumed run drops a truncated last line (with a warning). A
valid file is what ``sir-explain`` reads (:func:`sir_pyg.explain.records.scan_jsonl` decides
for both): a record that would break that is refused before it is written, and any other
bad line (bytes that are not UTF-8, invalid JSON, a bad value, a repeated episode) stops a
resume naming the file and line, unless ``drop_invalid_lines=True`` moves such lines to
``<file>.rejected`` (:func:`rejected_path`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sir_pyg.constants import (
    REC_DISTRACTOR_NAMES,
    REC_DISTRACTORS,
    REC_EPISODE_ID,
    REC_FAILURE,
    REC_FAMILY,
    REC_INSTRUCTION,
    REC_MODEL,
    REC_PLANS,
    REC_RELEVANT,
    REC_SEED,
    REC_STEPS,
    REC_SUCCESS,
    REC_TASK,
    REC_TRAIN_SEED,
    REC_WALL_TIME,
)

if TYPE_CHECKING:
    from sir_pyg.explain.records import EpisodeKey, JsonlScan

__all__ = [
    "RECORD_KEYS",
    "JsonlWriter",
    "RolloutResults",
    "read_for_append",
    "read_jsonl",
    "rejected_path",
    "write_jsonl",
]

#: The keys of one JSONL record, in file order.
RECORD_KEYS: tuple[str, ...] = (
    REC_EPISODE_ID,
    REC_MODEL,
    REC_TRAIN_SEED,
    REC_TASK,
    REC_FAMILY,
    REC_INSTRUCTION,
    REC_SEED,
    REC_DISTRACTORS,
    REC_DISTRACTOR_NAMES,
    REC_RELEVANT,
    REC_SUCCESS,
    REC_STEPS,
    REC_WALL_TIME,
    REC_FAILURE,
    REC_PLANS,
)


# The record schema and the one definition of a valid file live in sir_pyg.explain.records
# (sir-explain reads these files). It is imported where used, not at module level: spawned
# workers import this module, and the sir_pyg.explain package pulls in matplotlib.


def rejected_path(path: str | os.PathLike[str]) -> Path:
    """Where ``drop_invalid_lines`` moves a results file's invalid lines: ``<file>.rejected``."""
    p = Path(path)
    return p.with_name(p.name + ".rejected")


def _scan(path: Path) -> JsonlScan:
    from sir_pyg.explain.records import scan_jsonl

    return scan_jsonl(path)


def _scan_keys(scan: JsonlScan) -> set[EpisodeKey]:
    from sir_pyg.explain.records import episode_key

    return {episode_key(ln.record) for ln in scan.valid if ln.record is not None}


def read_jsonl(path: str | os.PathLike[str]) -> tuple[list[dict[str, Any]], int]:
    """The records of a results file and the byte length of its valid part.

    Valid means what ``sir-explain`` accepts (:func:`sir_pyg.explain.records.scan_jsonl`).
    An unterminated last line that is not valid JSON (a run killed mid-write) is dropped
    with a :class:`UserWarning` and not counted in the valid part.

    Raises:
        sir_pyg.explain.records.RecordError: (a ``ValueError``) the file cannot be read, or
            a bad line other than an interrupted last one: bytes that are not UTF-8 (with
            their byte offset), invalid JSON, a missing or ill-typed key, an episode that
            occurs twice (both lines named); the message names the file and line.
    """
    scan = _scan(Path(path))
    scan.raise_invalid()
    scan.warn_interrupted(stacklevel=2)
    return [dict(ln.obj) for ln in scan.valid if ln.obj is not None], scan.valid_end


def _drop_invalid(scan: JsonlScan) -> int:
    """Append the invalid lines to ``<file>.rejected``, then rewrite the file without them.

    The side file is fsynced before the results file is replaced, so a kill in between
    leaves the lines in both places (a later drop appends them again), never in neither.
    The new file is written next to the old one and moved over it with ``os.replace``, so
    the results file is always either the old or the new one, never a half-written one.
    Returns the new file's size.
    """
    path = scan.path
    bad = scan.invalid
    side = rejected_path(path)
    with open(side, "ab") as f:
        for ln in bad:
            f.write(ln.raw + b"\n")
        f.flush()
        os.fsync(f.fileno())
    keep = b"".join(ln.raw + b"\n" for ln in scan.valid)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(keep)
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(OSError):
            shutil.copymode(path, tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable (POSIX)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    numbers = ", ".join(str(ln.number) for ln in bad)
    warnings.warn(
        f"{path}: moved {len(bad)} invalid line(s) (line {numbers}) to {side}; episodes "
        f"left without a valid line run again. First: {bad[0].error}",
        stacklevel=4,
    )
    return len(keep)


def read_for_append(
    path: Path, drop_invalid_lines: bool, caller: str
) -> tuple[list[dict[str, Any]], int, set[EpisodeKey]]:
    """A results file about to be appended to: its records, the byte length to keep and
    its episode keys; invalid lines raise, or with ``drop_invalid_lines`` are moved out.

    Args:
        path: the existing results file.
        drop_invalid_lines: move invalid lines to :func:`rejected_path` instead of raising.
        caller: the function the error message tells to pass ``drop_invalid_lines=True``.

    Raises:
        sir_pyg.explain.records.RecordError: an invalid line (without
            ``drop_invalid_lines``).
    """
    scan = _scan(path)
    scan.warn_interrupted(stacklevel=3)
    valid_end = scan.valid_end
    if scan.invalid:
        if not drop_invalid_lines:
            scan.raise_invalid(
                f"; {caller}(..., drop_invalid_lines=True) moves the invalid lines to "
                f"{rejected_path(path)} and runs their episodes again"
            )
        valid_end = _drop_invalid(scan)
    records = [dict(ln.obj) for ln in scan.valid if ln.obj is not None]
    return records, valid_end, _scan_keys(scan)


class JsonlWriter:
    """Appends records as flushed, fsynced lines; cuts a truncated tail off first.

    Every line is checked with the readers' validation before it is written, and an
    episode already in the file (``keys``) is refused: the file stays one that
    :func:`read_jsonl` and ``sir-explain`` accept.

    Args:
        path: the JSONL file (created with its folder if missing).
        valid_end: byte length of the file's valid part (:func:`read_for_append`); a
            longer file is cut to it.
        keys: episode keys already in the file. (default: ``None``, none)
    """

    def __init__(self, path: Path, valid_end: int, keys: set[EpisodeKey] | None = None) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() and path.stat().st_size > valid_end:
            os.truncate(path, valid_end)
        self.path = path
        self.keys: set[EpisodeKey] = set() if keys is None else set(keys)
        self._f = open(path, "ab")  # noqa: SIM115 - closed in close()
        if valid_end > 0:
            with open(path, "rb") as f:
                f.seek(valid_end - 1)
                if f.read(1) != b"\n":
                    self._f.write(b"\n")

    def encode(self, record: Any) -> tuple[bytes, EpisodeKey]:
        """The record's line and episode key.

        Raises:
            RecordError: a record the readers would refuse (a missing key, an ill-typed or
                non-finite value), named by its episode id.
        """
        from sir_pyg.explain.records import RecordError, episode_key, parse_record

        ep = record.get(REC_EPISODE_ID) if isinstance(record, dict) else None
        where = f"{self.path}: record of episode {ep!r} (not written)"
        if not isinstance(record, dict):
            raise RecordError(f"{where}: expected a dict, got {type(record).__name__}")
        missing = [k for k in RECORD_KEYS if k not in record]
        if missing:
            raise RecordError(f"{where}: rollout record lacks key(s) {missing}")
        try:
            line = json.dumps({k: record[k] for k in RECORD_KEYS})
        except (TypeError, ValueError) as err:
            raise RecordError(f"{where}: not JSON-serializable: {err}") from err
        # Parsed back from its JSON text: what a reader will see (NaN, for one, survives
        # json.dumps but no reader accepts it).
        return line.encode() + b"\n", episode_key(parse_record(json.loads(line), where=where))

    def write(self, record: dict[str, Any]) -> None:
        """Append ``record`` (see :meth:`encode` and :meth:`write_line` for what raises)."""
        line, key = self.encode(record)
        self.write_line(line, key)

    def write_line(self, line: bytes, key: EpisodeKey) -> None:
        """Append an encoded line, flushed and fsynced.

        Raises:
            RecordError: episode ``key`` is already in the file.
        """
        if key in self.keys:
            from sir_pyg.explain.records import RecordError

            raise RecordError(
                f"{self.path}: episode {key[2]!r} of model {key[0]!r} (train seed {key[1]}) "
                "is already in the file (not written again)"
            )
        self._f.write(line)
        self._f.flush()
        os.fsync(self._f.fileno())
        self.keys.add(key)

    def close(self) -> None:
        """Close the file."""
        self._f.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, episodes={len(self.keys)})"


def write_jsonl(
    path: str | os.PathLike[str],
    records: Iterable[dict[str, Any]],
    drop_invalid_lines: bool = False,
) -> list[dict[str, Any]]:
    """Append ``records`` to a results file, skipping episodes already in it.

    Used by the Lightning callback (rank 0 writes what all ranks ran). An episode is its
    (model, training seed, episode id), as for the readers.

    Args:
        path: the JSONL file (created if missing).
        records: the records to append.
        drop_invalid_lines: move invalid lines of the existing file to
            ``<file>.rejected`` instead of raising (see :func:`sir_pyg.eval.runner.run`).
            (default: ``False``)

    Returns:
        The records written.

    Raises:
        sir_pyg.explain.records.RecordError: an invalid existing line (see
            :func:`read_jsonl`; without ``drop_invalid_lines``), or a record the readers
            would refuse (nothing after it is written).
    """
    p = Path(path)
    existing_keys: set[EpisodeKey] = set()
    valid_end = 0
    if p.exists():
        _, valid_end, existing_keys = read_for_append(p, drop_invalid_lines, "write_jsonl")
    writer = JsonlWriter(p, valid_end, existing_keys)
    written = []
    try:
        for rec in records:
            line, key = writer.encode(rec)
            if key not in writer.keys:
                writer.write_line(line, key)
                written.append(rec)
    finally:
        writer.close()
    return written


@dataclass
class RolloutResults:
    """Episode records of one or more runs (dicts with the keys :data:`RECORD_KEYS`).

    Attributes:
        records: one dict per episode.
        path: the JSONL file they came from / were written to, if any.
    """

    records: list[dict[str, Any]] = field(default_factory=list)
    path: Path | None = None

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RolloutResults:
        """Read a results JSONL (see :func:`read_jsonl` for what is tolerated).

        Raises:
            FileNotFoundError: no such file.
            sir_pyg.explain.records.RecordError: (a ``ValueError``) an invalid line other
                than an interrupted last one (see :func:`read_jsonl`).
        """
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"no rollout results file {p}")
        return cls(read_jsonl(p)[0], p)

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self.records)

    def select(
        self,
        task: str | None = None,
        distractors: int | None = None,
        model: str | None = None,
        train_seed: int | None = None,
    ) -> RolloutResults:
        """The records matching every given field."""
        want = {
            REC_TASK: task,
            REC_DISTRACTORS: distractors,
            REC_MODEL: model,
            REC_TRAIN_SEED: train_seed,
        }
        keep = [r for r in self.records if all(v is None or r[k] == v for k, v in want.items())]
        return RolloutResults(keep, self.path)

    def success_rate(self, task: str | None = None, distractors: int | None = None) -> float:
        """Fraction of successful episodes (NaN when none match)."""
        recs = self.select(task=task, distractors=distractors).records
        if not recs:
            return math.nan
        return sum(bool(r[REC_SUCCESS]) for r in recs) / len(recs)

    @property
    def tasks(self) -> list[str]:
        """Task ids in order of first appearance."""
        return list(dict.fromkeys(r[REC_TASK] for r in self.records))

    def per_task(self, distractors: int | None = None) -> dict[str, float]:
        """Success rate per task."""
        return {t: self.success_rate(t, distractors) for t in self.tasks}

    def failures(self) -> dict[str, int]:
        """How many episodes ended with each failure kind (the reason's prefix)."""
        out: dict[str, int] = {}
        for r in self.records:
            if r[REC_FAILURE]:
                kind = str(r[REC_FAILURE]).split(":", 1)[0]
                out[kind] = out.get(kind, 0) + 1
        return out

    def by_id(self) -> dict[str, dict[str, Any]]:
        """Records by episode id."""
        return {r[REC_EPISODE_ID]: r for r in self.records}

    def __repr__(self) -> str:
        rate = self.success_rate()
        return (
            f"{type(self).__name__}(episodes={len(self)}, tasks={len(self.tasks)}, "
            f"success={rate:.3f}, path={str(self.path) if self.path else None})"
        )
