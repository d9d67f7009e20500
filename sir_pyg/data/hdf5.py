"""Reader and writer for robomimic-layout demo HDF5 files (the RoboCasa v0.2 layout).

Layout (keys from :mod:`sir_pyg.constants`)::

    data/                                  attrs: env_args (JSON, optional), total
      demo_N/                              attrs: ep_meta (JSON), num_samples
        actions                [T, Da]     float32
        states                 [T, S]      float64 (optional when written by DemoWriter)
        obs/<camera>_image     [T, H, W, 3] uint8, one chunk per step
        obs/<camera>_depth     [T, H, W]   float32 metres, one chunk per step
        obs/<camera>_segmentation_instance [T, H, W] int32, one chunk per step
        obs/<camera>_intrinsics [T, 3, 3]  float64
        obs/<camera>_extrinsics [T, 4, 4]  float64 camera-to-world (OpenCV frame)
        obs/robot0_proprio     [T, P]      float (optional)

``ep_meta`` holds at least ``lang`` (the instruction, RoboCasa's key) and, in files written
here, ``task``, ``relevant`` (list of instance names) and ``id_to_name``
(``{"<id>": name}``). RoboCasa's own files carry only ``<camera>_image``: their depth and
instance segmentation must be re-rendered from ``states`` (:meth:`DemoReader.observation`
says so; :meth:`DemoReader.has_scene_graph_keys` tells beforehand).

Integrity: every dataset is written with HDF5's Fletcher-32 checksum filter, so a flipped
byte in a chunk is detected when it is read instead of coming back as a wrong value. Every
read names the file, the demo and the key; each demo's per-step datasets are checked
against its step count (``num_samples``), actions for dtype, shape and finiteness, and
each step against the observation contract (depth within ``(0, MAX_DEPTH_M]``). A damaged
file is salvaged demo by demo with ``python -m sir_pyg.data.repair`` (:mod:`.repair`).

Crash safety: :class:`DemoWriter` writes each demo under ``data/_tmp_demo_N``, renames it to
``demo_N`` and flushes only once it is complete, and deletes leftover ``_tmp_*`` groups when it
opens a file. Readers never list ``_tmp_*`` groups, so a killed collector leaves no half demo
that readers see. (HDF5 is not journaled: a kill *during* a metadata flush can still damage the
file; the flush happens once per demo, so that window is short.)
"""

from __future__ import annotations

import functools
import itertools
import json
import os
import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, TypeVar, cast

import h5py
import numpy as np

from sir_pyg import constants as c
from sir_pyg.data.observation import (
    CameraFrame,
    Observation,
    ObservationError,
    camera_keys,
    validate_observation,
)

__all__ = [
    "DemoFileError",
    "DemoReader",
    "DemoWriter",
    "EpisodeMeta",
]

#: Prefix of the group a demo is written under until it is complete.
TMP_PREFIX = "_tmp_"
#: Compression filters accepted by :class:`DemoWriter`.
COMPRESSIONS = ("lzf", "gzip", None)
#: ``ep_meta`` keys written by :class:`DemoWriter` that ``extra_meta`` may not override.
RESERVED_META = (c.EP_META_LANG, c.EP_META_TASK, c.EP_META_RELEVANT, c.EP_META_ID_TO_NAME)
#: Attribute names of the robomimic layout.
ATTR_ENV_ARGS = "env_args"
ATTR_TOTAL = "total"
ATTR_NUM_SAMPLES = "num_samples"

_M = TypeVar("_M", bound=Callable[..., Any])
_DEMO_RE = re.compile(rf"^{re.escape(c.HDF5_DEMO_PREFIX)}(\d+)$")
_FIELDS = ("rgb", "depth", "segmentation", "intrinsics", "extrinsics")
#: Steps :meth:`DemoReader.iter_observations` reads per call (one read per dataset).
_READ_STEPS = 32
_DTYPES: dict[str, np.dtype[Any]] = {
    "rgb": np.dtype(np.uint8),
    "depth": np.dtype(np.float32),
    "segmentation": np.dtype(np.int32),
    "intrinsics": np.dtype(np.float64),
    "extrinsics": np.dtype(np.float64),
}
_PER_STEP_CHUNKED = ("rgb", "depth", "segmentation")
#: Suffixes of the per-camera ``obs`` keys, by field.
_SUFFIXES = {
    "rgb": c.OBS_RGB_SUFFIX,
    "depth": c.OBS_DEPTH_SUFFIX,
    "segmentation": c.OBS_SEGMENTATION_SUFFIX,
    "intrinsics": c.OBS_INTRINSICS_SUFFIX,
    "extrinsics": c.OBS_EXTRINSICS_SUFFIX,
}
#: Object format bounds of new files: HDF5 1.8's object headers carry checksums, so with
#: fixed-length string attributes (a variable-length string lives in an unchecked global
#: heap) a flipped byte in a demo's metadata is detected too.
LIBVER = ("v108", "latest")
#: The command that salvages the intact demos of a damaged file (:mod:`sir_pyg.data.repair`).
REPAIR_COMMAND = "python -m sir_pyg.data.repair"


