"""The runner's results files and sir-explain agree on what a valid file is.

No simulator: the in-process episode loop (``iter_local_records``) is replaced by a
stand-in that returns each job's record (the runner's own ``base_record``) and notes which
episodes ran, so resuming, refusing and dropping lines are checked without running any
episode. ``test_runner.py`` re-runs real episodes.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from sir_pyg.constants import REC_EPISODE_ID, REC_PLANS, REC_STEPS
from sir_pyg.eval import episode, runner
from sir_pyg.eval import results as results_io
from sir_pyg.eval.runner import read_jsonl, rejected_path, run, write_jsonl
from sir_pyg.explain import RecordError, load_records
from sir_pyg.explain.cli import main as explain_main

TASK = "lift_red_cube"
KW: dict[str, Any] = {"model": "sir", "train_seed": 7, "progress": False}


@pytest.fixture
def ran(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Episode ids the runner ran, in order (records made without a simulator)."""
    ids: list[str] = []

    def fake_local(
        jobs: list[episode.EpisodeJob], factory: Any, cfg: Any
    ) -> Iterator[dict[str, Any]]:
        for job in jobs:
            rec = episode.base_record(cfg, job)
            rec[REC_STEPS] = 10
            rec[REC_PLANS] = [
                {
                    "step": 0,
                    "views": {
                        "left": {
                            "names": ["robot", "red_cube"],
                            "kept": [True, False],
                            "score": [0.9, 0.1],
                            "weight": [0.9, 0.0],
                        }
                    },
                }
            ]
            ids.append(rec[REC_EPISODE_ID])
            yield rec

    monkeypatch.setattr(runner, "iter_local_records", fake_local)
    return ids


def _ids(path: Path) -> list[str]:
    return [json.loads(x)[REC_EPISODE_ID] for x in path.read_text().splitlines() if x.strip()]


def _eid(seed: int) -> str:
    return runner.episode_id("sir", 7, TASK, seed, 0)


@pytest.fixture
def results(tmp_path: Path, ran: list[str]) -> Path:
    """A finished 4-episode results file (seeds 0..3)."""
    out = tmp_path / "results.jsonl"
    run(object, [TASK], 4, out=out, **KW)
    assert ran == [_eid(s) for s in range(4)]
    ran.clear()
    return out


