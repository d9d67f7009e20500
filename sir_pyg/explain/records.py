"""Episode records: the JSONL lines the rollout runner writes, parsed and validated.

One JSON object per line describes one evaluation episode (keys in
:mod:`sir_pyg.constants`, ``REC_*``)::

    {"episode_id": "lift_red_cube/0007", "model": "sir", "train_seed": 0,
     "task": "lift_red_cube", "family": "lift", "instruction": "lift the red cube",
     "seed": 1007, "distractors": 3, "distractor_names": ["mug", "ball", "can"],
     "relevant": ["gripper", "red_cube", "robot"], "success": true, "steps": 120,
     "wall_time_s": 14.2, "failure": null,
     "plans": [{"step": 0, "frame": "frames/0007_000.png",
                "views": {"agentview_left": {"names": [...], "kept": [...],
                                             "score": [...], "weight": [...]}}}, ...]}

``views`` is empty for policies without scene graphs (image baselines). Node names must be
unique within one view graph (a node is identified by its instance name). ``frame`` is a
path relative to the JSONL file's directory. Image baselines evaluated with Grad-CAM
(``PolicyAgent(grad_cam=True)``) add to each plan
``"grad_cam": {camera: {"share": float in [0, 1] or null, "relevant_area": float in
[0, 1]}}`` (:class:`GradCamView`).

What a valid file is, is decided in one place, :func:`scan_jsonl`, which both
:func:`load_records` (``sir-explain``) and the rollout runner (:mod:`sir_pyg.eval.runner`:
``read_jsonl``, ``write_jsonl`` and resuming ``run``) use: every non-blank line is UTF-8
JSON that :func:`parse_record` accepts, and no episode (model, training seed, episode id)
occurs twice. A last line without a trailing newline that is not valid JSON (or not valid
UTF-8) is an interrupted write (a killed runner): it is skipped with a warning. Every other
bad line is a :class:`RecordError` naming the file, the line and the key of the first bad
value (the byte offset for bytes that are not UTF-8, both line numbers for a repeated
episode).
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Iterable, Iterator, Mapping, MutableMapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any, TypeAlias

from sir_pyg import constants as c

__all__ = [
    "EpisodeKey",
    "EpisodeRecord",
    "GradCamView",
    "JsonlLine",
    "JsonlScan",
    "PlanStep",
    "RecordError",
    "RecordsOrPaths",
    "ViewGraph",
    "as_records",
    "episode_key",
    "iter_scene_graphs",
    "load_records",
    "parse_record",
    "scan_jsonl",
]


class RecordError(ValueError):
    """A bad episode record; the message names the file, the line and the key."""


@dataclass(frozen=True)
class ViewGraph:
    """One view's scene graph at one replanning step, with its kept sub-graph.

    Attributes:
        names: instance names of all nodes (unique).
        kept: per node, whether it is in the sub-graph.
        score: per node, the node score NS.
        weight: per node, the node weight NW.
    """

    names: tuple[str, ...]
    kept: tuple[bool, ...]
    score: tuple[float, ...]
    weight: tuple[float, ...]

    @property
    def kept_names(self) -> tuple[str, ...]:
        """Names of the sub-graph's nodes, in node order."""
        return tuple(n for n, k in zip(self.names, self.kept) if k)

    @property
    def kept_fraction(self) -> float:
        """Fraction of the scene graph's nodes kept in the sub-graph (0 for an empty graph)."""
        return sum(self.kept) / len(self.names) if self.names else 0.0


@dataclass(frozen=True)
class GradCamView:
    """One camera's Grad-CAM summary at one replanning step (image baselines;
    :func:`sir_pyg.policies.grad_cam.relevant_mass`).

    Attributes:
        share: fraction of the Grad-CAM map's mass on the instruction-relevant objects'
            pixels, in [0, 1]; ``None`` where the map was zero everywhere (undefined).
        relevant_area: fraction of the image those pixels cover, in [0, 1] (the share a
            uniform map gets).
    """

    share: float | None
    relevant_area: float


