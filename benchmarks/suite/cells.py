"""A cell of the suite: one (row, training seed) with its own directory.

``<root>/cells/<row>/seed<k>/`` holds:

- ``spec.json``: what the cell is (its ``lightning fit`` arguments, evaluation plan and the
  contents' digests of its config files) and its fingerprint;
- ``checkpoints/last.ckpt`` and ``fit.log``: the training (resumed with ``--ckpt_path last``);
- ``fit.done``: the training finished;
- ``wall.json``: seconds spent in each stage, summed over the cell's tries (a resumed cell
  reports the time of the tries before it too);
- ``rollouts.jsonl``: one record per evaluation episode (appended, resumed);
- ``metrics.json``: the cell's results; its presence marks the cell done;
- ``failed.json``: the reason a try failed (removed when a retry starts);
- ``running.json``: the process running it (pid and host), while it runs;
- ``fit.json``: the training process (pid, host, start time), while it runs: a cell process
  killed by a signal it cannot handle leaves its training running, and the next try stops
  it before starting its own.

A finished cell is never recomputed; a cell whose spec changed is refused
(:class:`CellConfigError`), never reused under another config.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "CONF",
    "REPO",
    "Cell",
    "CellConfigError",
    "CellSpec",
    "CellState",
    "atomic_write_json",
    "process_start",
    "read_json",
]

REPO = Path(__file__).resolve().parents[2]
CONF = REPO / "conf"

CellState = Literal["done", "running", "failed", "missing"]

SPEC, DONE, FAILED, RUNNING, FIT_DONE, FIT_PROCESS, WALL, COMMITS = (
    "spec.json",
    "metrics.json",
    "failed.json",
    "running.json",
    "fit.done",
    "fit.json",
    "wall.json",
    "commits.json",
)


class CellConfigError(ValueError):
    """A cell directory was made under another config than the one asked for now."""


def atomic_write_json(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and a rename, so a kill
    leaves the old file or the new one, never half of one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_json(path: Path) -> Any:
    """The JSON in ``path``.

    Raises:
        ValueError: the file is not valid JSON (the message names it).
    """
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None


@dataclass(frozen=True)
class CellSpec:
    """What a cell runs.

    Attributes:
        profile: the profile's name.
        row: the row's name.
        seed: the training seed.
        fit_args: the ``lightning fit`` arguments (config paths relative to the repository).
        configs: config path → SHA-256 of its contents when the spec was made.
        tasks: evaluation tasks.
        eval_seeds: evaluation seeds (the same for every row).
        distractor_seeds: distractor count → the evaluation seeds run with that count
            (``{0: all seeds}`` plus, for rows of a distractor experiment, the 3-9 setting).
        eval_workers: rollout processes.
        timeout: seconds the cell may take.
        predicted: derived row → the evaluation seeds its checkpoint also runs with the
            segmenter's scene graphs (no distractors; ``rollouts_predicted.jsonl``): the
            rows whose :attr:`~benchmarks.suite.profiles.Row.evaluated_from` is this
            cell's row. (default: none)
        grad_cam: the evaluation records Grad-CAM summaries (image rows). (default:
            ``False``)
        horizons: control steps per episode by family or task id, over the environments'
            defaults. (default: none, the defaults)
    """

    profile: str
    row: str
    seed: int
    fit_args: tuple[str, ...]
    configs: dict[str, str]
    tasks: tuple[str, ...]
    eval_seeds: tuple[int, ...]
    distractor_seeds: dict[int, tuple[int, ...]]
    eval_workers: int
    timeout: float
    predicted: dict[str, tuple[int, ...]] = field(default_factory=dict)
    grad_cam: bool = False
    horizons: dict[str, int] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.row}/seed{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["fit_args"] = list(self.fit_args)
        d["tasks"] = list(self.tasks)
        d["eval_seeds"] = list(self.eval_seeds)
        d["distractor_seeds"] = {str(k): list(v) for k, v in self.distractor_seeds.items()}
        if self.predicted:
            d["predicted"] = {k: list(v) for k, v in self.predicted.items()}
        else:  # absent: the specs (and fingerprints) of cells without it stay as they were
            del d["predicted"]
        if not self.grad_cam:  # likewise
            del d["grad_cam"]
        if not self.horizons:  # likewise
            del d["horizons"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CellSpec:
        try:
            return cls(
                profile=str(d["profile"]),
                row=str(d["row"]),
                seed=int(d["seed"]),
                fit_args=tuple(str(a) for a in d["fit_args"]),
                configs={str(k): str(v) for k, v in d["configs"].items()},
                tasks=tuple(str(t) for t in d["tasks"]),
                eval_seeds=tuple(int(s) for s in d["eval_seeds"]),
                distractor_seeds={
                    int(k): tuple(int(s) for s in v) for k, v in d["distractor_seeds"].items()
                },
                eval_workers=int(d["eval_workers"]),
                timeout=float(d["timeout"]),
                predicted={
                    str(k): tuple(int(s) for s in v) for k, v in d.get("predicted", {}).items()
                },
                grad_cam=bool(d.get("grad_cam", False)),
                horizons={str(k): int(v) for k, v in d.get("horizons", {}).items()},
            )
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"not a cell spec: {type(err).__name__}: {err}") from None

    def fingerprint(self) -> str:
        """SHA-256 over everything that changes the cell's result (not its timeout)."""
        d = self.to_dict()
        d.pop("timeout")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def config_digests(paths: list[str]) -> dict[str, str]:
    """Config path (relative to the repository) → SHA-256 of the file's contents.

    Raises:
        FileNotFoundError: a config file is missing (the message names it).
    """
    out = {}
    for rel in paths:
        path = REPO / rel
        if not path.is_file():
            raise FileNotFoundError(f"config file {rel} (of the suite's rows) does not exist")
        out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    return out


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def process_start(pid: int) -> str | None:
    """The start time of the live process ``pid`` (clock ticks after boot, from Linux's
    ``/proc``; ``""`` on a system without it), or ``None`` where it has ended (a zombie
    included). A process id is reused; a process id and its start time are not."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        if Path("/proc/self/stat").exists():
            return None
        return "" if _pid_alive(pid) else None
    except OSError:
        return None
    # the command name (field 2) is in parentheses and may hold spaces
    state, *fields = stat.rsplit(")", 1)[1].split()
    return None if state in ("Z", "X") else fields[18]  # field 22, starttime


class Cell:
    """A cell's directory and its state.

    Args:
        root: the profile's run directory (``runs/suite/<profile>``).
        spec: what the cell runs.
    """

    def __init__(self, root: Path, spec: CellSpec) -> None:
        self.root = Path(root).resolve()
        self.spec = spec
        self.dir = self.root / "cells" / spec.row / f"seed{spec.seed}"

    @property
    def name(self) -> str:
        return self.spec.name

    def path(self, name: str) -> Path:
        return self.dir / name

    # -- state ------------------------------------------------------------------------------
    def stored_spec(self) -> CellSpec | None:
        """The spec the directory was made with (``None`` for a new cell).

        Raises:
            ValueError: ``spec.json`` is unreadable (the message names it).
        """
        path = self.path(SPEC)
        if not path.exists():
            return None
        try:
            return CellSpec.from_dict(read_json(path))
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None

    def check_spec(self) -> None:
        """Refuse a directory made under another spec.

        Raises:
            CellConfigError: the stored spec differs; the message names the cell, the
                differing fields and what to do.
        """
        stored = self.stored_spec()
        if stored is None or stored.fingerprint() == self.spec.fingerprint():
            return
        old, new = stored.to_dict(), self.spec.to_dict()
        changed = sorted(k for k in new if k != "timeout" and old.get(k) != new.get(k))
        detail = []
        for key in changed:
            if key == "configs":
                files = sorted(
                    f for f in set(old[key]) | set(new[key]) if old[key].get(f) != new[key].get(f)
                )
                detail.append(f"configs changed: {files}")
            elif key == "fit_args":
                a, b = set(old[key]), set(new[key])
                detail.append(f"fit_args: -{sorted(a - b)} +{sorted(b - a)}")
            else:
                detail.append(f"{key}: {old.get(key)!r} -> {new.get(key)!r}")
        raise CellConfigError(
            f"cell {self.name} in {self.dir} was made with another config "
            f"({'; '.join(detail)}); its results do not answer the current one. Delete the "
            "directory to recompute it, or check out the commit that made it."
        )

    def state(self) -> CellState:
        """``done``, ``running`` (a live process holds it), ``failed`` or ``missing``."""
        if self.path(DONE).exists():
            return "done"
        running = self.running()
        if running is not None:
            return "running"
        if self.path(FAILED).exists():
            return "failed"
        return "missing"

    def running(self) -> dict[str, Any] | None:
        """The live process running this cell, or ``None`` (a stale record is ignored)."""
        path = self.path(RUNNING)
        if not path.exists():
            return None
        try:
            info = read_json(path)
            pid, host = int(info["pid"]), str(info["host"])
        except (ValueError, KeyError, TypeError):
            return None
        if host != socket.gethostname():
            return info  # another machine's job: trusted until it ends
        return info if _pid_alive(pid) else None

    def failure(self) -> dict[str, Any] | None:
        path = self.path(FAILED)
        return read_json(path) if path.exists() else None

    def metrics(self) -> dict[str, Any]:
        """The finished cell's ``metrics.json``.

        Raises:
            FileNotFoundError: the cell is not done.
        """
        path = self.path(DONE)
        if not path.exists():
            raise FileNotFoundError(f"cell {self.name}: {path} does not exist (not done)")
        return dict(read_json(path))

    # -- transitions ------------------------------------------------------------------------
    def claim(self) -> None:
        """Write the spec (new cell) and mark the cell running; drop an old failure.

        Raises:
            CellConfigError: see :meth:`check_spec`.
            RuntimeError: another live process runs the cell.
        """
        self.check_spec()
        other = self.running()
        if other is not None and int(other.get("pid", -1)) != os.getpid():
            raise RuntimeError(
                f"cell {self.name} is running in process {other.get('pid')} on "
                f"{other.get('host')} (since {other.get('started')}); {self.path(RUNNING)}"
            )
        self.dir.mkdir(parents=True, exist_ok=True)
        if not self.path(SPEC).exists():
            atomic_write_json(
                self.path(SPEC), {**self.spec.to_dict(), "fingerprint": self.spec.fingerprint()}
            )
        self.path(FAILED).unlink(missing_ok=True)
        atomic_write_json(
            self.path(RUNNING),
            {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()},
        )

    def release(self) -> None:
        self.path(RUNNING).unlink(missing_ok=True)

    def fail(self, stage: str, reason: str) -> None:
        """Record a failed try (the suite goes on; ``run`` retries it)."""
        atomic_write_json(
            self.path(FAILED), {"stage": stage, "reason": reason, "time": time.time()}
        )

    def __repr__(self) -> str:
        return f"Cell({self.name!r}, state={self.state()!r}, dir={str(self.dir)!r})"
