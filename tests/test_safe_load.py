"""load_torch_file: weights_only loading that refuses pickled code, naming the file."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import WritesAFile

from sir_pyg.safe_load import UntrustedFileError, load_torch_file


def test_plain_file_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "plain.pt"
    value = {"w": torch.arange(4.0), "hp": {"a": [1, 2], "b": "x", "c": None}}
    torch.save(value, path)
    got = load_torch_file(path)
    assert torch.equal(got["w"], value["w"]) and got["hp"] == value["hp"]


def test_pickled_code_is_refused_and_not_run(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": {}, "hyper_parameters": {"x": WritesAFile(marker)}}, path)
    with pytest.raises(UntrustedFileError) as info:
        load_torch_file(path, what="policy checkpoint")
    msg = str(info.value)
    assert f"policy checkpoint {str(path)!r} holds pickled Python objects" in msg
    assert "trust_checkpoint=True" in msg and "(first: getattr)" in msg
    assert not marker.exists()
    # The explicit opt-in runs it: that is what trusting a file means.
    load_torch_file(path, trust=True)
    assert marker.exists()


def test_missing_truncated_and_directory_are_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"file '.*nothing.pt' does not exist"):
        load_torch_file(tmp_path / "nothing.pt")
    with pytest.raises(IsADirectoryError, match="is a directory"):
        load_torch_file(tmp_path)
    path = tmp_path / "cut.pt"
    torch.save({"w": torch.zeros(1000)}, path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"cache '.*cut.pt' is not a readable torch file"):
        load_torch_file(path, what="cache")
    path.write_bytes(b"")
    with pytest.raises(ValueError, match="not a readable torch file"):
        load_torch_file(path)
