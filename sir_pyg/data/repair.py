"""Salvage the intact demos of a damaged demo file into a new file.

::

    python -m sir_pyg.data.repair damaged.hdf5 salvaged.hdf5

A demo is kept only if every one of its datasets reads back (checksums verified where the
file has them) and passes :class:`~sir_pyg.data.hdf5.DemoReader`'s checks: step counts,
actions, ``ep_meta`` and, for scene-graph demos, every step's observation contract. Kept
demos are copied byte for byte under their own keys; the rest are listed with the reason.
A file cut short (a full disk, an interrupted copy) is first padded with zeros back to the
size its superblock records, so that HDF5 opens it at all; data that lived in the lost
tail then fails its checksum and its demo is dropped. The damaged file is never modified.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import h5py

from sir_pyg import constants as c
from sir_pyg.data.hdf5 import (
    _SUFFIXES,
    ATTR_NUM_SAMPLES,
    ATTR_TOTAL,
    LIBVER,
    DemoFileError,
    DemoReader,
    _first_line,
    _sorted_demo_keys,
)
from sir_pyg.data.observation import ObservationError

__all__ = ["RepairReport", "repair_demo_file", "stored_end_of_file"]

_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_SCENE_GRAPH_SUFFIXES = tuple(suffix for name, suffix in _SUFFIXES.items() if name != "rgb")


def stored_end_of_file(path: str | os.PathLike[str]) -> int | None:
    """The file size an HDF5 file's superblock records (its end-of-file address plus
    base address), or ``None`` when no superblock signature is found.

    The superblock sits at offset 0 or, after a user block, at 512, 1024, 2048, ...
    (HDF5 file format spec, "Superblock"). Versions 0/1 store the end-of-file address
    third after the base address, versions 2/3 third as well, after the base and the
    superblock-extension addresses.
    """
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        base = 0
        while base < size:
            f.seek(base)
            head = f.read(96)
            if head[:8] == _SIGNATURE and len(head) > 16:
                version = head[8]
                if version in (0, 1):
                    width, pos = head[13], 24 if version == 0 else 28
                elif version in (2, 3):
                    width, pos = head[9], 12
                else:
                    return None
                if width not in (2, 4, 8) or len(head) < pos + 3 * width:
                    return None
                base_address = int.from_bytes(head[pos : pos + width], "little")
                eof = int.from_bytes(head[pos + 2 * width : pos + 3 * width], "little")
                return base_address + eof
            base = 512 if base == 0 else base * 2
    return None


@dataclass
class RepairReport:
    """What :func:`repair_demo_file` kept and lost.

    Attributes:
        source: the damaged file.
        out: the new file.
        kept: demo keys copied intact.
        lost: demo key → the reason it was dropped.
        padded_bytes: zeros appended to a working copy of a truncated file (0 when the
            file had its recorded size).
    """

    source: Path
    out: Path
    kept: list[str] = field(default_factory=list)
    lost: dict[str, str] = field(default_factory=dict)
    padded_bytes: int = 0

    def __str__(self) -> str:
        lines = [
            f"{self.source} -> {self.out}: kept {len(self.kept)} demo(s), lost {len(self.lost)}"
        ]
        if self.padded_bytes:
            lines.append(f"  the file was {self.padded_bytes} byte(s) short of its recorded size")
        lines += [f"  lost {key}: {why}" for key, why in self.lost.items()]
        return "\n".join(lines)


def _check_demo(reader: DemoReader, key: str) -> None:
    """Read all of ``key`` and run every check of the reader on it (raises if damaged)."""
    group = reader._group(key)
    datasets: list[str] = []
    group.visit(
        lambda name: datasets.append(name) if isinstance(group[name], h5py.Dataset) else None
    )
    for name in datasets:
        try:
            group[name][()]
        except (OSError, RuntimeError, KeyError) as err:
            raise DemoFileError(f"'{name}' cannot be read: {_first_line(err)}") from err
    reader.episode_meta(key)
    reader.actions(key)
    if c.HDF5_STATES in group:
        reader.states(key)
    # RoboCasa's own demos hold RGB only (re-rendered later); any demo with a depth,
    # segmentation or camera-matrix key is a scene-graph demo and must have all of them.
    obs = group.get(c.HDF5_OBS)
    names = list(obs) if isinstance(obs, h5py.Group) else []
    if any(k.endswith(suffix) for k in names for suffix in _SCENE_GRAPH_SUFFIXES):
        for _ in reader.iter_observations(key):
            pass


def repair_demo_file(source: str | os.PathLike[str], out: str | os.PathLike[str]) -> RepairReport:
    """Copy every intact demo of ``source`` into the new file ``out``.

    Args:
        source: the damaged demo file (read only; never modified).
        out: the new file; must not exist. Written under a temporary name and renamed when
            complete, so a killed repair leaves no half file.

    Returns:
        The :class:`RepairReport` (what was kept, what was lost and why).

    Raises:
        FileNotFoundError: ``source`` does not exist.
        FileExistsError: ``out`` exists (or is ``source``).
        DemoFileError: nothing can be salvaged: no HDF5 superblock, or the file's ``data``
            group cannot be read even at its recorded size.
    """
    src, dst = Path(source), Path(out)
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no such demo file")
    if dst.exists() or dst.resolve() == src.resolve():
        raise FileExistsError(f"{dst}: exists; the salvaged demos go to a new file")
    report = RepairReport(source=src, out=dst)
    work = dst.with_name(f".{dst.name}.source.tmp")
    tmp = dst.with_name(f".{dst.name}.tmp")
    try:
        shutil.copyfile(src, work)
        recorded = stored_end_of_file(work)
        if recorded is None:
            raise DemoFileError(f"{src}: no HDF5 superblock found; nothing can be salvaged")
        short = recorded - os.path.getsize(work)
        if short > 0:
            with open(work, "r+b") as f:
                f.truncate(recorded)  # extends with zeros
            report.padded_bytes = short
        try:
            reader = DemoReader(work)
        except DemoFileError as err:
            raise DemoFileError(
                f"{src}: nothing can be salvaged: {str(err).replace(str(work), 'the file')}"
            ) from err
        with reader, h5py.File(tmp, "w", libver=LIBVER) as new:
            data = new.create_group(c.HDF5_DATA)
            old_data = reader._data
            for name, value in old_data.attrs.items():
                if name != ATTR_TOTAL:
                    data.attrs[name] = value
            total = 0
            for key in _sorted_demo_keys(old_data):
                try:
                    _check_demo(reader, key)
                    old_data.copy(old_data[key], data, name=key)
                except (DemoFileError, ObservationError, OSError, RuntimeError, KeyError) as err:
                    report.lost[key] = str(err).replace(str(work), str(src))
                    if key in data:
                        del data[key]
                    continue
                report.kept.append(key)
                total += int(data[key].attrs.get(ATTR_NUM_SAMPLES, reader.num_steps(key)))
            data.attrs[ATTR_TOTAL] = total
        os.replace(tmp, dst)
    finally:
        for path in (work, tmp):
            path.unlink(missing_ok=True)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sir_pyg.data.repair``: 0 when every demo was kept, 1 when
    some were lost (listed), 2 when nothing could be salvaged."""
    p = argparse.ArgumentParser(
        prog="python -m sir_pyg.data.repair",
        description="Copy the intact demos of a damaged demo file into a new file and list "
        "the demos that were lost, with the reason.",
    )
    p.add_argument("source", type=Path, help="the damaged demo file (not modified)")
    p.add_argument("out", type=Path, help="the new file (must not exist)")
    args = p.parse_args(argv)
    try:
        report = repair_demo_file(args.source, args.out)
    except (OSError, DemoFileError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(report)
    return 0 if not report.lost else 1


if __name__ == "__main__":
    raise SystemExit(main())