@dataclass(frozen=True)
class PlanStep:
    """One replanning step.

    Attributes:
        step: control step at which the policy planned.
        views: view name → :class:`ViewGraph` (empty for policies without graphs).
        frame: the ``frame`` value as recorded (relative path) or ``None``.
        frame_path: ``frame`` resolved against the JSONL file's directory, or ``None``.
        grad_cam: camera → :class:`GradCamView`, or ``None`` where not recorded.
    """

    step: int
    views: Mapping[str, ViewGraph]
    frame: str | None = None
    frame_path: Path | None = None
    grad_cam: Mapping[str, GradCamView] | None = None


@dataclass(frozen=True)
class EpisodeRecord:
    """One evaluation episode (see the module docstring for the JSON layout).

    Attributes:
        source: ``"file:line"`` the record was read from (``"<memory>"`` otherwise).
    """

    episode_id: str
    model: str
    train_seed: int | None
    task: str
    family: str
    instruction: str
    seed: int
    distractors: int
    distractor_names: tuple[str, ...]
    relevant: tuple[str, ...]
    success: bool
    steps: int
    wall_time_s: float
    failure: str | None
    plans: tuple[PlanStep, ...]
    source: str = field(default="<memory>", compare=False)

    @property
    def has_graphs(self) -> bool:
        """Whether any plan step recorded a scene graph (False for image baselines)."""
        return any(p.views for p in self.plans)

    @property
    def instructed(self) -> frozenset[str]:
        """Relevant names minus the embodiment nodes (``robot``, ``gripper``)."""
        return frozenset(self.relevant) - frozenset(c.ROBOT_NODES)

    def to_json_dict(self) -> dict[str, Any]:
        """The record as its JSON object (``parse_record(r.to_json_dict()) == r``)."""
        plans = []
        for p in self.plans:
            plan: dict[str, Any] = {
                c.REC_PLAN_STEP: p.step,
                c.REC_PLAN_VIEWS: {
                    v: {
                        c.REC_VIEW_NAMES: list(g.names),
                        c.REC_VIEW_KEPT: list(g.kept),
                        c.REC_VIEW_SCORE: list(g.score),
                        c.REC_VIEW_WEIGHT: list(g.weight),
                    }
                    for v, g in p.views.items()
                },
            }
            if p.frame is not None:
                plan[c.REC_PLAN_FRAME] = p.frame
            if p.grad_cam is not None:
                plan[c.REC_PLAN_GRAD_CAM] = {
                    cam: {
                        c.REC_GRAD_CAM_SHARE: g.share,
                        c.REC_GRAD_CAM_RELEVANT_AREA: g.relevant_area,
                    }
                    for cam, g in p.grad_cam.items()
                }
            plans.append(plan)
        return {
            c.REC_EPISODE_ID: self.episode_id,
            c.REC_MODEL: self.model,
            c.REC_TRAIN_SEED: self.train_seed,
            c.REC_TASK: self.task,
            c.REC_FAMILY: self.family,
            c.REC_INSTRUCTION: self.instruction,
            c.REC_SEED: self.seed,
            c.REC_DISTRACTORS: self.distractors,
            c.REC_DISTRACTOR_NAMES: list(self.distractor_names),
            c.REC_RELEVANT: list(self.relevant),
            c.REC_SUCCESS: self.success,
            c.REC_STEPS: self.steps,
            c.REC_WALL_TIME: self.wall_time_s,
            c.REC_FAILURE: self.failure,
            c.REC_PLANS: plans,
        }


#: Records, or JSONL paths to load them from, or a mix of both.
RecordsOrPaths: TypeAlias = "Iterable[EpisodeRecord | str | PathLike[str]] | str | PathLike[str]"


def _err(where: str, key: str, msg: str) -> RecordError:
    return RecordError(f"{where}: key {key!r}: {msg}")


def _get(obj: Mapping[str, Any], key: str, where: str, prefix: str = "") -> Any:
    if key not in obj:
        raise _err(where, prefix + key, "missing")
    return obj[key]