class DemoFileError(KeyError, ValueError):
    """A demo file that lacks a key, holds a malformed one, or cannot be read.

    The message names the file, the demo and the key. Subclasses both :class:`KeyError`
    (missing keys) and :class:`ValueError` (malformed values).
    """

    def __str__(self) -> str:
        # KeyError.__str__ would repr() the message (adding quotes); show it as written.
        return str(self.args[0]) if self.args else ""


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def open_hdf5(path: str, mode: str, libver: Any = None) -> h5py.File:
    """``h5py.File(path, mode)`` with an error that names the file and the repair command.

    Raises:
        DemoFileError: ``path`` is a directory, or not an HDF5 file (empty, truncated,
            damaged superblock, another format).
    """
    if os.path.isdir(path):
        raise DemoFileError(f"{path}: is a directory, not a demo file")
    try:
        return h5py.File(path, mode, libver=libver)
    except OSError as err:
        if mode != "r" and not os.path.exists(path):
            raise  # e.g. a missing parent directory: h5py's message names the path
        raise DemoFileError(
            f"{path}: cannot be opened as an HDF5 demo file ({_first_line(err)}); if it was "
            f"damaged, `{REPAIR_COMMAND} {path} <new file>` salvages its intact demos"
        ) from err


def _h5_errors(method: _M) -> _M:
    """Turn HDF5's errors inside a per-demo reader method (a corrupt object header, a
    metadata checksum mismatch) into a :class:`DemoFileError` naming the file and demo."""

    @functools.wraps(method)
    def wrapper(self: DemoReader, demo: str, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, demo, *args, **kwargs)
        except DemoFileError:
            raise
        except (OSError, RuntimeError, KeyError) as err:
            raise DemoFileError(
                f"{self.path}: {demo}: its HDF5 metadata cannot be read ({_first_line(err)}); "
                f"`{REPAIR_COMMAND}` salvages the intact demos"
            ) from err

    return cast(_M, wrapper)


def _read_dataset(path: str, demo: str, key: str, ds: h5py.Dataset, rows: Any = ()) -> np.ndarray:
    """``ds[rows]`` with HDF5's read errors (checksum mismatch, corrupt compressed chunk)
    turned into a :class:`DemoFileError` that names the file, demo, key and rows."""
    try:
        return np.asarray(ds[rows])
    except (OSError, RuntimeError) as err:
        at = "" if rows == () else f" (rows {_rows_text(rows)})"
        raise DemoFileError(
            f"{path}: {demo} '{key}'{at} cannot be read: {_first_line(err)} (a corrupt "
            f"chunk or a checksum mismatch; `{REPAIR_COMMAND}` salvages the intact demos)"
        ) from err


def _rows_text(rows: Any) -> str:
    if isinstance(rows, slice):
        return f"{rows.start}..{rows.stop - 1}"
    return str(rows)


@dataclass(frozen=True)
class EpisodeMeta:
    """The parsed ``ep_meta`` attribute of one demo.

    Attributes:
        instruction: the language instruction (``ep_meta["lang"]``).
        task: the task name (``ep_meta["task"]``, else ``env_args["env_name"]`` of the file,
            else ``None``).
        relevant: instruction-relevant instance names (empty when absent, e.g. RoboCasa).
        id_to_name: segmentation instance id → instance name (empty when absent).
        raw: the whole parsed ``ep_meta`` dict (RoboCasa keeps layout/style info here).
    """

    instruction: str
    task: str | None
    relevant: frozenset[str]
    id_to_name: dict[int, str]
    raw: dict[str, Any] = field(repr=False)


def _demo_index(key: str) -> int | None:
    m = _DEMO_RE.match(key)
    return int(m.group(1)) if m else None


def _sorted_demo_keys(keys: Iterable[str]) -> tuple[str, ...]:
    found = [(i, k) for k in keys if (i := _demo_index(k)) is not None]
    return tuple(k for _, k in sorted(found))


