"""sir-explain's expected errors: exit status 2 and one line on stderr, no traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from explain_factory import record_dict, write_jsonl

from sir_pyg.explain.cli import EXIT_ERROR, main


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    capsys.readouterr()
    code = main(list(argv))
    return code, capsys.readouterr().err


def _one_error_line(err: str) -> str:
    assert err.startswith("sir-explain: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    return err[len("sir-explain: error: ") : -1]


def test_non_utf8_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "r.jsonl"
    first = json.dumps(record_dict()).encode()
    path.write_bytes(first + b"\n" + b'{"episode_id": "\xe9t\xe9"}\n')
    code, err = _run(capsys, str(path), "--out", str(tmp_path / "rep"))
    assert code == EXIT_ERROR == 2
    offset = len(first) + 1 + len(b'{"episode_id": "')
    assert _one_error_line(err) == (
        f"{path}:2: not valid UTF-8: byte 0xe9 at byte offset {offset} of the file "
        "(column 17 of the line)"
    )
    assert not (tmp_path / "rep").exists()


def test_out_naming_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_jsonl(tmp_path / "r.jsonl", [record_dict()])
    target = tmp_path / "report.html"
    target.write_text("keep me")
    code, err = _run(capsys, str(path), "--out", str(target))
    assert code == 2
    assert _one_error_line(err) == f"--out {target}: exists and is not a directory"
    assert target.read_text() == "keep me"
    # a file further up the path fails in mkdir: still one line naming the directory
    code, err = _run(capsys, str(path), "--out", str(target / "sub"))
    assert code == 2
    assert _one_error_line(err).startswith(f"cannot write the report to {target / 'sub'}: ")


def test_duplicate_episode_in_one_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_jsonl(
        tmp_path / "r.jsonl", [record_dict(), record_dict(episode_id="x"), record_dict()]
    )
    code, err = _run(capsys, str(path), "--out", str(tmp_path / "rep"))
    assert code == 2
    assert _one_error_line(err) == (
        f"{path}:3: key 'episode_id': episode 'ep0' of model 'sir' (train seed 0) "
        f"already read at {path}:1"
    )


def test_missing_empty_and_directory_inputs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = _run(capsys, str(tmp_path / "nope.jsonl"), "--out", str(tmp_path / "rep"))
    assert code == 2 and "nope.jsonl: cannot read episode records" in _one_error_line(err)
    empty = tmp_path / "empty.jsonl"
    empty.write_text("\n")
    code, err = _run(capsys, str(empty), "--out", str(tmp_path / "rep"))
    assert code == 2 and _one_error_line(err) == f"no episode records in {empty}"
    code, err = _run(capsys, str(tmp_path), "--out", str(tmp_path / "rep"))
    assert code == 2 and "cannot read episode records" in _one_error_line(err)


def test_debug_shows_the_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "r.jsonl"
    path.write_bytes(b"\xff\n")
    code, err = _run(capsys, str(path), "--out", str(tmp_path / "rep"), "--debug")
    assert code == 2
    assert err.startswith("Traceback (most recent call last):")
    assert "UnicodeDecodeError" in err  # the cause is chained
    assert err.splitlines()[-1] == (
        f"sir-explain: error: {path}:1: not valid UTF-8: byte 0xff at byte offset 0 of the "
        "file (column 1 of the line)"
    )


def test_bad_numbers_are_argparse_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_jsonl(tmp_path / "r.jsonl", [record_dict()])
    for flag in ("--decimals", "--max-episodes"):
        with pytest.raises(SystemExit) as info:
            main([str(path), "--out", str(tmp_path / "rep"), flag, "-1"])
        assert info.value.code == 2
        assert f"{flag}: expected an integer >= 0, got -1" in capsys.readouterr().err


def test_console_run_prints_one_line(tmp_path: Path) -> None:
    """As a process (what the sir-explain script runs): one stderr line, status 2."""
    path = tmp_path / "r.jsonl"
    path.write_bytes(json.dumps(record_dict()).encode() + b"\n\x80\x81\n")
    proc = subprocess.run(
        [sys.executable, "-m", "sir_pyg.explain.cli", str(path), "--out", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == f"sir-explain: error: --out {path}: exists and is not a directory\n"
    proc = subprocess.run(
        [sys.executable, "-m", "sir_pyg.explain.cli", str(path), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert proc.stderr.startswith(f"sir-explain: error: {path}:2: not valid UTF-8: byte 0x80")
