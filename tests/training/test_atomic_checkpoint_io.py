"""AtomicCheckpointIO: a checkpoint is replaced whole or not at all."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sir_pyg.training.atomic_checkpoint_io import AtomicCheckpointIO


def test_save_load_round_trip_and_stale_temporaries_removed(tmp_path: Path) -> None:
    io = AtomicCheckpointIO()
    path = tmp_path / "ckpt" / "last.ckpt"
    path.parent.mkdir()
    stale = path.parent / ".epoch003.ckpt.tmp999999999"  # a writer killed mid-save (no such pid)
    stale.write_bytes(b"partial")
    io.save_checkpoint({"epoch": 3, "w": torch.arange(5.0)}, path)
    got = io.load_checkpoint(path, weights_only=True)
    assert got["epoch"] == 3 and torch.equal(got["w"], torch.arange(5.0))
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.ckpt"]
    assert repr(io) == "AtomicCheckpointIO()"


def test_failed_save_keeps_the_previous_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    io = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"epoch": 1}, path)

    def dies_half_way(obj: object, f: object) -> None:
        f.write(b"PK\x03\x04 half a zip")  # type: ignore[attr-defined]
        raise OSError("No space left on device")

    monkeypatch.setattr(torch, "save", dies_half_way)
    with pytest.raises(OSError, match="No space left"):
        io.save_checkpoint({"epoch": 2}, path)
    monkeypatch.undo()
    assert io.load_checkpoint(path, weights_only=True)["epoch"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]


def test_the_cli_trainer_uses_it(tmp_path: Path) -> None:
    from sir_pyg.cli import main

    sir = str(Path(__file__).resolve().parents[2] / "conf" / "sir.yaml")
    cli = main(["-c", sir, "--trainer.default_root_dir", str(tmp_path)], run=False)
    assert isinstance(cli.trainer.strategy.checkpoint_io, AtomicCheckpointIO)