def _explain_stderr(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    capsys.readouterr()
    code = explain_main(list(argv))
    return code, capsys.readouterr().err


# --- one definition of a valid file --------------------------------------------------------


def test_runner_output_is_what_sir_explain_reads(results: Path) -> None:
    assert [r.episode_id for r in load_records(results)] == _ids(results)
    assert [r[REC_EPISODE_ID] for r in read_jsonl(results)[0]] == _ids(results)


def test_non_utf8_bytes_named_with_line_and_byte_offset(
    results: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    lines = results.read_bytes().split(b"\n")
    cut = lines[1].index(b'"lift')
    lines[1] = lines[1][:cut] + b"\xff\xfe" + lines[1][cut:]
    results.write_bytes(b"\n".join(lines))
    offset = len(lines[0]) + 1 + cut
    msg = f"{results}:2: not valid UTF-8: byte 0xff at byte offset {offset} of the file"
    with pytest.raises(RecordError, match=re.escape(msg)):
        read_jsonl(results)
    with pytest.raises(RecordError, match=re.escape(msg)):
        load_records(results)
    code, err = _explain_stderr(capsys, str(results), "--out", str(tmp_path / "rep"))
    assert code == 2
    assert err.startswith(f"sir-explain: error: {msg}") and err.count("\n") == 1
    assert "Traceback" not in err and not (tmp_path / "rep").exists()


def test_interrupted_last_line_with_a_cut_character_is_skipped(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_bytes(b'{"episode_id": "caf\xc3')  # killed in the middle of a 2-byte character
    with pytest.warns(UserWarning, match=r"r\.jsonl:1: skipping an unterminated last line"):
        assert read_jsonl(path) == ([], 0)
    with pytest.warns(UserWarning, match=r"r\.jsonl:1: skipping an unterminated last line"):
        assert load_records(path) == []
    # the same bytes followed by a newline are no interrupted write: an error in both
    path.write_bytes(b'{"episode_id": "caf\xc3\n')
    with pytest.raises(
        RecordError, match=r"r\.jsonl:1: not valid UTF-8: byte 0xc3 at byte offset 19"
    ):
        read_jsonl(path)
    with pytest.raises(RecordError, match=r"r\.jsonl:1: not valid UTF-8"):
        load_records(path)


def test_duplicate_episode_refused_alike_by_runner_and_sir_explain(
    results: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path, ran: list[str]
) -> None:
    lines = results.read_text().splitlines()
    results.write_text("\n".join([lines[0], lines[1], lines[2], lines[1], lines[3]]) + "\n")
    msg = (
        f"{results}:4: key 'episode_id': episode {_eid(1)!r} of model 'sir' (train seed 7) "
        f"already read at {results}:2"
    )
    with pytest.raises(RecordError) as info:
        read_jsonl(results)
    assert str(info.value) == msg
    with pytest.raises(RecordError) as info:
        load_records(results)
    assert str(info.value) == msg
    code, err = _explain_stderr(capsys, str(results), "--out", str(tmp_path / "rep"))
    assert (code, err) == (2, f"sir-explain: error: {msg}\n")
    before = results.read_bytes()
    with pytest.raises(RecordError) as info:
        run(object, [TASK], 4, out=results, **KW)
    assert str(info.value).startswith(msg + "; run(..., drop_invalid_lines=True) moves")
    assert results.read_bytes() == before and ran == []
    # dropped: the repeat goes, the first copy stays, so nothing runs again
    with pytest.warns(UserWarning, match=r"moved 1 invalid line\(s\) \(line 4\)"):
        again = run(object, [TASK], 4, out=results, drop_invalid_lines=True, **KW)
    assert ran == [] and _ids(results) == [_eid(s) for s in range(4)]
    assert [r[REC_EPISODE_ID] for r in again] == _ids(results)
    assert rejected_path(results).read_text() == lines[1] + "\n"


def test_runner_never_writes_a_duplicate(results: Path, ran: list[str]) -> None:
    before = results.read_bytes()
    run(object, [TASK], 4, out=results, **KW)
    assert ran == [] and results.read_bytes() == before
    recs = read_jsonl(results)[0]
    assert write_jsonl(results, recs) == [] and results.read_bytes() == before
    writer = results_io.JsonlWriter(
        results, len(before), results_io.read_for_append(results, False, "t")[2]
    )
    try:
        with pytest.raises(RecordError, match="is already in the file"):
            writer.write(recs[0])
    finally:
        writer.close()
    assert results.read_bytes() == before


def test_a_record_the_readers_refuse_is_not_written(results: Path) -> None:
    before = results.read_bytes()
    rec = read_jsonl(results)[0][0]
    rec[REC_EPISODE_ID] = "new"
    rec[REC_PLANS][0]["views"]["left"]["score"][0] = float("nan")
    with pytest.raises(
        RecordError,
        match=r"record of episode 'new' \(not written\): key "
        r"'plans\[0\]\.views\.left\.score\[0\]': expected a finite number",
    ):
        write_jsonl(results, [rec])
    assert results.read_bytes() == before
    with pytest.raises(RecordError, match=r"lacks key\(s\) \['steps'\]"):
        write_jsonl(results, [{k: v for k, v in rec.items() if k != REC_STEPS}])


# --- a garbage line in the middle -----------------------------------------------------------


def _corrupt(results: Path) -> list[str]:
    """Line 2 garbage, line 3 a record with a bad value; returns the original lines."""
    lines = results.read_text().splitlines()
    bad = json.loads(lines[2])
    bad[REC_STEPS] = "ten"
    results.write_text("\n".join([lines[0], "{garbage", json.dumps(bad), lines[3]]) + "\n")
    return lines


def test_garbage_line_stops_a_resume_naming_file_line_and_flag(
    results: Path, ran: list[str]
) -> None:
    _corrupt(results)
    before = results.read_bytes()
    hint = (
        f"; run(..., drop_invalid_lines=True) moves the invalid lines to "
        f"{rejected_path(results)} and runs their episodes again"
    )
    msg = f"{results}:2: invalid JSON: Expecting property name enclosed in double quotes"
    with pytest.raises(RecordError) as info:
        run(object, [TASK], 4, out=results, **KW)
    text = str(info.value)
    assert text.startswith(msg) and "(and 1 more invalid line)" in text and text.endswith(hint)
    assert isinstance(info.value, ValueError)
    assert results.read_bytes() == before and ran == []
    assert not rejected_path(results).exists()


def test_drop_invalid_lines_moves_them_aside_and_reruns_their_episodes(
    results: Path, ran: list[str]
) -> None:
    lines = _corrupt(results)
    with pytest.warns(UserWarning, match=r"moved 2 invalid line\(s\) \(line 2, 3\) to "):
        out = run(object, [TASK], 4, out=results, drop_invalid_lines=True, **KW)
    # seed 1's line was garbage, seed 2's had a bad value: exactly those run again
    assert ran == [_eid(1), _eid(2)]
    assert [r[REC_EPISODE_ID] for r in out] == [_eid(s) for s in range(4)]
    assert sorted(_ids(results)) == sorted(_eid(s) for s in range(4))
    assert results.read_text().splitlines()[:2] == [lines[0], lines[3]]  # kept, in order
    rejected = rejected_path(results).read_text().splitlines()
    assert rejected[0] == "{garbage" and json.loads(rejected[1])[REC_STEPS] == "ten"
    assert [r.episode_id for r in load_records(results)] == _ids(results)
    assert [p.name for p in results.parent.iterdir() if p.name.endswith(".tmp")] == []
    # the next resume has nothing to do and rejects nothing more
    run(object, [TASK], 4, out=results, drop_invalid_lines=True, **KW)
    assert ran == [_eid(1), _eid(2)] and len(rejected_path(results).read_text().splitlines()) == 2


def test_drop_rewrites_atomically(
    results: Path, ran: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A failure before the rename leaves the results file as it was (the side file
    already holds the lines: they are in both places, never in neither)."""
    _corrupt(results)
    before = results.read_bytes()
    real_replace = results_io.os.replace

    def failing_replace(src: Any, dst: Any) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(results_io.os, "replace", failing_replace)
    with pytest.raises(OSError, match="No space left"):
        run(object, [TASK], 4, out=results, drop_invalid_lines=True, **KW)
    assert results.read_bytes() == before and ran == []
    assert sorted(p.name for p in results.parent.iterdir()) == [
        "results.jsonl",
        "results.jsonl.rejected",
    ]
    monkeypatch.setattr(results_io.os, "replace", real_replace)
    with pytest.warns(UserWarning, match="moved 2 invalid line"):
        run(object, [TASK], 4, out=results, drop_invalid_lines=True, **KW)
    assert ran == [_eid(1), _eid(2)]


def test_write_jsonl_drop_invalid_lines(results: Path) -> None:
    lines = _corrupt(results)
    recs = [json.loads(x) for x in lines]
    with pytest.raises(RecordError, match=r"write_jsonl\(\.\.\., drop_invalid_lines=True\)"):
        write_jsonl(results, recs)
    with pytest.warns(UserWarning, match="moved 2 invalid line"):
        written = write_jsonl(results, recs, drop_invalid_lines=True)
    assert [r[REC_EPISODE_ID] for r in written] == [_eid(1), _eid(2)]
    assert sorted(_ids(results)) == sorted(_eid(s) for s in range(4))


def test_truncated_tail_still_dropped_with_a_warning(results: Path, ran: list[str]) -> None:
    data = results.read_bytes()
    results.write_bytes(data[: len(data) - 40])  # the last record cut mid-write
    with pytest.warns(UserWarning, match=r"results\.jsonl:4: skipping an unterminated last line"):
        run(object, [TASK], 4, out=results, **KW)
    assert ran == [_eid(3)] and _ids(results) == [_eid(s) for s in range(4)]


def test_runner_module_does_not_import_the_report_stack() -> None:
    """Spawned workers import the runner: the shared validation is imported where used,
    so a worker does not pay for sir_pyg.explain's matplotlib."""
    code = "import sys, sir_pyg.eval.runner; print('matplotlib' in sys.modules)"
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert proc.stdout.strip() == "False"
