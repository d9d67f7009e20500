"""One pool of spawned worker processes for the package's parallel jobs (demo collection,
the scene-graph cache build, rollouts).

>>> with WorkerPool(2, initializer=setup, initargs=(settings,), timeout=600) as pool:
...     for out in pool.run(work, jobs, key=lambda job: job.task):      # doctest: +SKIP
...         if out.ok:
...             keep(out.index, out.result)
...         else:
...             handle(out.job, out.error)

``work`` and ``setup`` are module-level functions (workers import them by name); jobs,
``initargs`` and results are pickled. Outcomes come back as the jobs finish, each with the
job, its index in ``jobs`` and the result or the failure. The parent does all the writing
(files, records): a worker only computes, so killing one never leaves a file half-written.

How the pool never waits forever:

- Workers are ``spawn`` ed (the parent may hold OpenMP threads and a GL context, which a
  fork would copy broken) and die with the parent (:func:`~sir_pyg.processes.die_with_parent`).
- The initializer and its arguments go over the worker's own socket after the spawn, not
  as ``Process`` arguments: spawn writes those into a pipe while the parent itself still
  holds the pipe's read end, so megabytes of arguments (a checkpoint) to a child that dies
  while starting blocked the parent forever.
- The parent's ends of the sockets are non-blocking: it reads whatever has arrived and
  assembles messages from the pieces, and buffers what it sends, so it never blocks on a
  single worker (a worker stuck, or dead with its socket held open, mid-message; a worker
  writing a large result while the parent sends another one a job).
- Every wait has a deadline: ``select`` wakes at the nearest job or start-up deadline and at
  least every :data:`LIVENESS_INTERVAL_S` to ask the kernel whether each worker still lives
  (``waitpid``). The exit sentinel and the socket alone can miss a death: a process the
  worker forked keeps both open after the worker is gone.
- A worker that crashes (a signal), exits, or runs a job past ``timeout`` is killed if
  needed and replaced; its job is run again once (``retries``), then reported as failed
  with the reasons. An exception raised by the job function is the job's outcome (with the
  worker's traceback), not a crash: it is not retried.
- Ctrl-C, an exception or an abandoned iterator in the parent kills the workers at once
  and joins them (with a deadline); a normal :meth:`WorkerPool.close` asks idle workers to
  exit. Workers ignore ``SIGINT`` (a terminal's Ctrl-C reaches the whole process group):
  the parent decides when they stop.

Running jobs in the calling process (``workers=1`` or ``0`` in the callers) is the callers'
path, not this pool's.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import selectors
import signal
import socket
import struct
import sys
import time
import traceback
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from sir_pyg.processes import die_with_parent

__all__ = [
    "DEFAULT_STARTUP_TIMEOUT_S",
    "LIVENESS_INTERVAL_S",
    "MAX_STARTUP_FAILURES",
    "JobError",
    "Outcome",
    "RemoteTraceback",
    "WorkerCrashError",
    "WorkerPool",
    "WorkerStartupError",
    "available_cores",
    "death_reason",
]

J = TypeVar("J")
R = TypeVar("R")

#: Seconds a worker may take from its spawn until its initializer has returned. Spawning
#: re-imports the parent's ``__main__`` and the job modules (torch, robosuite: several
#: seconds each on a loaded 2-core machine), then the initializer runs (loading a
#: checkpoint, making an environment): minutes at worst, never five.
DEFAULT_STARTUP_TIMEOUT_S = 300.0
#: How often a worker may die before it runs a job (while starting) before the pool gives
#: up: a worker that cannot start fails the same way every time.
MAX_STARTUP_FAILURES = 3
#: Longest sleep of the parent between checks that its workers are alive.
LIVENESS_INTERVAL_S = 0.5
#: Seconds to wait for a worker to exit once told to (or killed) before moving on.
_JOIN_TIMEOUT_S = 5.0
#: Bytes read from one worker before the others' sockets are looked at again.
_READ_BUDGET = 16 << 20

# Message kinds. Parent -> worker:
_INIT, _JOB, _EXIT = 1, 2, 3
# worker -> parent:
_READY, _INIT_FAILED, _RESULT, _RAISED = 11, 12, 13, 14
#: Every message is this header (payload length, kind, job index or -1), then the payload.
_HEADER = struct.Struct("!QBq")


# --- what the caller gets --------------------------------------------------------------------


class RemoteTraceback(Exception):  # noqa: N818 - a traceback carrier, not an error
    """The worker's traceback text, set as the ``__cause__`` of a job's exception so that
    raising the exception in the parent shows where it came from."""

    def __init__(self, text: str) -> None:
        super().__init__(text)
        self.text = text

    def __str__(self) -> str:
        return f'\n"""\n{self.text}"""'


class JobError(RuntimeError):
    """A job's exception that could not be sent to the parent as itself (it does not
    pickle, or its class does not load there): its type name and message."""


class WorkerCrashError(RuntimeError):
    """A job whose worker died (or was killed on the job's timeout) on every attempt.

    Attributes:
        reasons: one per attempt, e.g. ``"killed by signal SIGKILL"``, ``"exit code 3"``,
            ``"timed out after 30 s"``.
    """

    def __init__(self, reasons: Sequence[str]) -> None:
        self.reasons = tuple(reasons)
        super().__init__(
            f"worker process died {_times(len(self.reasons))} ({'; '.join(self.reasons)})"
        )

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.reasons,))


class WorkerStartupError(RuntimeError):
    """Workers could not start: the initializer raised (:attr:`traceback` is its traceback
    text), or workers died or hung while starting more than ``max_startup_failures`` times
    (:attr:`reasons` says how, each time)."""

    def __init__(
        self, message: str, traceback: str | None = None, reasons: Sequence[str] = ()
    ) -> None:
        super().__init__(message)
        self.traceback = traceback
        self.reasons = tuple(reasons)


@dataclass(frozen=True, repr=False)
class Outcome(Generic[J, R]):
    """How one job ended.

    Attributes:
        index: the job's position in the ``jobs`` given to :meth:`WorkerPool.run`.
        job: the job.
        result: what the job function returned (``None`` on failure).
        error: ``None`` on success; else the job function's exception (its
            ``__cause__`` a :class:`RemoteTraceback`), a :class:`JobError` when that
            exception could not be sent, or a :class:`WorkerCrashError`.
        traceback: the job's traceback text when the job function raised.
        crashes: how the worker died on each attempt that it did not survive (also on a
            job that succeeded at its retry).
        seconds: wall time of the last attempt, from sending the job to its outcome.
    """

    index: int
    job: J
    result: R | None = None
    error: BaseException | None = None
    traceback: str | None = None
    crashes: tuple[str, ...] = ()
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """Whether the job function returned."""
        return self.error is None

    @property
    def crashed(self) -> bool:
        """Whether the job failed because its worker died (or hung) on every attempt."""
        return isinstance(self.error, WorkerCrashError)

    @property
    def failure(self) -> str | None:
        """``None`` on success, else one line: ``"<Type>: <message>"`` of the job's
        exception, or the crash (``"worker process died twice (exit code 3; ...)"``)."""
        if self.error is None:
            return None
        if isinstance(self.error, WorkerCrashError | JobError):
            return str(self.error)
        return f"{type(self.error).__name__}: {self.error}"

    def unwrap(self) -> R:
        """The result; raises :attr:`error` when the job failed."""
        if self.error is not None:
            raise self.error
        return self.result  # type: ignore[return-value]

    def __repr__(self) -> str:
        state = "ok" if self.ok else f"failed: {self.failure}"
        return f"Outcome(index={self.index}, job={self.job!r}, {state})"


def death_reason(exitcode: int | None) -> str:
    """How a process ended, from its exit code: ``"killed by signal SIGKILL"``,
    ``"exit code 3"``."""
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exit code {exitcode}"


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, else the machine's count)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def _times(n: int) -> str:
    return {1: "once", 2: "twice"}.get(n, f"{n} times")


# --- the worker side -------------------------------------------------------------------------

_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _send(sock: socket.socket, kind: int, index: int, payload: bytes = b"") -> None:
    sock.sendall(_HEADER.pack(len(payload), kind, index))
    if payload:
        sock.sendall(payload)


def _recv_exactly(sock: socket.socket, n: int) -> bytearray | None:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = sock.recv_into(view[got:])
        if k == 0:
            return None
        got += k
    return buf


def _recv(sock: socket.socket) -> tuple[int, int, bytearray] | None:
    """The next message, or ``None`` when the parent has gone."""
    head = _recv_exactly(sock, _HEADER.size)
    if head is None:
        return None
    size, kind, index = _HEADER.unpack(head)
    body = _recv_exactly(sock, size) if size else bytearray()
    return None if body is None else (kind, index, body)


def _set_threads(threads: int | None, force: bool) -> None:
    """Give the math libraries (and torch, once imported) ``threads`` threads."""
    if threads is None:
        return
    for var in _THREAD_VARS:
        if force:
            os.environ[var] = str(threads)
        else:
            os.environ.setdefault(var, str(threads))
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)


def _pickled_error(err: BaseException, text: str) -> bytes:
    """``(traceback text, type name, message, pickled exception or None)``: the parent can
    read the first three even when the exception itself does not load there."""
    name = type(err).__name__
    try:
        message = str(err)
    except Exception:  # a broken __str__ must not lose the traceback
        message = "<unprintable message>"
    try:
        raw: bytes | None = pickle.dumps(err, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:
        raw = None
    return pickle.dumps((text, name, message, raw), protocol=pickle.HIGHEST_PROTOCOL)


def _worker_main(sock: socket.socket, parent: int, threads: int | None, force: bool) -> None:
    """Body of a worker: die with ``parent``, run the initializer it sends, then its jobs
    one at a time until told to exit or the parent goes away."""
    die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sock.setblocking(True)
    _set_threads(threads, force)
    try:
        first = _recv(sock)
        if first is None or first[0] != _INIT:
            return
        try:
            initializer, initargs = pickle.loads(first[2])
            del first
            if initializer is not None:
                initializer(*initargs)
            _set_threads(threads, force)  # the initializer may have imported torch
        except Exception:
            _send(sock, _INIT_FAILED, -1, pickle.dumps(traceback.format_exc()))
            return
        _send(sock, _READY, -1)
        while (message := _recv(sock)) is not None:
            kind, index, payload = message
            if kind != _JOB:
                return
            try:
                fn, job = pickle.loads(payload)
                del payload, message
                result = fn(job)
                del job
                out = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
                del result
            except Exception as err:
                _send(sock, _RAISED, index, _pickled_error(err, traceback.format_exc()))
                continue
            _send(sock, _RESULT, index, out)
            del out
    except OSError:  # the parent closed its end (it is exiting or killed us): just stop
        return


# --- the parent side -------------------------------------------------------------------------


class _Reader:
    """Assembles messages from whatever bytes a non-blocking socket has."""

    def __init__(self) -> None:
        self._head = bytearray(_HEADER.size)
        self._got = 0
        self._body: bytearray | None = None
        self._kind = self._index = 0

    def read(self, sock: socket.socket) -> tuple[list[tuple[int, int, bytearray]], bool, int]:
        """``(complete messages, end of file, bytes read)``; stops when nothing more has
        arrived or after :data:`_READ_BUDGET` bytes."""
        messages: list[tuple[int, int, bytearray]] = []
        total = 0
        while total < _READ_BUDGET:
            if self._body is None:
                buf, size = self._head, _HEADER.size
            else:
                buf, size = self._body, len(self._body)
            try:
                n = sock.recv_into(memoryview(buf)[self._got :], size - self._got)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # reset by a dying peer
                return messages, True, total
            if n == 0:
                return messages, True, total
            total += n
            self._got += n
            if self._got < size:
                continue
            self._got = 0
            if self._body is None:
                length, self._kind, self._index = _HEADER.unpack(self._head)
                if length:
                    self._body = bytearray(length)
                    continue
                messages.append((self._kind, self._index, bytearray()))
            else:
                messages.append((self._kind, self._index, self._body))
                self._body = None
        return messages, False, total


@dataclass(eq=False)
class _Worker:
    proc: Any
    sock: socket.socket
    deadline: float  # start-up deadline, then the running job's (inf: none)
    reader: _Reader = field(default_factory=_Reader)
    outbox: list[memoryview] = field(default_factory=list)
    ready: bool = False
    index: int | None = None  # the job it runs
    sent_at: float = 0.0
    replying: bool = False  # its job's result has started to arrive
    key: Any = None  # affinity key of its last job
    has_key: bool = False
    gone: bool = False  # it died, or is to be killed and reaped
    why: str | None = None  # why, when not its exit code (a timeout)


_NO_DEADLINE = float("inf")


class WorkerPool:
    """Spawned worker processes that run a module-level function on picklable jobs.

    Args:
        workers: worker processes (at most one per job of a run are started).
        initializer: module-level function each worker calls once with ``initargs``
            before its first job (its state for the jobs: a global of its module). An
            exception raised there fails the run with :class:`WorkerStartupError`.
            (default: :obj:`None`)
        initargs: arguments of ``initializer``, pickled once here and sent to every
            worker over its socket. (default: ``()``)
        timeout: seconds a job may run before its worker is killed and the job counts as
            crashed (``None``: no limit). Callers set it generously: it catches hangs, it
            is not a budget. (default: :obj:`None`)
        retries: times a job whose worker died is run again before it is reported as a
            :class:`WorkerCrashError`. (default: ``1``)
        threads: math-library (and torch) threads per worker; forced, even over
            ``OMP_NUM_THREADS``. ``None``: :func:`available_cores` ``// workers`` unless
            ``OMP_NUM_THREADS`` is set, which the workers then inherit. (default: :obj:`None`)
        startup_timeout: seconds a worker may take from its spawn until its initializer
            has returned. (default: :data:`DEFAULT_STARTUP_TIMEOUT_S`)
        max_startup_failures: deaths (or start-up timeouts) of workers before their first
            job that are tolerated; one more raises :class:`WorkerStartupError`.
            (default: :data:`MAX_STARTUP_FAILURES`)
        name: what the workers do, in process names and messages (``"collection"``).
            (default: ``"pool"``)
        job_name: one job, in the start-up error (``"an episode"``). (default: ``"a job"``)

    Raises:
        ValueError: ``workers`` < 1, or a negative ``retries`` or timeout.
        TypeError: ``initializer`` or ``initargs`` cannot be pickled.

    Use it as a context manager: leaving the block normally closes the pool (idle workers
    are asked to exit), leaving it on an exception kills the workers at once.
    """

    def __init__(
        self,
        workers: int,
        initializer: Callable[..., object] | None = None,
        initargs: Sequence[Any] = (),
        *,
        timeout: float | None = None,
        retries: int = 1,
        threads: int | None = None,
        startup_timeout: float | None = DEFAULT_STARTUP_TIMEOUT_S,
        max_startup_failures: int = MAX_STARTUP_FAILURES,
        name: str = "pool",
        job_name: str = "a job",
    ) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        for what, value in (("timeout", timeout), ("startup_timeout", startup_timeout)):
            if value is not None and not value > 0:
                raise ValueError(f"{what} must be > 0 seconds or None, got {value!r}")
        if retries < 0 or max_startup_failures < 0:
            raise ValueError(
                f"retries and max_startup_failures must be >= 0, got {retries} and "
                f"{max_startup_failures}"
            )
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1 or None, got {threads!r}")
        try:
            self._init_payload = pickle.dumps(
                (initializer, tuple(initargs)), protocol=pickle.HIGHEST_PROTOCOL
            )
        except Exception as err:
            raise TypeError(
                f"the initializer {initializer!r} and its arguments must be picklable to "
                f"reach spawned workers: {err}"
            ) from err
        self.workers = workers
        self.timeout = timeout
        self.retries = retries
        self.threads = threads
        self.startup_timeout = startup_timeout
        self.max_startup_failures = max_startup_failures
        self.name = name
        self.job_name = job_name
        #: Workers that died (or hung) before their first job, over the pool's life.
        self.startup_failures = 0
        self._ctx = mp.get_context("spawn")
        self._selector = selectors.DefaultSelector()
        self._live: list[_Worker] = []
        self._spawned = 0
        self._worker_threads: int | None = None
        self._running = False
        self._closed = False
        self._last_liveness = 0.0

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(workers={self.workers}, name={self.name!r}, "
            f"timeout={self.timeout}, retries={self.retries}, live={len(self._live)})"
        )

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate()

    # --- the run --------------------------------------------------------------------------

    def run(
        self,
        fn: Callable[[J], R],
        jobs: Iterable[J],
        key: Callable[[J], Hashable] | None = None,
    ) -> Iterator[Outcome[J, R]]:
        """Run ``fn(job)`` for every job in the workers; one :class:`Outcome` per job, in
        the order the jobs finish.

        Args:
            fn: module-level function of one job (pickled by name).
            jobs: picklable jobs.
            key: affinity: a free worker takes the first waiting job whose ``key`` equals
                that of its previous job (it can reuse what it set up for it, e.g. an
                environment), else the first waiting job. (default: :obj:`None`)

        Raises:
            WorkerStartupError: the initializer raised, or workers kept dying or hanging
                while starting (from the iterator).
            RuntimeError: the pool is closed or already running.

        Abandoning the iterator (or an exception while it is suspended, once it is closed)
        kills the workers; a finished run leaves them idle for the next run.
        """
        if self._closed:
            raise RuntimeError(f"{self!r} is closed")
        if self._running:
            raise RuntimeError(f"{self!r} is already running jobs: one run at a time")
        todo = list(jobs)
        keys = [key(job) for job in todo] if key is not None else None
        self._running = True
        return self._run(fn, todo, keys)

    def _run(
        self, fn: Callable[[J], R], jobs: list[J], keys: list[Hashable] | None
    ) -> Iterator[Outcome[J, R]]:
        pending = list(range(len(jobs)))
        crashes: dict[int, list[str]] = {}
        done: list[Outcome[J, R]] = []
        left = len(jobs)
        if self._worker_threads is None and jobs:
            if self.threads is not None:
                self._worker_threads = self.threads
            elif "OMP_NUM_THREADS" not in os.environ:
                self._worker_threads = max(1, available_cores() // min(self.workers, len(jobs)))
        try:
            while left:
                now = time.monotonic()
                for w in list(self._live):
                    if not w.gone and now > w.deadline and not w.replying:
                        # what arrived while the caller held an outcome counts first
                        for _, kind, sent, payload in self._read(w):
                            self._receive(w, kind, sent, payload, jobs, crashes, done)
                    if not w.gone and now > w.deadline and not w.replying:
                        limit = self.timeout if w.ready else self.startup_timeout
                        what = "timed out after" if w.ready else "did not start within"
                        w.gone, w.why = True, f"{what} {limit:g} s"
                        self._kill(w)
                    if w.gone:
                        self._bury(w, jobs, pending, crashes, done)
                busy = sum(w.index is not None for w in self._live)
                while len(self._live) < min(self.workers, len(pending) + busy):
                    self._spawn()
                self._dispatch(fn, jobs, keys, pending, done)
                if done:  # the workers already have their next jobs while these are used
                    batch, done = done, []
                    for out in batch:
                        left -= 1
                        yield out
                    continue
                for w, kind, index, payload in self._wait():
                    self._receive(w, kind, index, payload, jobs, crashes, done)
        except BaseException:  # Ctrl-C, an error, an abandoned iterator: stop everything
            self.terminate()
            raise
        finally:
            self._running = False

    def _dispatch(
        self,
        fn: Callable[[J], R],
        jobs: list[J],
        keys: list[Hashable] | None,
        pending: list[int],
        done: list[Outcome[J, R]],
    ) -> None:
        """Give every free worker a job (its outbox takes it; the socket as it can)."""
        for w in self._live:
            while w.ready and w.index is None and not w.gone and pending:
                i = self._pick(pending, keys, w)
                try:
                    payload = pickle.dumps((fn, jobs[i]), protocol=pickle.HIGHEST_PROTOCOL)
                except Exception as err:  # this job cannot reach a worker: that is its outcome
                    done.append(Outcome(i, jobs[i], error=err, traceback=traceback.format_exc()))
                    continue
                w.index, w.replying = i, False
                w.sent_at = time.monotonic()
                w.deadline = w.sent_at + self.timeout if self.timeout else _NO_DEADLINE
                if keys is not None:
                    w.key, w.has_key = keys[i], True
                self._queue(w, _JOB, i, payload)

    @staticmethod
    def _pick(pending: list[int], keys: list[Hashable] | None, w: _Worker) -> int:
        if keys is not None and w.has_key:
            for pos, i in enumerate(pending):
                if keys[i] == w.key:
                    return pending.pop(pos)
        return pending.pop(0)

    def _wait(self) -> list[tuple[_Worker, int, int, bytearray]]:
        """Sleep until a socket or sentinel is ready, the nearest deadline or the next
        liveness check; send what the sockets take, return the messages that arrived and
        mark the workers found dead."""
        now = time.monotonic()
        nearest = min((w.deadline for w in self._live if not w.replying), default=_NO_DEADLINE)
        wait = max(0.0, min(nearest - now, LIVENESS_INTERVAL_S))
        messages: list[tuple[_Worker, int, int, bytearray]] = []
        for sel_key, mask in self._selector.select(wait):
            kind, w = sel_key.data
            if w.gone:
                continue
            if kind == "sentinel":
                w.gone = True  # it exited; what it sent before is read when it is buried
                continue
            if mask & selectors.EVENT_WRITE:
                self._flush(w)
            if mask & selectors.EVENT_READ:
                messages += self._read(w)
        if time.monotonic() - self._last_liveness >= LIVENESS_INTERVAL_S:
            # The sentinel and the socket miss a death when a process the worker forked
            # holds them open: ask the kernel (waitpid) too.
            self._last_liveness = time.monotonic()
            for w in self._live:
                if not w.gone and w.proc.exitcode is not None:
                    w.gone = True
        return messages

    def _read(self, w: _Worker) -> list[tuple[_Worker, int, int, bytearray]]:
        messages, eof, got = w.reader.read(w.sock)
        if got and w.index is not None:
            w.replying = True  # the job is done: its result is on the way
        if eof:
            w.gone = True
        return [(w, kind, index, payload) for kind, index, payload in messages]

    def _receive(
        self,
        w: _Worker,
        kind: int,
        index: int,
        payload: bytearray,
        jobs: list[J],
        crashes: dict[int, list[str]],
        done: list[Outcome[J, R]],
    ) -> None:
        if kind == _READY:
            w.ready, w.deadline = True, _NO_DEADLINE
            return
        if kind == _INIT_FAILED:
            text = pickle.loads(payload)
            raise WorkerStartupError(f"{self.name} worker start-up failed:\n{text}", traceback=text)
        if kind not in (_RESULT, _RAISED) or index != w.index:
            return
        i, job = index, jobs[index]
        seconds = time.monotonic() - w.sent_at
        w.index, w.replying, w.deadline = None, False, _NO_DEADLINE
        seen = tuple(crashes.get(i, ()))
        if kind == _RESULT:
            try:
                result = pickle.loads(payload)
            except Exception as bad:  # e.g. its class does not import here
                text = traceback.format_exc()
                done.append(
                    Outcome(i, job, error=bad, traceback=text, crashes=seen, seconds=seconds)
                )
                return
            done.append(Outcome(i, job, result=result, crashes=seen, seconds=seconds))
            return
        text, name, message, raw = pickle.loads(payload)
        error: BaseException = JobError(f"{name}: {message}")
        if raw is not None:
            with contextlib.suppress(Exception):  # its class may not load here
                error = pickle.loads(raw)
        error.__cause__ = RemoteTraceback(text)
        done.append(Outcome(i, job, error=error, traceback=text, crashes=seen, seconds=seconds))

    def _queue(self, w: _Worker, kind: int, index: int, payload: bytes = b"") -> None:
        w.outbox.append(memoryview(_HEADER.pack(len(payload), kind, index)))
        if payload:
            w.outbox.append(memoryview(payload))
        self._flush(w)

    def _flush(self, w: _Worker) -> None:
        """Send what the socket takes now; ask to be woken when it takes the rest."""
        try:
            while w.outbox:
                n = w.sock.send(w.outbox[0])
                if n == len(w.outbox[0]):
                    w.outbox.pop(0)
                else:
                    w.outbox[0] = w.outbox[0][n:]
                    break
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:  # it died (or is dying) with the message unsent
            w.gone = True
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if w.outbox else 0)
        with contextlib.suppress(KeyError, ValueError):
            self._selector.modify(w.sock, events, ("sock", w))

    # --- worker life ------------------------------------------------------------------------

    def _spawn(self) -> _Worker:
        parent_end, child_end = socket.socketpair()
        self._spawned += 1
        proc = self._ctx.Process(
            target=_worker_main,
            args=(child_end, os.getpid(), self._worker_threads, self.threads is not None),
            name=f"sir-{self.name}-worker-{self._spawned}",
            daemon=True,
        )
        try:
            proc.start()
        except BaseException:
            parent_end.close()
            raise
        finally:
            child_end.close()  # only the child holds its end: its death is our end of file
        parent_end.setblocking(False)
        limit = time.monotonic() + self.startup_timeout if self.startup_timeout else _NO_DEADLINE
        w = _Worker(proc, parent_end, deadline=limit)
        self._live.append(w)
        self._selector.register(parent_end, selectors.EVENT_READ, ("sock", w))
        self._selector.register(proc.sentinel, selectors.EVENT_READ, ("sentinel", w))
        self._queue(w, _INIT, -1, self._init_payload)
        return w

    @staticmethod
    def _kill(w: _Worker) -> None:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            w.proc.kill()

    def _release(self, w: _Worker) -> str:
        """Unregister and close a worker's ends and reap it (bounded waits); how it ended."""
        for obj in (w.sock, w.proc.sentinel):
            with contextlib.suppress(KeyError, ValueError):
                self._selector.unregister(obj)
        w.proc.join(_JOIN_TIMEOUT_S)
        if w.proc.exitcode is None:  # it closed its socket but does not exit
            self._kill(w)
            w.proc.join(_JOIN_TIMEOUT_S)
        with contextlib.suppress(OSError):
            w.sock.close()
        with contextlib.suppress(ValueError):
            self._live.remove(w)
        return w.why or death_reason(w.proc.exitcode)

    def _bury(
        self,
        w: _Worker,
        jobs: list[J],
        pending: list[int],
        crashes: dict[int, list[str]],
        done: list[Outcome[J, R]],
    ) -> None:
        """Reap a worker that is gone after reading what it sent before it died; retry or
        report its job. Raises :class:`WorkerStartupError` past the start-up limit."""
        if w.why is None:  # a result may precede a death
            for _ in range(4):  # bounded: what a dead worker left is at most a buffer full
                messages = self._read(w)
                for _, kind, sent, payload in messages:
                    self._receive(w, kind, sent, payload, jobs, crashes, done)
                if not messages:
                    break
        seconds = time.monotonic() - w.sent_at
        ready, index = w.ready, w.index
        reason = self._release(w)
        if index is not None:
            crashes.setdefault(index, []).append(reason)
            if len(crashes[index]) <= self.retries:
                pending.insert(0, index)  # run again, first
            else:
                error = WorkerCrashError(crashes[index])
                seen = tuple(crashes[index])
                done.append(Outcome(index, jobs[index], error=error, crashes=seen, seconds=seconds))
        elif not ready:
            self.startup_failures += 1
            if self.startup_failures > self.max_startup_failures:
                raise WorkerStartupError(
                    f"{self.name} workers died before running {self.job_name} "
                    f"{self.startup_failures} times (last: {reason}); a script that starts "
                    'them needs the `if __name__ == "__main__":` guard (spawned workers '
                    "import the main module)",
                    reasons=[reason],
                )

    # --- shutdown ---------------------------------------------------------------------------

    def close(self) -> None:
        """Ask idle workers to exit, kill the others, and join them all (bounded)."""
        if self._closed:
            return
        if self._running:
            self.terminate()
            return
        for w in self._live:
            if w.ready and w.index is None and not w.gone and not w.outbox:
                with contextlib.suppress(OSError):
                    w.sock.send(_HEADER.pack(0, _EXIT, -1))
                    continue
            self._kill(w)
        deadline = time.monotonic() + _JOIN_TIMEOUT_S
        for w in self._live:
            w.proc.join(max(0.0, deadline - time.monotonic()))
        self._shutdown()

    def terminate(self) -> None:
        """Kill every worker at once and join them (bounded)."""
        if self._closed:
            return
        for w in self._live:
            self._kill(w)
        self._shutdown()

    def _shutdown(self) -> None:
        for w in list(self._live):
            self._release(w)
        self._selector.close()
        self._closed = True
