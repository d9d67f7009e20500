"""Job and initializer functions for the worker-pool tests (spawned workers import them by
name). Standard library only, so that a worker starts in a fraction of a second. Nothing
here is a test."""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: What :func:`init` stored in this worker.
STATE: dict[str, Any] = {}


def init(value: Any) -> None:
    STATE["value"] = value


def init_raises(message: str) -> None:
    raise OSError(message)


def init_exits(code: int) -> None:
    os._exit(code)


def init_hangs(seconds: float) -> None:
    time.sleep(seconds)


def square(x: int) -> int:
    return x * x


def state_and_job(x: int) -> tuple[Any, int]:
    """What the initializer stored, and the job."""
    return STATE.get("value"), x


def size_of_state(_: object) -> int:
    return len(STATE["value"])


def pid_and_key(job: tuple[str, int]) -> tuple[int, str, int]:
    return os.getpid(), job[0], job[1]


def threads(_: object) -> str | None:
    return os.environ.get("OMP_NUM_THREADS")


class UnpicklableError(Exception):
    """An exception that does not pickle (it holds a lambda)."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.handle = lambda: None


def raises(x: int) -> int:
    """Raises ``ValueError`` for odd ``x``, an unpicklable exception for ``x == 4``."""
    if x == 4:
        raise UnpicklableError("cannot travel")
    if x % 2:
        raise ValueError(f"odd job {x}")
    return x


def counted_raise(marker_dir: str) -> None:
    """Raises after leaving one marker file per call."""
    d = Path(marker_dir)
    (d / f"call_{len(list(d.iterdir()))}").touch()
    raise RuntimeError("always fails")


def _attempt(marker_dir: str) -> int:
    """Which call of this job this is (0, 1, ...), counted with marker files."""
    d = Path(marker_dir)
    n = len(list(d.iterdir()))
    (d / f"attempt_{n}").touch()
    return n


def die(job: tuple[str, str, int]) -> str:
    """``(marker_dir, how, times)``: on its first ``times`` calls the worker dies ``how``
    (``"sigkill"`` or ``"exit3"``); then it returns ``"survived"``."""
    marker_dir, how, times = job
    if _attempt(marker_dir) < times:
        if how == "sigkill":
            os.kill(os.getpid(), signal.SIGKILL)
        os._exit(3)
    return "survived"


def hang_or_square(x: int) -> int:
    """Hangs (sleeps for a minute) for ``x < 0``."""
    if x < 0:
        time.sleep(60)
    return x * x


def echo_bytes(payload: bytes) -> bytes:
    """A large result: the payload four times."""
    return payload * 4


def sleep_and_record(job: tuple[str, float]) -> int:
    """Writes this worker's pid into ``marker_dir``, then sleeps ``seconds``."""
    marker_dir, seconds = job
    (Path(marker_dir) / f"pid_{os.getpid()}").touch()
    time.sleep(seconds)
    return os.getpid()


def fork_then_die(marker_dir: str) -> str:
    """On its first call: fork a grandchild that keeps every descriptor of the worker open
    (its socket and its exit sentinel) and sleeps, then SIGKILL the worker. The
    grandchild's pid is left in ``marker_dir`` for the test to end it."""
    d = Path(marker_dir)
    if _attempt(marker_dir) == 0:
        pid = os.fork()
        if pid == 0:  # the grandchild
            time.sleep(30)
            os._exit(0)
        (d / f"grandchild_{pid}").touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return "survived"


# --- stand-ins for the collector's and the cache builder's worker functions ---------------


def noop_init(*_: object) -> None:
    """Replaces a caller's initializer (which would import torch or robosuite)."""


@dataclass(frozen=True)
class Slot:
    """A demo slot as the collector's pool sees it (``task`` is its affinity key)."""

    task: str
    episode: int


def slot_or_die(job: Slot) -> tuple[str, int]:
    """SIGKILLs its worker on episode 1 (every attempt), else echoes the slot."""
    if job.episode == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    return job.task, job.episode


def demo_or_die(item: tuple[str, Any]) -> list[Any]:
    """SIGKILLs its worker on ``demo_1`` (every attempt), else no samples."""
    if item[0] == "demo_1":
        os.kill(os.getpid(), signal.SIGKILL)
    return []