def _attr_str(value: Any) -> str:
    """An HDF5 string attribute as ``str`` (h5py may hand back bytes or numpy strings)."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _attr_str(value[()])
    return str(value)


# --- writer -------------------------------------------------------------------------------


class DemoWriter:
    """Append demos to a robomimic-layout HDF5 file, one complete demo at a time.

    Opens (or creates) ``path`` for appending; numbering continues after the demos already in
    the file, so a killed collector can be restarted on the same file. Leftover ``_tmp_*``
    groups of a killed writer are deleted on open.

    Args:
        path: the HDF5 file.
        env_args: free-form environment description stored as JSON in ``data.attrs
            ["env_args"]``. ``None`` keeps whatever the file holds (or writes nothing).
            (default: ``None``)
        compression: ``"lzf"``, ``"gzip"`` or ``None`` for the per-step image datasets.
            (default: ``"lzf"``)

    Raises:
        ValueError: unknown ``compression``, ``env_args`` not JSON-serialisable, or differing
            from the ``env_args`` already stored in the file (demos of different
            environments must not share a file).
        DemoFileError: the file's stored ``env_args`` is not valid JSON.

    Example::

        with DemoWriter("demos.hdf5", env_args={"env_name": "Lift"}) as w:
            key = w.append_demo(observations, actions, states)
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        env_args: dict[str, Any] | None = None,
        compression: str | None = "lzf",
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        self.path = os.fspath(path)
        self.compression = compression
        env_json: str | None = None
        if env_args is not None:
            if not isinstance(env_args, dict):
                raise ValueError(f"env_args must be a dict, got {type(env_args).__name__}")
            try:
                env_json = json.dumps(env_args, sort_keys=True)
            except (TypeError, ValueError) as err:
                raise ValueError(f"{self.path}: env_args is not JSON-serialisable: {err}") from err
        self._file: h5py.File | None = open_hdf5(self.path, "a", libver=LIBVER)
        try:
            data = self._file.require_group(c.HDF5_DATA)
            if env_json is not None:
                self._check_env_args(data, env_json)
            for key in [k for k in data if k.startswith(TMP_PREFIX)]:
                del data[key]
            self._update_total(data)
            self._file.flush()
        except BaseException:
            self._file.close()
            self._file = None
            raise

    def _check_env_args(self, data: h5py.Group, env_json: str) -> None:
        if ATTR_ENV_ARGS in data.attrs:
            raw = _attr_str(data.attrs[ATTR_ENV_ARGS])
            try:
                stored = json.loads(raw)
            except json.JSONDecodeError as err:
                raise DemoFileError(
                    f"{self.path}: 'data' attribute 'env_args' is not valid JSON: {err}"
                ) from err
            if stored != json.loads(env_json):
                raise ValueError(
                    f"{self.path}: env_args differ from those stored in the file "
                    f"(stored {raw}, given {env_json}); write demos of another environment "
                    "to another file"
                )
        else:
            data.attrs[ATTR_ENV_ARGS] = np.bytes_(env_json)

    @staticmethod
    def _update_total(data: h5py.Group) -> None:
        total = 0
        for key in _sorted_demo_keys(data):
            demo = data[key]
            if ATTR_NUM_SAMPLES in demo.attrs:
                total += int(demo.attrs[ATTR_NUM_SAMPLES])
            elif c.HDF5_ACTIONS in demo:
                total += int(demo[c.HDF5_ACTIONS].shape[0])
        data.attrs[ATTR_TOTAL] = total

    @property
    def _data(self) -> h5py.Group:
        if self._file is None:
            raise ValueError(f"{self.path}: the DemoWriter is closed")
        return self._file[c.HDF5_DATA]

    @property
    def demo_keys(self) -> tuple[str, ...]:
        """The complete demos in the file, sorted numerically."""
        return _sorted_demo_keys(self._data)

    def __len__(self) -> int:
        return len(self.demo_keys)

    def next_demo_key(self) -> str:
        """The key the next :meth:`append_demo` will write (``demo_<max index + 1>``)."""
        indices = [i for k in self._data if (i := _demo_index(k)) is not None]
        return f"{c.HDF5_DEMO_PREFIX}{max(indices) + 1 if indices else 0}"

    def append_demo(
        self,
        steps: Sequence[Observation] | Iterable[Observation],
        actions: np.ndarray,
        states: np.ndarray | None = None,
        extra_meta: dict[str, Any] | None = None,
    ) -> str:
        """Validate and write one demo; it becomes visible only once complete.

        Args:
            steps: the ``T`` observations of the demo (all with the same cameras, image
                sizes, ``id_to_name``, instruction, task, relevant names and proprio shape).
            actions: ``[T, Da]`` finite actions, stored as float32.
            states: optional ``[T, S]`` simulator states, stored as float64 (needed to
                re-render observations later).
            extra_meta: more JSON-serialisable ``ep_meta`` entries (not ``lang``, ``task``,
                ``relevant`` or ``id_to_name``). (default: ``None``)

        Returns:
            The demo key, e.g. ``"demo_3"``.

        Raises:
            ObservationError: a step breaks the observation contract or differs from step 0;
                the message names ``"<path> demo_N step t"``.
            ValueError: no step, ``actions``/``states`` of the wrong shape, length other than
                ``T`` or non-finite, or ``extra_meta`` reserved or not JSON-serialisable.
        """
        data = self._data
        key = self.next_demo_key()
        obs_list = list(steps)
        T = len(obs_list)
        if T == 0:
            raise ValueError(f"{self.path} {key}: a demo needs at least one step")
        for t, obs in enumerate(obs_list):
            validate_observation(obs, where=f"{self.path} {key} step {t}")
        _check_consistent(obs_list, f"{self.path} {key}")
        act = _check_array("actions", actions, T, f"{self.path} {key}", np.float32)
        sta = (
            None
            if states is None
            else _check_array("states", states, T, f"{self.path} {key}", np.float64)
        )
        meta_json = self._meta_json(obs_list[0], extra_meta, key)

        tmp = f"{TMP_PREFIX}{key}"
        if tmp in data:
            del data[tmp]
        group = data.create_group(tmp)
        try:
            self._write_demo(group, obs_list, act, sta)
            group.attrs[c.HDF5_EP_META] = np.bytes_(meta_json)
            group.attrs[ATTR_NUM_SAMPLES] = T
            data.move(tmp, key)
        except BaseException:
            if tmp in data:
                del data[tmp]
            raise
        self._update_total(data)
        assert self._file is not None
        self._file.flush()
        return key

    def _meta_json(self, obs: Observation, extra_meta: dict[str, Any] | None, key: str) -> str:
        meta: dict[str, Any] = {
            c.EP_META_LANG: obs.instruction,
            c.EP_META_TASK: obs.task,
            c.EP_META_RELEVANT: sorted(obs.relevant),
            c.EP_META_ID_TO_NAME: {str(int(i)): name for i, name in sorted(obs.id_to_name.items())},
        }
        if extra_meta:
            clash = sorted(set(extra_meta) & set(RESERVED_META))
            if clash:
                raise ValueError(
                    f"{self.path} {key}: extra_meta may not set the reserved ep_meta keys {clash}"
                )
            meta.update(extra_meta)
        try:
            # ASCII (json's default): stored as a fixed-length, checksummed attribute.
            return json.dumps(meta)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"{self.path} {key}: extra_meta is not JSON-serialisable: {err}"
            ) from err

    def _write_demo(
        self,
        group: h5py.Group,
        steps: list[Observation],
        actions: np.ndarray,
        states: np.ndarray | None,
    ) -> None:
        T = len(steps)
        group.create_dataset(c.HDF5_ACTIONS, data=actions, fletcher32=True)
        if states is not None:
            group.create_dataset(c.HDF5_STATES, data=states, fletcher32=True)
        obs_group = group.create_group(c.HDF5_OBS, track_order=True)
        first = steps[0]
        for cam, frame in first.cameras.items():
            keys = camera_keys(cam)
            for name in _FIELDS:
                shape = np.shape(getattr(frame, name))
                if name in _PER_STEP_CHUNKED:
                    obs_group.create_dataset(
                        keys[name],
                        shape=(T, *shape),
                        dtype=_DTYPES[name],
                        chunks=(1, *shape),
                        compression=self.compression,
                        fletcher32=True,
                    )
                else:
                    obs_group.create_dataset(
                        keys[name], shape=(T, *shape), dtype=_DTYPES[name], fletcher32=True
                    )
        if first.proprio is not None:
            p = np.asarray(first.proprio)
            obs_group.create_dataset(
                c.OBS_PROPRIO, shape=(T, *p.shape), dtype=p.dtype, fletcher32=True
            )
        for t, obs in enumerate(steps):
            _write_step(obs_group, t, obs)

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _write_step(obs_group: h5py.Group, t: int, obs: Observation) -> None:
    """Write step ``t`` of an (already validated) observation into the demo's ``obs`` group."""
    for cam, frame in obs.cameras.items():
        keys = camera_keys(cam)
        for name in _FIELDS:
            obs_group[keys[name]][t] = np.asarray(getattr(frame, name), dtype=_DTYPES[name])
    if obs.proprio is not None:
        obs_group[c.OBS_PROPRIO][t] = np.asarray(obs.proprio)


