"""Corruption of the demo format: every damage is refused with an error naming the file
(and salvaged where demos survive), never read back as wrong values or a raw crash."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from sir_pyg.data.hdf5 import DemoFileError, DemoReader
from sir_pyg.data.repair import main as repair_main
from sir_pyg.data.repair import repair_demo_file, stored_end_of_file

HARNESS = Path(__file__).resolve().parents[2] / "benchmarks" / "demo_faults.py"
#: Fletcher-32 cannot tell a zero 16-bit word from 0xFFFF: the one fault read as values.
BLIND_SPOT = "zero bytes set to 0xFF: intrinsics (checksum blind spot)"


@pytest.fixture(scope="module")
def faults() -> ModuleType:
    spec = importlib.util.spec_from_file_location("demo_faults", HARNESS)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def rows(faults: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    return {r["fault"]: r for r in faults.run(tmp_path_factory.mktemp("faults"))}


def test_no_fault_gives_wrong_values_or_a_crash(rows: dict[str, dict]) -> None:
    assert set(rows) >= {"truncated by 1 byte", "NaN in actions", "not an HDF5 file"}
    bad = {k: r for k, r in rows.items() if r["outcome"] in ("wrong", "crash") and k != BLIND_SPOT}
    assert not bad
    assert rows[BLIND_SPOT]["outcome"] == "wrong"  # documented in docs/reliability.md
    for r in rows.values():
        if r["outcome"] == "refused":
            assert r["detail"].startswith("F"), r  # the message starts with the file's path


def test_salvage_keeps_every_intact_demo(rows: dict[str, dict]) -> None:
    assert rows["truncated by 1 byte"]["repair"] == "salvaged 3/3"
    for fault in ("flipped bytes: actions chunk", "deleted dataset: <cam>_image", "NaN in actions"):
        assert rows[fault]["repair"] == "salvaged 2/3", fault
    assert rows["empty file"]["repair"].startswith("nothing salvaged")


def test_stored_end_of_file_is_the_written_size(faults: ModuleType, tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    faults.write_reference(path)
    assert stored_end_of_file(path) == path.stat().st_size
    (tmp_path / "text").write_text("no superblock here")
    assert stored_end_of_file(tmp_path / "text") is None


def test_repair_command(
    faults: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ref_path = tmp_path / "demos.hdf5"
    ref = faults.write_reference(ref_path)
    damaged = tmp_path / "damaged.hdf5"
    shutil.copyfile(ref_path, damaged)
    faults.FAULTS["NaN in actions"](damaged)
    before = damaged.read_bytes()
    out = tmp_path / "salvaged.hdf5"
    assert repair_main([str(damaged), str(out)]) == 1
    printed = capsys.readouterr().out
    assert "kept 2 demo(s), lost 1" in printed and "lost demo_1:" in printed
    assert "'actions' has 1 non-finite value(s)" in printed
    assert damaged.read_bytes() == before  # the source is never modified
    with DemoReader(out) as reader:
        assert reader.demo_keys == ("demo_0", "demo_2")  # keys (and episode slots) kept
        for key in reader.demo_keys:
            np.testing.assert_array_equal(reader.actions(key), ref[key]["actions"])
    # the new file must not exist; nothing at all salvageable exits 2
    assert repair_main([str(damaged), str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    empty = tmp_path / "empty.hdf5"
    empty.write_bytes(b"")
    assert repair_main([str(empty), str(tmp_path / "x.hdf5")]) == 2
    assert not (tmp_path / "x.hdf5").exists()
    with pytest.raises(FileNotFoundError, match="no such demo file"):
        repair_demo_file(tmp_path / "missing.hdf5", tmp_path / "y.hdf5")


def test_reader_names_file_demo_and_key(faults: ModuleType, tmp_path: Path) -> None:
    path = tmp_path / "demos.hdf5"
    faults.write_reference(path)
    faults.FAULTS["flipped bytes: actions chunk"](path)
    with DemoReader(path) as reader:
        with pytest.raises(DemoFileError, match=rf"{path}: demo_1 'actions' cannot be read"):
            reader.actions("demo_1")
        reader.actions("demo_0")  # the other demos stay readable
