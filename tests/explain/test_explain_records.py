"""Loader and validation of episode records: round trips and errors naming file, line, key."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from explain_factory import episode_a, episode_b, image_episode, record_dict, view, write_jsonl

from sir_pyg.explain import (
    RecordError,
    as_records,
    iter_scene_graphs,
    load_records,
    parse_record,
)
from sir_pyg.explain.records import scan_jsonl


def test_round_trip_through_jsonl(tmp_path: Path) -> None:
    recs = [episode_a(), episode_b(), image_episode()]
    path = write_jsonl(tmp_path / "r.jsonl", [r.to_json_dict() for r in recs])
    loaded = load_records(path)
    assert loaded == recs
    assert [r.source for r in loaded] == [f"{path}:1", f"{path}:2", f"{path}:3"]
    assert loaded[2].has_graphs is False and loaded[0].has_graphs is True
    assert loaded[0].instructed == frozenset({"cube"})


def test_frame_resolved_against_jsonl_directory(tmp_path: Path) -> None:
    d = record_dict()
    d["plans"][0]["frame"] = "frames/ep0_000.png"
    (tmp_path / "run").mkdir()
    path = write_jsonl(tmp_path / "run" / "r.jsonl", [d])
    rec = load_records(path)[0]
    assert rec.plans[0].frame == "frames/ep0_000.png"
    assert rec.plans[0].frame_path == tmp_path / "run" / "frames" / "ep0_000.png"
    assert rec.plans[1].frame_path is None


def test_scene_graph_iteration_counts_each_view_at_each_step() -> None:
    rec = episode_b()
    got = [(step, v, g.names) for step, v, g in iter_scene_graphs(rec)]
    assert got == [
        (0, "left", ("robot", "cube")),
        (0, "right", ("robot", "cube", "mug")),
        (10, "left", ("robot", "cube")),
        (10, "right", ("robot", "mug")),
    ]
    assert [v for _, v, _ in iter_scene_graphs(rec, view="right")] == ["right", "right"]


def _bad(key_path: list, value: object) -> dict:
    d = record_dict()
    target = d
    for k in key_path[:-1]:
        target = target[k]
    if value is KeyError:
        del target[key_path[-1]]
    else:
        target[key_path[-1]] = value
    return d


@pytest.mark.parametrize(
    ("key_path", "value", "key", "fragment"),
    [
        (["success"], KeyError, "success", "missing"),
        (["seed"], "3", "seed", "expected an integer, got str"),
        (["train_seed"], True, "train_seed", "expected an integer, got bool"),
        (["distractors"], -1, "distractors", ">= 0"),
        (["wall_time_s"], float("nan"), "wall_time_s", "finite"),
        (["relevant"], ["robot", 3], "relevant[1]", "expected a string"),
        (["plans"], {}, "plans", "expected a list"),
        (["plans", 1, "step"], KeyError, "plans[1].step", "missing"),
        (["plans", 0, "views", "fusion", "kept"], [True], "plans[0].views.fusion.kept", "2 values"),
        (
            ["plans", 0, "views", "fusion", "kept"],
            [True, 1],
            "plans[0].views.fusion.kept[1]",
            "bool",
        ),
        (
            ["plans", 0, "views", "fusion", "weight"],
            KeyError,
            "plans[0].views.fusion.weight",
            "missing",
        ),
        (
            ["plans", 0, "views", "fusion", "names"],
            ["robot", "robot"],
            "plans[0].views.fusion.names",
            "duplicate",
        ),
        (["plans", 1, "frame"], 7, "plans[1].frame", "expected a string"),
    ],
)
def test_bad_value_names_file_line_and_key(
    tmp_path: Path, key_path: list, value: object, key: str, fragment: str
) -> None:
    path = write_jsonl(tmp_path / "bad.jsonl", [record_dict(), _bad(key_path, value)])
    with pytest.raises(RecordError) as info:
        load_records(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}:2: key {key!r}: "), msg
    assert fragment in msg


def test_invalid_json_in_the_middle_raises_with_line(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps(record_dict()) + "\n{not json\n" + json.dumps(record_dict()) + "\n")
    with pytest.raises(RecordError, match=rf"^{re.escape(str(path))}:2: invalid JSON"):
        load_records(path)


def test_not_an_object_raises(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text("[1, 2]\n")
    with pytest.raises(
        RecordError, match=rf"^{re.escape(str(path))}:1: expected a JSON object, got list"
    ):
        load_records(path)


def test_interrupted_last_line_is_skipped_with_warning(tmp_path: Path) -> None:
    good = json.dumps(record_dict())
    path = tmp_path / "r.jsonl"
    path.write_text(good + "\n\n" + good[: len(good) // 2])  # killed mid-write, no newline
    with pytest.warns(
        UserWarning, match=rf"{re.escape(str(path))}:3: skipping an unterminated last line"
    ):
        recs = load_records(path)
    assert len(recs) == 1
    # the same bad line terminated by a newline is an error, not an interrupted write
    path.write_text(good + "\n" + good[: len(good) // 2] + "\n")
    with pytest.raises(RecordError, match=rf"{re.escape(str(path))}:2: invalid JSON"):
        load_records(path)


def test_duplicate_episode_names_both_lines(tmp_path: Path) -> None:
    a = write_jsonl(tmp_path / "a.jsonl", [record_dict()])
    b = write_jsonl(tmp_path / "b.jsonl", [record_dict(episode_id="other"), record_dict()])
    with pytest.raises(
        RecordError,
        match=rf"^{re.escape(str(b))}:2: key 'episode_id'.*already read at {re.escape(str(a))}:1",
    ):
        load_records([a, b])
    # the same episode id under another training seed is another episode
    c = write_jsonl(tmp_path / "c.jsonl", [record_dict(train_seed=1)])
    assert len(load_records([a, c])) == 2


def test_duplicate_within_one_file_names_both_lines(tmp_path: Path) -> None:
    path = write_jsonl(tmp_path / "r.jsonl", [record_dict(), record_dict(), record_dict()])
    with pytest.raises(RecordError) as info:
        load_records(path)
    assert str(info.value) == (
        f"{path}:2: key 'episode_id': episode 'ep0' of model 'sir' (train seed 0) already "
        f"read at {path}:1 (and 1 more invalid line)"
    )


def test_bytes_that_are_not_utf8_name_line_and_byte_offset(tmp_path: Path) -> None:
    first = json.dumps(record_dict()).encode()
    second = json.dumps(record_dict(episode_id="b", instruction="lift it")).encode()
    cut = second.index(b"lift it")
    path = tmp_path / "r.jsonl"
    path.write_bytes(first + b"\n" + second[:cut] + b"\xc0" + second[cut:] + b"\n")
    with pytest.raises(RecordError) as info:
        load_records(path)
    assert str(info.value) == (
        f"{path}:2: not valid UTF-8: byte 0xc0 at byte offset {len(first) + 1 + cut} of the "
        f"file (column {cut + 1} of the line)"
    )
    # valid UTF-8 beyond ASCII is fine
    path.write_text(json.dumps(record_dict(instruction="lève le cube"), ensure_ascii=False) + "\n")
    assert load_records(path)[0].instruction == "lève le cube"


def test_scan_judges_every_line(tmp_path: Path) -> None:
    good = json.dumps(record_dict())
    path = tmp_path / "r.jsonl"
    path.write_text(good + "\n\n{bad\n" + json.dumps(record_dict(steps=-1)) + "\n" + good[:9])
    scan = scan_jsonl(path)
    assert [(ln.number, ln.error is None) for ln in scan.lines] == [
        (1, True),
        (3, False),
        (4, False),
    ]
    assert [ln.start for ln in scan.lines] == [0, len(good) + 2, len(good) + 7]
    assert scan.interrupted is not None and scan.interrupted.number == 5
    assert scan.valid_end == path.stat().st_size - 9
    assert scan.valid[0].record == parse_record(record_dict(), where=f"{path}:1")
    assert (
        scan.error_message() == f"{path}:3: invalid JSON: Expecting property name enclosed "
        "in double quotes (column 2) (and 1 more invalid line)"
    )
    with pytest.raises(RecordError, match=r"\(and 1 more invalid line\); hint$"):
        scan.raise_invalid("; hint")


def test_missing_file_named(tmp_path: Path) -> None:
    with pytest.raises(RecordError, match=r"nope\.jsonl: cannot read"):
        load_records(tmp_path / "nope.jsonl")


def test_as_records_mixes_paths_and_records(tmp_path: Path) -> None:
    path = write_jsonl(tmp_path / "r.jsonl", [record_dict()])
    rec = episode_b()
    got = as_records([rec, path])
    assert [r.episode_id for r in got] == ["B", "ep0"]
    assert [r.episode_id for r in as_records(str(path))] == ["ep0"]
    with pytest.raises(TypeError, match="expected EpisodeRecord or a JSONL path, got int"):
        as_records([3])  # type: ignore[list-item]


def test_view_helpers() -> None:
    g = (
        parse_record(
            record_dict(
                plans=[
                    {
                        "step": 0,
                        "views": {"v": view(["a", "b", "c", "d"], [True, False, True, False])},
                    }
                ]
            )
        )
        .plans[0]
        .views["v"]
    )
    assert g.kept_names == ("a", "c")
    assert g.kept_fraction == 0.5