def _check_array(
    name: str, value: np.ndarray, steps: int, where: str, dtype: type[np.generic]
) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 2:
        raise ValueError(f"{where}: `{name}` must be [T, D], got shape {arr.shape}")
    if arr.shape[0] != steps:
        raise ValueError(
            f"{where}: `{name}` has {arr.shape[0]} rows but the demo has {steps} steps"
        )
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{where}: `{name}` must be numeric, got {arr.dtype}")
    out = arr.astype(dtype, copy=False)
    if not np.isfinite(out).all():
        raise ValueError(f"{where}: `{name}` has non-finite values")
    return out


def _check_consistent(steps: list[Observation], where: str) -> None:
    """Every step must share cameras, image sizes and episode-level fields with step 0."""
    first = steps[0]
    ids0 = {int(k): v for k, v in first.id_to_name.items()}
    shapes0 = {cam: _frame_shapes(f) for cam, f in first.cameras.items()}
    p0 = None if first.proprio is None else np.asarray(first.proprio)
    for t, obs in enumerate(steps[1:], start=1):
        at = f"{where} step {t}"
        if tuple(obs.cameras) != tuple(first.cameras):
            raise ObservationError(
                f"{at}: cameras {list(obs.cameras)} differ from step 0's {list(first.cameras)}"
            )
        for cam, frame in obs.cameras.items():
            if _frame_shapes(frame) != shapes0[cam]:
                raise ObservationError(
                    f"{at} camera {cam!r}: shapes {_frame_shapes(frame)} differ from step 0's "
                    f"{shapes0[cam]}"
                )
        if {int(k): v for k, v in obs.id_to_name.items()} != ids0:
            raise ObservationError(f"{at}: `id_to_name` differs from step 0's")
        for attr in ("instruction", "task", "relevant"):
            if getattr(obs, attr) != getattr(first, attr):
                raise ObservationError(
                    f"{at}: `{attr}` {getattr(obs, attr)!r} differs from step 0's "
                    f"{getattr(first, attr)!r}"
                )
        if (obs.proprio is None) != (p0 is None):
            raise ObservationError(f"{at}: `proprio` must be given at every step or at none")
        if p0 is not None:
            p = np.asarray(obs.proprio)
            if p.shape != p0.shape or p.dtype != p0.dtype:
                raise ObservationError(
                    f"{at}: `proprio` {p.dtype} {p.shape} differs from step 0's "
                    f"{p0.dtype} {p0.shape}"
                )
    # validate_observation checked that segmentation ids are keys of id_to_name.
    if ids0 and max(ids0) > np.iinfo(np.int32).max:
        raise ObservationError(f"{where} step 0: `id_to_name` ids exceed int32")


def _frame_shapes(frame: CameraFrame) -> tuple[tuple[int, ...], ...]:
    return tuple(tuple(np.shape(getattr(frame, name))) for name in _FIELDS)


# --- reader -------------------------------------------------------------------------------


