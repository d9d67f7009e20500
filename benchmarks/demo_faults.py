"""Fault table of the demo-file format: damage a small demo file in each way below, read it
back through :class:`~sir_pyg.data.hdf5.DemoReader`, and classify what a user gets.

    python benchmarks/demo_faults.py [--out benchmarks/results/demo_faults.json]

Outcomes (per fault):

- ``intact``: every demo reads back equal to what was written (the damage hit nothing read);
- ``refused``: the reader raised a :class:`DemoFileError` / :class:`ObservationError` /
  ``FileNotFoundError`` whose message names the file;
- ``wrong``: the reader returned values that differ from what was written, or fewer demos
  or cameras, without an error;
- ``crash``: any other exception, or an error that does not name the file.

After a refusal, ``python -m sir_pyg.data.repair`` (where available) salvages the file:
``salvaged`` counts the demos it kept, each checked equal to what was written (a kept demo
that differs is ``wrong``). The same script runs against an older checkout
(``PYTHONPATH=<checkout>``) for a before/after table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from sir_pyg.data.hdf5 import DemoFileError, DemoReader, DemoWriter
from sir_pyg.data.observation import Observation, ObservationError
from sir_pyg.data.synthetic import synthetic_observation

DEMOS = 3
STEPS = 6
SIZE = 32


def _steps(demo: int) -> list[Observation]:
    return [
        dataclasses.replace(
            synthetic_observation(seed=100 * demo + t, num_objects=2, size=SIZE),
            task="lift_cube",
            proprio=np.full(9, t / STEPS, np.float32),
        )
        for t in range(STEPS)
    ]


def write_reference(path: Path) -> dict[str, dict[str, Any]]:
    """A 3-demo file and what each demo must read back as."""
    ref: dict[str, dict[str, Any]] = {}
    rng = np.random.default_rng(0)
    with DemoWriter(path, env_args={"env_name": "faults"}) as w:
        for d in range(DEMOS):
            steps = _steps(d)
            actions = rng.uniform(-1, 1, (STEPS, 7)).astype(np.float32)
            states = rng.normal(size=(STEPS, 11))
            key = w.append_demo(steps, actions, states, extra_meta={"episode": d})
            ref[key] = {"actions": actions, "states": states, "steps": steps, "episode": d}
    return ref


def _same_obs(a: Observation, b: Observation) -> bool:
    if tuple(a.cameras) != tuple(b.cameras) or a.instruction != b.instruction:
        return False
    if a.task != b.task or set(a.relevant) != set(b.relevant) or a.id_to_name != b.id_to_name:
        return False
    if (a.proprio is None) != (b.proprio is None) or (
        a.proprio is not None and not np.array_equal(a.proprio, np.asarray(b.proprio))
    ):
        return False
    return all(
        np.array_equal(getattr(a.cameras[cam], f), getattr(b.cameras[cam], f))
        for cam in a.cameras
        for f in ("rgb", "depth", "segmentation", "intrinsics", "extrinsics")
    )


def _demo_equal(reader: DemoReader, key: str, want: dict[str, Any]) -> bool:
    if reader.episode_meta(key).raw.get("episode") != want["episode"]:
        return False
    if not np.array_equal(reader.actions(key), want["actions"]):
        return False
    if not np.array_equal(reader.states(key), want["states"]):
        return False
    got = list(reader.iter_observations(key))
    return len(got) == len(want["steps"]) and all(map(_same_obs, got, want["steps"]))


def read_back(path: Path, ref: dict[str, dict[str, Any]]) -> tuple[str, str]:
    """``(outcome, detail)`` of reading every demo of ``path``."""
    try:
        with DemoReader(path) as reader:
            keys = reader.demo_keys
            if reader.env_args != {"env_name": "faults"}:
                return "wrong", f"env_args read back as {reader.env_args}"
            if tuple(keys) != tuple(ref):
                return "wrong", f"demos {list(keys)} instead of {list(ref)}"
            for key in keys:
                if not _demo_equal(reader, key, ref[key]):
                    return "wrong", f"{key} reads back different values"
    except (DemoFileError, ObservationError, FileNotFoundError) as err:
        text = str(err).splitlines()[0] if str(err) else type(err).__name__
        if str(path) not in str(err):
            return "crash", f"{type(err).__name__} without the file: {text[:160]}"
        return "refused", text.replace(str(path), "F")[:200]
    except Exception as err:  # what a user would see as a crash deep inside a library
        return (
            "crash",
            f"{type(err).__name__}: {str(err).splitlines()[0][:160] if str(err) else ''}",
        )
    return "intact", ""


def salvage(path: Path, ref: dict[str, dict[str, Any]]) -> str:
    """How many demos the repair command keeps, checked against the reference."""
    try:
        from sir_pyg.data.repair import repair_demo_file
    except ImportError:
        return "no repair command"
    out = path.with_name(path.stem + ".salvaged.hdf5")
    try:
        report = repair_demo_file(path, out)
    except (DemoFileError, OSError) as err:
        return f"nothing salvaged ({type(err).__name__})"
    with DemoReader(out) as reader:
        for key in reader.demo_keys:
            if key not in ref or not _demo_equal(reader, key, ref[key]):
                return f"wrong: {key} salvaged with other values"
    return f"salvaged {len(report.kept)}/{len(ref)}"


# -- faults ---------------------------------------------------------------------------------


def _flip(path: Path, offset: int, count: int = 4, mask: int = 0x5A) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        data = bytearray(f.read(count))
        f.seek(offset)
        f.write(bytes(b ^ mask for b in data))


def _chunk_offset(path: Path, key: str) -> int:
    with h5py.File(path, "r") as f:
        ds = f[key]
        if ds.chunks is None:
            return int(ds.id.get_offset())
        return int(ds.id.get_chunk_info(0).byte_offset)


def _truncate(fraction: float | None) -> Callable[[Path], None]:
    def apply(path: Path) -> None:
        size = path.stat().st_size
        with open(path, "r+b") as f:
            f.truncate(size - 1 if fraction is None else int(size * fraction))

    return apply


def _flip_chunk(key: str, count: int = 4, mask: int = 0x5A) -> Callable[[Path], None]:
    def apply(path: Path) -> None:
        _flip(path, _chunk_offset(path, key) + 8, count, mask)

    return apply


def _flip_text(text: bytes) -> Callable[[Path], None]:
    def apply(path: Path) -> None:
        at = path.read_bytes().find(text)
        if at < 0:
            raise RuntimeError(f"{text!r} not found in the file")
        _flip(path, at + 2, 1)

    return apply


def _edit(fn: Callable[[h5py.File], None]) -> Callable[[Path], None]:
    def apply(path: Path) -> None:
        with h5py.File(path, "r+") as f:
            fn(f)

    return apply


def _replace(key: str, value: Callable[[np.ndarray], np.ndarray]) -> Callable[[h5py.File], None]:
    def fn(f: h5py.File) -> None:
        old = f[key][()]
        del f[key]
        f.create_dataset(key, data=value(old))

    return fn


def _set_depth(f: h5py.File) -> None:
    ds = f[f"data/demo_1/obs/{CAM}_depth"]
    depth = ds[0]
    depth[3, 3] = 1e23
    ds[0] = depth


def _write_bytes(data: bytes) -> Callable[[Path], None]:
    def apply(path: Path) -> None:
        path.write_bytes(data)

    return apply


CAM = "left"
INSTRUCTION = _steps(0)[0].instruction
FAULTS: dict[str, Callable[[Path], None]] = {
    "truncated by 1 byte": _truncate(None),
    "truncated to 99 %": _truncate(0.99),
    "truncated to 75 %": _truncate(0.75),
    "truncated to 50 %": _truncate(0.50),
    "truncated to 10 %": _truncate(0.10),
    "flipped bytes: actions chunk": _flip_chunk("data/demo_1/actions"),
    "flipped bytes: states chunk": _flip_chunk("data/demo_1/states"),
    "flipped bytes: rgb chunk (compressed)": _flip_chunk(f"data/demo_1/obs/{CAM}_image"),
    "flipped bytes: depth chunk (compressed)": _flip_chunk(f"data/demo_1/obs/{CAM}_depth"),
    "flipped bytes: intrinsics (uncompressed)": _flip_chunk(f"data/demo_1/obs/{CAM}_intrinsics"),
    "flipped bytes: proprio (uncompressed)": _flip_chunk("data/demo_1/obs/robot0_proprio"),
    "one flipped bit: extrinsics (uncompressed)": _flip_chunk(
        f"data/demo_1/obs/{CAM}_extrinsics", 1, 0x01
    ),
    # Fletcher-32 sums 16-bit words modulo 65535, where 0x0000 and 0xFFFF are equal: a
    # zero word overwritten with ones passes the checksum (the one known blind spot).
    "zero bytes set to 0xFF: intrinsics (checksum blind spot)": _flip_chunk(
        f"data/demo_1/obs/{CAM}_intrinsics", 4, 0xFF
    ),
    "flipped byte: instruction text in ep_meta": _flip_text(INSTRUCTION.encode()),
    "flipped byte: a key in ep_meta": _flip_text(b'"episode": 1'),
    "flipped byte: env_args": _flip_text(b"faults"),
    "deleted dataset: <cam>_image": _edit(lambda f: f.__delitem__(f"data/demo_1/obs/{CAM}_image")),
    "deleted dataset: actions": _edit(lambda f: f.__delitem__("data/demo_1/actions")),
    "deleted dataset: <cam>_depth": _edit(lambda f: f.__delitem__(f"data/demo_1/obs/{CAM}_depth")),
    "actions shorter than the demo": _edit(_replace("data/demo_1/actions", lambda a: a[:-2])),
    "depth shorter than the demo": _edit(
        _replace(f"data/demo_1/obs/{CAM}_depth", lambda a: a[:-2])
    ),
    "NaN in actions": _edit(
        _replace(
            "data/demo_1/actions",
            lambda a: np.where(np.arange(a.size).reshape(a.shape) == 3, np.nan, a),
        )
    ),
    "3-D actions": _edit(_replace("data/demo_1/actions", lambda a: a[:, :, None])),
    "string actions": _edit(
        _replace("data/demo_1/actions", lambda a: np.array([[b"x"] * a.shape[1]] * a.shape[0]))
    ),
    "depth of 1e23 m": _edit(_set_depth),
    "empty file": _write_bytes(b""),
    "not an HDF5 file": _write_bytes(b"this is not hdf5\n" * 64),
}


def run(workdir: Path) -> list[dict[str, str]]:
    """Every fault on a fresh copy of the reference file; one row per fault."""
    ref_path = workdir / "reference.hdf5"
    ref = write_reference(ref_path)
    rows = []
    for i, (name, damage) in enumerate(FAULTS.items()):
        path = workdir / f"fault{i:02d}.hdf5"
        shutil.copyfile(ref_path, path)
        damage(path)
        outcome, detail = read_back(path, ref)
        repaired = salvage(path, ref) if outcome == "refused" else ""
        rows.append({"fault": name, "outcome": outcome, "detail": detail, "repair": repaired})
    return rows


def table(rows: list[dict[str, str]]) -> str:
    lines = ["| fault | outcome | repair | detail |", "|---|---|---|---|"]
    for r in rows:
        detail = r["detail"].replace("|", "\\|")
        lines.append(f"| {r['fault']} | {r['outcome']} | {r['repair']} | {detail} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None, help="JSON file for the rows")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="demo_faults_") as tmp:
        rows = run(Path(tmp))
    print(table(rows))
    counts = {
        k: sum(r["outcome"] == k for r in rows) for k in ("intact", "refused", "wrong", "crash")
    }
    print(", ".join(f"{v} {k}" for k, v in counts.items()))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp_out = args.out.with_suffix(".tmp")
        tmp_out.write_text(json.dumps({"rows": rows, "counts": counts}, indent=1) + "\n")
        os.replace(tmp_out, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