def _type_name(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _int(value: Any, key: str, where: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _err(where, key, f"expected an integer, got {_type_name(value)} {value!r}")
    if minimum is not None and value < minimum:
        raise _err(where, key, f"expected an integer >= {minimum}, got {value}")
    return value


def _str(value: Any, key: str, where: str) -> str:
    if not isinstance(value, str):
        raise _err(where, key, f"expected a string, got {_type_name(value)} {value!r}")
    return value


def _float(value: Any, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _err(where, key, f"expected a number, got {_type_name(value)} {value!r}")
    if not math.isfinite(value):
        raise _err(where, key, f"expected a finite number, got {value!r}")
    return float(value)


def _list(value: Any, key: str, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise _err(where, key, f"expected a list, got {_type_name(value)}")
    return value


def _str_list(value: Any, key: str, where: str) -> tuple[str, ...]:
    items = _list(value, key, where)
    return tuple(_str(v, f"{key}[{i}]", where) for i, v in enumerate(items))


def _parse_view(obj: Any, key: str, where: str) -> ViewGraph:
    if not isinstance(obj, dict):
        raise _err(where, key, f"expected an object, got {_type_name(obj)}")
    names = _str_list(_get(obj, c.REC_VIEW_NAMES, where, key + "."), f"{key}.names", where)
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise _err(where, f"{key}.names", f"duplicate node name {name!r}")
        seen.add(name)
    n = len(names)
    cols: dict[str, list[Any]] = {}
    for col in (c.REC_VIEW_KEPT, c.REC_VIEW_SCORE, c.REC_VIEW_WEIGHT):
        k = f"{key}.{col}"
        values = _list(_get(obj, col, where, key + "."), k, where)
        if len(values) != n:
            raise _err(where, k, f"expected {n} values (one per name), got {len(values)}")
        cols[col] = values
    kept = []
    for i, v in enumerate(cols[c.REC_VIEW_KEPT]):
        if not isinstance(v, bool):
            raise _err(where, f"{key}.kept[{i}]", f"expected a bool, got {_type_name(v)} {v!r}")
        kept.append(v)
    score = tuple(
        _float(v, f"{key}.score[{i}]", where) for i, v in enumerate(cols[c.REC_VIEW_SCORE])
    )
    weight = tuple(
        _float(v, f"{key}.weight[{i}]", where) for i, v in enumerate(cols[c.REC_VIEW_WEIGHT])
    )
    return ViewGraph(names=names, kept=tuple(kept), score=score, weight=weight)


def _fraction(value: Any, key: str, where: str) -> float:
    number = _float(value, key, where)
    if not 0.0 <= number <= 1.0:
        raise _err(where, key, f"expected a number in [0, 1], got {number}")
    return number


def _parse_grad_cam(obj: Any, key: str, where: str) -> dict[str, GradCamView]:
    if not isinstance(obj, dict):
        raise _err(where, key, f"expected an object (camera -> summary), got {_type_name(obj)}")
    out: dict[str, GradCamView] = {}
    for cam, summary in sorted(obj.items()):
        k = f"{key}.{cam}"
        if not isinstance(summary, dict):
            raise _err(where, k, f"expected an object, got {_type_name(summary)}")
        share = _get(summary, c.REC_GRAD_CAM_SHARE, where, k + ".")
        area = _get(summary, c.REC_GRAD_CAM_RELEVANT_AREA, where, k + ".")
        out[str(cam)] = GradCamView(
            share=None if share is None else _fraction(share, f"{k}.{c.REC_GRAD_CAM_SHARE}", where),
            relevant_area=_fraction(area, f"{k}.{c.REC_GRAD_CAM_RELEVANT_AREA}", where),
        )
    return out


def _parse_plan(obj: Any, key: str, where: str, base_dir: Path | None) -> PlanStep:
    if not isinstance(obj, dict):
        raise _err(where, key, f"expected an object, got {_type_name(obj)}")
    step = _int(_get(obj, c.REC_PLAN_STEP, where, key + "."), f"{key}.step", where, minimum=0)
    views_obj = _get(obj, c.REC_PLAN_VIEWS, where, key + ".")
    if not isinstance(views_obj, dict):
        raise _err(where, f"{key}.views", f"expected an object, got {_type_name(views_obj)}")
    views = {
        str(v): _parse_view(g, f"{key}.views.{v}", where) for v, g in sorted(views_obj.items())
    }
    frame = obj.get(c.REC_PLAN_FRAME)
    frame_path = None
    if frame is not None:
        frame = _str(frame, f"{key}.frame", where)
        frame_path = (base_dir / frame) if base_dir is not None else Path(frame)
    grad_cam = None
    if obj.get(c.REC_PLAN_GRAD_CAM) is not None:
        grad_cam = _parse_grad_cam(obj[c.REC_PLAN_GRAD_CAM], f"{key}.{c.REC_PLAN_GRAD_CAM}", where)
    return PlanStep(step=step, views=views, frame=frame, frame_path=frame_path, grad_cam=grad_cam)


def parse_record(
    obj: Any, where: str = "<memory>", base_dir: str | PathLike[str] | None = None
) -> EpisodeRecord:
    """Validate one decoded JSON object and build an :class:`EpisodeRecord`.

    Args:
        obj: the decoded JSON object.
        where: location used in error messages, e.g. ``"results.jsonl:12"``
            (default: ``"<memory>"``).
        base_dir: directory that relative ``frame`` paths are resolved against
            (default: ``None``, paths kept as given).

    Raises:
        RecordError: naming ``where`` and the offending key.
    """
    if not isinstance(obj, dict):
        raise RecordError(f"{where}: expected a JSON object, got {_type_name(obj)}")
    base = Path(base_dir) if base_dir is not None else None

    def get(key: str) -> Any:
        return _get(obj, key, where)

    train_seed = get(c.REC_TRAIN_SEED)
    if train_seed is not None:
        train_seed = _int(train_seed, c.REC_TRAIN_SEED, where)
    success = get(c.REC_SUCCESS)
    if not isinstance(success, bool):
        raise _err(where, c.REC_SUCCESS, f"expected a bool, got {_type_name(success)} {success!r}")
    failure = get(c.REC_FAILURE)
    if failure is not None:
        failure = _str(failure, c.REC_FAILURE, where)
    wall = _float(get(c.REC_WALL_TIME), c.REC_WALL_TIME, where)
    if wall < 0:
        raise _err(where, c.REC_WALL_TIME, f"expected a number >= 0, got {wall}")
    plans = _list(get(c.REC_PLANS), c.REC_PLANS, where)
    return EpisodeRecord(
        episode_id=_str(get(c.REC_EPISODE_ID), c.REC_EPISODE_ID, where),
        model=_str(get(c.REC_MODEL), c.REC_MODEL, where),
        train_seed=train_seed,
        task=_str(get(c.REC_TASK), c.REC_TASK, where),
        family=_str(get(c.REC_FAMILY), c.REC_FAMILY, where),
        instruction=_str(get(c.REC_INSTRUCTION), c.REC_INSTRUCTION, where),
        seed=_int(get(c.REC_SEED), c.REC_SEED, where),
        distractors=_int(get(c.REC_DISTRACTORS), c.REC_DISTRACTORS, where, minimum=0),
        distractor_names=_str_list(get(c.REC_DISTRACTOR_NAMES), c.REC_DISTRACTOR_NAMES, where),
        relevant=_str_list(get(c.REC_RELEVANT), c.REC_RELEVANT, where),
        success=success,
        steps=_int(get(c.REC_STEPS), c.REC_STEPS, where, minimum=0),
        wall_time_s=wall,
        failure=failure,
        plans=tuple(
            _parse_plan(p, f"{c.REC_PLANS}[{i}]", where, base) for i, p in enumerate(plans)
        ),
        source=where,
    )


#: What identifies an episode across files: (model, training seed, episode id).
EpisodeKey: TypeAlias = "tuple[str, int | None, str]"


def episode_key(record: EpisodeRecord) -> EpisodeKey:
    """The (model, training seed, episode id) that may occur once among the records read."""
    return (record.model, record.train_seed, record.episode_id)


def _duplicate_error(record: EpisodeRecord, first: str) -> RecordError:
    return _err(
        record.source,
        c.REC_EPISODE_ID,
        f"episode {record.episode_id!r} of model {record.model!r} (train seed "
        f"{record.train_seed}) already read at {first}",
    )


@dataclass(frozen=True)
class JsonlLine:
    """One non-blank line of a rollout JSONL file as :func:`scan_jsonl` judged it.

    Attributes:
        number: line number (1-based).
        start: byte offset of the line's first byte.
        raw: the line's bytes without the newline.
        obj: the decoded JSON object, ``None`` unless the line is valid.
        record: the validated record, ``None`` unless the line is valid.
        error: why the line is invalid, ``None`` when it is valid.
    """

    number: int
    start: int
    raw: bytes
    obj: dict[str, Any] | None = None
    record: EpisodeRecord | None = None
    error: RecordError | None = None


@dataclass(frozen=True)
class JsonlScan:
    """Every non-blank line of one rollout JSONL file, judged (see :func:`scan_jsonl`).

    Attributes:
        path: the file.
        lines: valid and invalid lines in file order, without an interrupted last line.
        interrupted: an unterminated last line that is not valid JSON (a killed writer),
            or ``None``.
        interrupted_reason: why that line does not decode ('' when there is none).
        valid_end: bytes before the interrupted last line (the file's size without one);
            an appending writer cuts the file there.
    """

    path: Path
    lines: tuple[JsonlLine, ...]
    interrupted: JsonlLine | None
    interrupted_reason: str
    valid_end: int

    @property
    def valid(self) -> list[JsonlLine]:
        """The valid lines (each with ``obj`` and ``record``), in file order."""
        return [ln for ln in self.lines if ln.error is None]

    @property
    def invalid(self) -> list[JsonlLine]:
        """The invalid lines (each with ``error``), in file order."""
        return [ln for ln in self.lines if ln.error is not None]

    def error_message(self) -> str | None:
        """The first invalid line's error, with how many more there are; ``None`` if none."""
        bad = self.invalid
        if not bad:
            return None
        more = len(bad) - 1
        tail = f" (and {more} more invalid line{'s' if more > 1 else ''})" if more else ""
        return f"{bad[0].error}{tail}"

    def raise_invalid(self, hint: str = "") -> None:
        """Raise :class:`RecordError` for the first invalid line (``hint`` appended)."""
        msg = self.error_message()
        if msg is not None:
            raise RecordError(msg + hint) from self.invalid[0].error

    def warn_interrupted(self, stacklevel: int = 2) -> None:
        """Warn (:class:`UserWarning`) about a skipped interrupted last line, if any."""
        ln = self.interrupted
        if ln is not None:
            warnings.warn(
                f"{self.path}:{ln.number}: skipping an unterminated last line that is not "
                f"valid JSON (an interrupted write, {len(ln.raw)} bytes): "
                f"{self.interrupted_reason}",
                stacklevel=stacklevel + 1,
            )


def _decode_line(raw: bytes, start: int) -> Any:
    """The JSON value of one line; raises ``ValueError`` saying why it has none (for a
    byte that is not UTF-8: its offset in the file, ``start`` being the line's)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"not valid UTF-8: byte 0x{raw[exc.start]:02x} at byte offset "
            f"{start + exc.start} of the file (column {exc.start + 1} of the line)"
        ) from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"invalid JSON: {exc.msg} (column {exc.colno})") from exc
    except (ValueError, RecursionError) as exc:  # e.g. an integer too long to convert
        raise ValueError(f"invalid JSON: {exc}") from exc


def scan_jsonl(
    path: str | PathLike[str],
    seen: MutableMapping[EpisodeKey, str] | None = None,
) -> JsonlScan:
    """Read one rollout JSONL file and judge every line; the one definition of a valid file.

    A line is valid when it is UTF-8, decodes as JSON, passes :func:`parse_record` and
    its episode (:func:`episode_key`) was not read before; a repeated episode is an
    invalid line naming both lines (the first one stays valid). An unterminated last line
    that is not valid UTF-8 JSON is an interrupted write, reported apart in
    ``interrupted`` rather than as invalid.

    Args:
        path: the JSONL file.
        seen: episodes already read (key → ``"file:line"``), updated with this file's
            valid lines; pass one mapping over several files to refuse an episode repeated
            across them (default: ``None``, this file only).

    Raises:
        RecordError: the file cannot be read (bad lines do not raise: see ``invalid``).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise RecordError(f"{p}: cannot read episode records: {exc}") from exc
    seen = {} if seen is None else seen
    out: list[JsonlLine] = []
    interrupted: JsonlLine | None = None
    reason = ""
    valid_end = len(data)
    chunks = data.split(b"\n")
    last = len(chunks) - 1  # the bytes after the final newline (b"" when it ends in one)
    start = 0
    for i, raw in enumerate(chunks):
        line_start, start = start, start + len(raw) + 1
        if not raw.strip():
            continue
        number = i + 1
        where = f"{p}:{number}"
        try:
            obj = _decode_line(raw, line_start)
        except ValueError as exc:
            if i == last:  # a writer killed mid-line leaves no newline
                interrupted = JsonlLine(number, line_start, raw)
                reason = str(exc)
                valid_end = line_start
                break
            err = RecordError(f"{where}: {exc}")
            err.__cause__ = exc  # raised later (raise_invalid): keep the decoding error
            out.append(JsonlLine(number, line_start, raw, error=err))
            continue
        try:
            rec = parse_record(obj, where=where, base_dir=p.parent)
        except RecordError as exc:
            out.append(JsonlLine(number, line_start, raw, error=exc))
            continue
        key = episode_key(rec)
        if key in seen:
            out.append(JsonlLine(number, line_start, raw, error=_duplicate_error(rec, seen[key])))
            continue
        seen[key] = where
        out.append(JsonlLine(number, line_start, raw, obj=obj, record=rec))
    return JsonlScan(p, tuple(out), interrupted, reason, valid_end)


def load_records(paths: str | PathLike[str] | Sequence[str | PathLike[str]]) -> list[EpisodeRecord]:
    """Read and validate episode records from one or more JSONL files (:func:`scan_jsonl`).

    Args:
        paths: one path or a sequence of paths.

    Returns:
        The records in file and line order.

    Raises:
        RecordError: on unreadable files, bytes that are not UTF-8, invalid JSON, missing
            or ill-typed keys, and on an episode (model, training seed, episode id) that
            occurs twice; the message names the file, the line and the key.
    """
    if isinstance(paths, (str, PathLike)):
        paths = [paths]
    records: list[EpisodeRecord] = []
    seen: dict[EpisodeKey, str] = {}
    for p in paths:
        scan = scan_jsonl(p, seen)
        scan.raise_invalid()
        scan.warn_interrupted(stacklevel=2)
        records.extend(ln.record for ln in scan.valid if ln.record is not None)
    return records


def as_records(records_or_paths: RecordsOrPaths) -> list[EpisodeRecord]:
    """Accept records, JSONL paths, or a mix of both; return the records.

    Args:
        records_or_paths: an :class:`EpisodeRecord` iterable, one path, or a list of paths
            and records.
    """
    if isinstance(records_or_paths, (str, PathLike)):
        return load_records(records_or_paths)
    out: list[EpisodeRecord] = []
    for item in records_or_paths:
        if isinstance(item, EpisodeRecord):
            out.append(item)
        elif isinstance(item, (str, PathLike)):
            out.extend(load_records(item))
        else:
            raise TypeError(
                f"expected EpisodeRecord or a JSONL path, got {type(item).__name__} {item!r}"
            )
    return out


def iter_scene_graphs(
    record: EpisodeRecord, view: str | None = None
) -> Iterator[tuple[int, str, ViewGraph]]:
    """Yield every scene graph of an episode as ``(plan step, view name, graph)``.

    Each view graph at each plan step is one scene graph: a Split-View policy with two
    views yields two scene graphs per plan step, a Fusion Graph policy one.

    Args:
        record: the episode.
        view: only this view (default: ``None``, all views).
    """
    for plan in record.plans:
        for name, graph in plan.views.items():
            if view is None or name == view:
                yield plan.step, name, graph