class DemoReader:
    """Read demos of a robomimic-layout HDF5 file; :meth:`observation` reads a single step.

    The file stays open until :meth:`close` (or the ``with`` block ends). h5py handles are
    not fork-safe: open one reader per DataLoader worker.

    Args:
        path: the HDF5 file.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        DemoFileError: the file has no ``data`` group.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        if not os.path.exists(self.path):
            raise FileNotFoundError(f"{self.path}: no such demo file")
        self._file: h5py.File | None = open_hdf5(self.path, "r")
        try:
            if c.HDF5_DATA not in self._file:
                raise DemoFileError(f"{self.path}: no '{c.HDF5_DATA}' group (not a demo file)")
            self._demo_keys = _sorted_demo_keys(self._file[c.HDF5_DATA])
        except (OSError, RuntimeError, KeyError) as err:
            self._file.close()
            self._file = None
            if isinstance(err, DemoFileError):
                raise
            raise DemoFileError(
                f"{self.path}: the '{c.HDF5_DATA}' group cannot be read ({_first_line(err)}); "
                f"`{REPAIR_COMMAND}` salvages the intact demos"
            ) from err
        self._meta: dict[str, EpisodeMeta] = {}  # parsed ep_meta per demo (file is read-only)
        self._steps: dict[str, int] = {}  # checked step count per demo
        self._env_args: tuple[dict[str, Any] | None] | None = None

    # -- file level --

    @property
    def _data(self) -> h5py.Group:
        if self._file is None:
            raise ValueError(f"{self.path}: the DemoReader is closed")
        return self._file[c.HDF5_DATA]

    @property
    def demo_keys(self) -> tuple[str, ...]:
        """Complete demos, sorted numerically (``demo_2`` before ``demo_10``); no ``_tmp_*``."""
        return self._demo_keys

    def __len__(self) -> int:
        return len(self._demo_keys)

    def __iter__(self) -> Iterator[str]:
        return iter(self._demo_keys)

    def __contains__(self, demo: object) -> bool:
        return demo in self._demo_keys

    @property
    def env_args(self) -> dict[str, Any] | None:
        """The parsed ``data.attrs["env_args"]``, or ``None`` when absent.

        Raises:
            DemoFileError: ``env_args`` is not a JSON object.
        """
        if self._env_args is not None:
            return self._env_args[0]
        attrs = self._data.attrs
        if ATTR_ENV_ARGS not in attrs:
            self._env_args = (None,)
            return None
        raw = _attr_str(attrs[ATTR_ENV_ARGS])
        try:
            value = json.loads(raw)
        except json.JSONDecodeError as err:
            raise DemoFileError(
                f"{self.path}: '{c.HDF5_DATA}' attribute 'env_args' is not valid JSON: {err}"
            ) from err
        if not isinstance(value, dict):
            raise DemoFileError(
                f"{self.path}: '{c.HDF5_DATA}' attribute 'env_args' must be a JSON object"
            )
        self._env_args = (value,)
        return value

    # -- demo level --

    def _group(self, demo: str) -> h5py.Group:
        data = self._data
        if demo not in self._demo_keys:
            shown = ", ".join(self._demo_keys[:5]) + (" ..." if len(self) > 5 else "")
            raise DemoFileError(
                f"{self.path}: no demo '{demo}' (key '{c.HDF5_DATA}/{demo}'; "
                f"the file has {len(self)}: {shown or 'none'})"
            )
        return data[demo]

    def _dataset(self, demo: str, key: str) -> h5py.Dataset:
        group = self._group(demo)
        if key not in group:
            raise DemoFileError(f"{self.path}: {demo} has no '{key}'")
        ds = group[key]
        if not isinstance(ds, h5py.Dataset):
            raise DemoFileError(f"{self.path}: {demo} '{key}' is not a dataset")
        return ds

    @_h5_errors
    def dataset_shape(self, demo: str, key: str) -> tuple[int, ...] | None:
        """Shape of ``demo``'s dataset ``key`` (e.g. ``"obs/robot0_proprio"``), ``None`` if
        absent."""
        group = self._group(demo)
        ds = group.get(key)
        return tuple(int(n) for n in ds.shape) if isinstance(ds, h5py.Dataset) else None

    @_h5_errors
    def num_steps(self, demo: str) -> int:
        """Number of steps ``T``, checked once per demo: ``actions`` must be a ``[T, Da]``
        float dataset, ``T`` must equal the demo's ``num_samples`` attribute (when present),
        and every per-step dataset (``states``, ``obs/*``) must have ``T`` rows.

        Raises:
            DemoFileError: no such demo, no ``actions``, or a dataset of another length,
                dtype or rank (the message names the key, both lengths or the dtype).
        """
        cached = self._steps.get(demo)
        if cached is None:
            cached = self._steps[demo] = self._check_lengths(demo)
        return cached

    def _check_lengths(self, demo: str) -> int:
        where = f"{self.path}: {demo}"
        group = self._group(demo)
        actions = self._dataset(demo, c.HDF5_ACTIONS)
        if actions.ndim != 2 or actions.dtype.kind != "f":
            raise DemoFileError(
                f"{where} '{c.HDF5_ACTIONS}' must be a [T, Da] float dataset, got "
                f"{actions.dtype} of shape {tuple(actions.shape)}"
            )
        T = int(actions.shape[0])
        if ATTR_NUM_SAMPLES in group.attrs:
            try:
                n = int(group.attrs[ATTR_NUM_SAMPLES])
            except (TypeError, ValueError):
                raise DemoFileError(
                    f"{where} attribute '{ATTR_NUM_SAMPLES}' is not an integer: "
                    f"{group.attrs[ATTR_NUM_SAMPLES]!r}"
                ) from None
            if n != T:
                raise DemoFileError(
                    f"{where} '{c.HDF5_ACTIONS}' has {T} rows but the demo has {n} steps "
                    f"('{ATTR_NUM_SAMPLES}')"
                )
        per_step = [(c.HDF5_STATES, group.get(c.HDF5_STATES))]
        obs = group.get(c.HDF5_OBS)
        if isinstance(obs, h5py.Group):
            per_step += [(f"{c.HDF5_OBS}/{k}", obs.get(k)) for k in obs]
        for key, ds in per_step:
            if isinstance(ds, h5py.Dataset) and (ds.ndim == 0 or ds.shape[0] != T):
                rows = "no rows (a scalar)" if ds.ndim == 0 else f"{ds.shape[0]} rows"
                raise DemoFileError(f"{where} '{key}' has {rows} but the demo has {T} steps")
        return T

    @_h5_errors
    def actions(self, demo: str) -> np.ndarray:
        """``[T, Da]`` actions as stored (float32 in files written here), checked finite.

        Raises:
            DemoFileError: no such demo, no ``actions``, a length, dtype or rank other
                than :meth:`num_steps` checks, a non-finite value (its row and column),
                or an unreadable chunk.
        """
        return self._finite(demo, c.HDF5_ACTIONS)

    @_h5_errors
    def states(self, demo: str) -> np.ndarray:
        """``[T, S]`` simulator states as stored (float64), checked finite.

        Raises:
            DemoFileError: no such demo, no ``states``, a length other than ``T``, a
                non-finite value, or an unreadable chunk.
        """
        return self._finite(demo, c.HDF5_STATES)

    def _finite(self, demo: str, key: str) -> np.ndarray:
        self.num_steps(demo)
        ds = self._dataset(demo, key)
        if ds.dtype.kind not in "fiu":
            raise DemoFileError(f"{self.path}: {demo} '{key}' must be numeric, got {ds.dtype}")
        arr = _read_dataset(self.path, demo, key, ds)
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            row, col = np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)))[0]
            raise DemoFileError(
                f"{self.path}: {demo} '{key}' has {int((~np.isfinite(arr)).sum())} non-finite "
                f"value(s), first at row {row}, column {col}: {arr.reshape(len(arr), -1)[row, col]}"
            )
        return arr

    @_h5_errors
    def episode_meta(self, demo: str) -> EpisodeMeta:
        """Parse the demo's ``ep_meta`` attribute.

        Returns:
            The :class:`EpisodeMeta` (cached per demo: treat its dicts as read-only);
            ``task`` falls back to ``env_args["env_name"]``.

        Raises:
            DemoFileError: no such demo; ``ep_meta`` missing, not valid JSON, not an object;
                ``lang`` missing or empty; ``relevant``/``id_to_name`` malformed.
        """
        cached = self._meta.get(demo)
        if cached is not None:
            return cached
        group = self._group(demo)
        where = f"{self.path}: {demo}"
        if c.HDF5_EP_META not in group.attrs:
            raise DemoFileError(f"{where} has no '{c.HDF5_EP_META}' attribute")
        try:
            raw = json.loads(_attr_str(group.attrs[c.HDF5_EP_META]))
        except json.JSONDecodeError as err:
            raise DemoFileError(f"{where} '{c.HDF5_EP_META}' is not valid JSON: {err}") from err
        if not isinstance(raw, dict):
            raise DemoFileError(
                f"{where} '{c.HDF5_EP_META}' must be a JSON object, got {type(raw).__name__}"
            )
        lang = raw.get(c.EP_META_LANG)
        if c.EP_META_LANG not in raw:
            raise DemoFileError(
                f"{where} '{c.HDF5_EP_META}' has no '{c.EP_META_LANG}' (the language instruction)"
            )
        if not isinstance(lang, str) or not lang.strip():
            raise DemoFileError(
                f"{where} '{c.HDF5_EP_META}' '{c.EP_META_LANG}' must be a non-empty string, "
                f"got {lang!r}"
            )
        task = raw.get(c.EP_META_TASK)
        if task is None:
            env = self.env_args
            name = env.get("env_name") if env else None
            task = name if isinstance(name, str) and name else None
        elif not isinstance(task, str):
            raise DemoFileError(f"{where} '{c.HDF5_EP_META}' '{c.EP_META_TASK}' must be a string")
        relevant = raw.get(c.EP_META_RELEVANT, [])
        if not isinstance(relevant, list) or not all(isinstance(r, str) for r in relevant):
            raise DemoFileError(
                f"{where} '{c.HDF5_EP_META}' '{c.EP_META_RELEVANT}' must be a list of names"
            )
        id_to_name = _parse_id_to_name(raw.get(c.EP_META_ID_TO_NAME, {}), where)
        meta = EpisodeMeta(
            instruction=lang,
            task=task,
            relevant=frozenset(relevant),
            id_to_name=id_to_name,
            raw=raw,
        )
        self._meta[demo] = meta
        return meta

    @_h5_errors
    def cameras(self, demo: str) -> tuple[str, ...]:
        """Camera names, from the ``obs/<camera>_image`` keys, in stored order.

        Raises:
            DemoFileError: no such demo, or it has no ``obs`` group.
        """
        obs = self._obs_group(demo)
        suffix = c.OBS_RGB_SUFFIX
        cams = tuple(k[: -len(suffix)] for k in obs if k.endswith(suffix) and len(k) > len(suffix))
        # A camera whose other keys (or the file's env_args) say it exists must not vanish
        # from the demo because its image dataset was lost.
        named: list[str] = []
        for key in obs:
            for name, suf in _SUFFIXES.items():
                if name != "rgb" and key.endswith(suf) and len(key) > len(suf):
                    named.append(key[: -len(suf)])
        env = self.env_args
        listed = env.get("cameras") if isinstance(env, dict) else None
        if isinstance(listed, list):
            named += [cam for cam in listed if isinstance(cam, str)]
        lost = sorted(set(named) - set(cams))
        if lost:
            keys = [f"{c.HDF5_OBS}/{cam}{suffix}" for cam in lost]
            raise DemoFileError(
                f"{self.path}: {demo} has no {keys[0] if len(keys) == 1 else keys} although "
                f"its other keys or the file's env_args name camera(s) {lost}"
            )
        return cams

    def _obs_group(self, demo: str) -> h5py.Group:
        group = self._group(demo)
        if c.HDF5_OBS not in group:
            raise DemoFileError(f"{self.path}: {demo} has no '{c.HDF5_OBS}'")
        return group[c.HDF5_OBS]

    @_h5_errors
    def missing_scene_graph_keys(self, demo: str) -> tuple[str, ...]:
        """Keys :meth:`observation` needs that the demo lacks.

        Returns:
            Paths like ``"obs/agentview_depth"`` and ``"ep_meta.id_to_name"``; empty when
            the demo has depth, instance segmentation, intrinsics and extrinsics for every
            camera and ``task``/``relevant``/``id_to_name`` in ``ep_meta``.

        Raises:
            DemoFileError: no such demo, no ``obs`` group, or no camera at all.
        """
        obs = self._obs_group(demo)
        cams = self.cameras(demo)
        if not cams:
            raise DemoFileError(
                f"{self.path}: {demo} has no camera (no 'obs/<camera>{c.OBS_RGB_SUFFIX}' key)"
            )
        missing = [
            f"{c.HDF5_OBS}/{key}"
            for cam in cams
            for key in camera_keys(cam).values()
            if key not in obs
        ]
        group = self._group(demo)
        meta: Any = None
        if c.HDF5_EP_META in group.attrs:
            try:
                meta = json.loads(_attr_str(group.attrs[c.HDF5_EP_META]))
            except json.JSONDecodeError:
                meta = None
        meta_keys = (c.EP_META_TASK, c.EP_META_RELEVANT, c.EP_META_ID_TO_NAME)
        for key in meta_keys:
            if not isinstance(meta, dict) or key not in meta:
                missing.append(f"{c.HDF5_EP_META}.{key}")
        return tuple(missing)

    def has_scene_graph_keys(self, demo: str) -> bool:
        """Whether :meth:`observation` can build scene-graph observations from the file alone.

        ``False`` for RoboCasa's own files (RGB only): re-render from :meth:`states`.

        Raises:
            DemoFileError: no such demo, no ``obs`` group, or no camera at all.
        """
        return not self.missing_scene_graph_keys(demo)

    @_h5_errors
    def observation(
        self,
        demo: str,
        t: int,
        cameras: Sequence[str] | None = None,
        validate: bool = True,
    ) -> Observation:
        """Read step ``t`` of ``demo`` (only that step is read from disk).

        Args:
            demo: the demo key, e.g. ``"demo_3"``.
            t: the step, ``0 <= t < num_steps(demo)`` (negative counts from the end).
            cameras: the cameras to read (default: all, in stored order).
            validate: check the result with :func:`validate_observation`. (default: ``True``)

        Returns:
            The :class:`Observation` (rgb uint8, depth float32, segmentation int32,
            intrinsics/extrinsics float64, proprio when ``obs/robot0_proprio`` exists).

        Raises:
            DemoFileError: missing demo, key or ``ep_meta`` entry; for RGB-only (RoboCasa)
                files the message lists the missing keys and says to re-render from
                ``states``.
            IndexError: ``t`` out of range.
            ObservationError: the stored step breaks the contract (``validate=True``).
        """
        meta = self.episode_meta(demo)
        cams = self._check_readable(demo, meta, cameras)
        return self._read_step(demo, self._step_index(demo, t), cams, meta, validate)

    @_h5_errors
    def observations(
        self,
        demo: str,
        steps: Sequence[int],
        cameras: Sequence[str] | None = None,
        validate: bool = True,
    ) -> list[Observation]:
        """Read several steps of ``demo`` at once: :meth:`observation` of each, with one
        read per stored dataset for consecutive steps, and one per dataset and step (but
        no per-step lookups) for others. The cache build reads 32 steps per call this
        way: ~30× fewer HDF5 calls than step by step, which had cost more than the
        label+box scene graphs themselves.

        Args:
            demo: the demo key.
            steps: the steps, each ``0 <= t < num_steps(demo)`` (negative counts from the
                end); in any order, repeats allowed.
            cameras: the cameras to read (default: all, in stored order).
            validate: check each with :func:`validate_observation`. (default: ``True``)

        Returns:
            One :class:`Observation` per entry of ``steps``, in that order.

        Raises:
            DemoFileError: as :meth:`observation`.
            IndexError: a step out of range.
        """
        meta = self.episode_meta(demo)
        cams = self._check_readable(demo, meta, cameras)
        num = self.num_steps(demo)
        rows = [self._step_index(demo, t, num) for t in steps]
        return self._read_steps(demo, rows, cams, meta, validate)

    def iter_observations(
        self,
        demo: str,
        stride: int = 1,
        cameras: Sequence[str] | None = None,
        validate: bool = True,
    ) -> Iterator[Observation]:
        """Yield the observations of steps ``0, stride, 2·stride, ...`` of ``demo``.

        Args:
            demo: the demo key.
            stride: step between yielded observations (>= 1). (default: ``1``)
            cameras: the cameras to read (default: all).
            validate: check each with :func:`validate_observation`. (default: ``True``)

        Returns:
            An iterator of :class:`Observation` (checks run before the first is yielded).

        Raises:
            ValueError: ``stride < 1``.
            DemoFileError: as :meth:`observation`.
        """
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        meta = self.episode_meta(demo)
        cams = self._check_readable(demo, meta, cameras)
        T = self.num_steps(demo)

        def generate() -> Iterator[Observation]:
            steps = range(0, T, stride)
            for first in range(0, len(steps), _READ_STEPS):
                group = list(steps[first : first + _READ_STEPS])
                # validated one by one as yielded: the steps before a bad one come out first
                for t, obs in zip(group, self._read_steps(demo, group, cams, meta, False)):
                    if validate:
                        validate_observation(obs, where=f"{self.path} {demo} step {t}")
                    yield obs

        return generate()

    def _step_index(self, demo: str, t: int, num_steps: int | None = None) -> int:
        T = self.num_steps(demo) if num_steps is None else num_steps
        if not isinstance(t, (int, np.integer)) or not -T <= t < T:
            raise IndexError(f"{self.path}: {demo} step {t} out of range (it has {T} steps)")
        return int(t) % T

    def _check_readable(
        self, demo: str, meta: EpisodeMeta, cameras: Sequence[str] | None
    ) -> tuple[str, ...]:
        obs = self._obs_group(demo)
        cams = self.cameras(demo) if cameras is None else tuple(cameras)
        if not cams:
            raise DemoFileError(
                f"{self.path}: {demo} has no camera (no 'obs/<camera>{c.OBS_RGB_SUFFIX}' key)"
            )
        for cam in cams:
            rgb_key = camera_keys(cam)["rgb"]
            if rgb_key not in obs:
                raise DemoFileError(f"{self.path}: {demo} has no '{c.HDF5_OBS}/{rgb_key}'")
        missing = [
            f"{c.HDF5_OBS}/{key}"
            for cam in cams
            for name, key in camera_keys(cam).items()
            if name != "rgb" and key not in obs
        ]
        if len(missing) == (len(_FIELDS) - 1) * len(cams):
            raise DemoFileError(
                f"{self.path}: {demo} has RGB only (missing {missing}), like RoboCasa's own "
                "files: depth, instance segmentation and camera matrices must be re-rendered "
                f"from '{c.HDF5_STATES}' (DemoReader.states) before building scene graphs"
            )
        if len(missing) == 1:
            raise DemoFileError(f"{self.path}: {demo} has no '{missing[0]}'")
        if missing:
            raise DemoFileError(f"{self.path}: {demo} has no {missing}")
        for key, value in (
            (c.EP_META_TASK, meta.task),
            (c.EP_META_RELEVANT, c.EP_META_RELEVANT in meta.raw),
            (c.EP_META_ID_TO_NAME, c.EP_META_ID_TO_NAME in meta.raw),
        ):
            if not value:
                raise DemoFileError(
                    f"{self.path}: {demo} '{c.HDF5_EP_META}' has no '{key}' (needed for "
                    "scene graphs; re-render from 'states' to recover instance names)"
                )
        return cams

    def _read_step(
        self,
        demo: str,
        t: int,
        cams: tuple[str, ...],
        meta: EpisodeMeta,
        validate: bool,
    ) -> Observation:
        return self._read_steps(demo, [t], cams, meta, validate)[0]

    @_h5_errors
    def _read_steps(
        self,
        demo: str,
        ts: list[int],
        cams: tuple[str, ...],
        meta: EpisodeMeta,
        validate: bool,
    ) -> list[Observation]:
        """Steps ``ts`` (in range): each dataset read once when they are consecutive (the
        usual case), else row by row."""
        if not ts:
            return []
        obs = self._obs_group(demo)
        # One contiguous slice for consecutive steps. h5py reads a strided slice of
        # chunked data about as slowly as the whole span, slower than the rows one by
        # one, so other steps are read row by row.
        consecutive = all(b - a == 1 for a, b in itertools.pairwise(ts))
        rows = slice(ts[0], ts[-1] + 1) if consecutive else None

        def read(key: str) -> list[np.ndarray]:
            ds = obs[key]
            name = f"{c.HDF5_OBS}/{key}"
            if rows is None:
                return [_read_dataset(self.path, demo, name, ds, t) for t in ts]
            return list(_read_dataset(self.path, demo, name, ds, rows))  # views, one per step

        fields = {cam: {name: read(camera_keys(cam)[name]) for name in _FIELDS} for cam in cams}
        proprio = read(c.OBS_PROPRIO) if c.OBS_PROPRIO in obs else None
        assert meta.task is not None
        out = []
        for i, t in enumerate(ts):
            frames = {
                cam: CameraFrame(**{name: arrays[i] for name, arrays in per_cam.items()})
                for cam, per_cam in fields.items()
            }
            result = Observation(
                cameras=frames,
                id_to_name=dict(meta.id_to_name),
                instruction=meta.instruction,
                task=meta.task,
                relevant=meta.relevant,
                proprio=None if proprio is None else proprio[i],
            )
            if validate:
                validate_observation(result, where=f"{self.path} {demo} step {t}")
            out.append(result)
        return out

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> DemoReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _parse_id_to_name(value: Any, where: str) -> dict[int, str]:
    key = f"'{c.HDF5_EP_META}' '{c.EP_META_ID_TO_NAME}'"
    if not isinstance(value, Mapping):
        raise DemoFileError(f'{where} {key} must be a JSON object {{"<id>": name}}')
    out: dict[int, str] = {}
    for k, name in value.items():
        try:
            i = int(k)
        except (TypeError, ValueError):
            raise DemoFileError(f"{where} {key} has a non-integer id {k!r}") from None
        if i <= 0:
            raise DemoFileError(f"{where} {key} ids must be > 0, got {k!r}")
        if not isinstance(name, str) or not name:
            raise DemoFileError(f"{where} {key}[{k!r}] must be a non-empty name, got {name!r}")
        out[i] = name
    return out
