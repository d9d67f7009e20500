"""sir_pyg.worker_pool: results, failures, crashes, hangs, start-up errors and shutdown.

The job functions live in ``_pool_jobs`` (standard library only): each spawned worker
starts in well under a second, so every test here takes a few seconds at most.
"""

from __future__ import annotations

import _thread
import contextlib
import os
import signal
import threading
import time
from pathlib import Path

import _pool_jobs as jobs
import pytest

from sir_pyg.progress import progress_bar
from sir_pyg.worker_pool import (
    JobError,
    Outcome,
    RemoteTraceback,
    WorkerCrashError,
    WorkerPool,
    WorkerStartupError,
    available_cores,
    death_reason,
)


def by_index(outcomes: list[Outcome]) -> dict[int, Outcome]:
    """The outcomes keyed and ordered by job index (they come back in completion order)."""
    got = {out.index: out for out in sorted(outcomes, key=lambda out: out.index)}
    assert len(got) == len(outcomes), "an index came back twice"
    return got


def gone(pid: int) -> bool:
    """Whether ``pid`` no longer exists (reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_results_come_back_once_per_job_with_their_index() -> None:
    with WorkerPool(2, name="test") as pool:
        outcomes = list(pool.run(jobs.square, range(12)))
    got = by_index(outcomes)
    assert sorted(got) == list(range(12))
    for i, out in got.items():
        assert out.ok and out.failure is None and out.crashes == ()
        assert (out.job, out.result, out.unwrap()) == (i, i * i, i * i)


def test_initializer_state_and_large_initargs_reach_every_worker() -> None:
    # larger than any pipe or socket buffer: it must not go through spawn's own pipe
    payload = os.urandom(8 << 20)
    with WorkerPool(2, jobs.init, (payload,)) as pool:
        sizes = [out.unwrap() for out in pool.run(jobs.size_of_state, range(4))]
    assert sizes == [len(payload)] * 4
    with WorkerPool(2, jobs.init, ("settings",)) as pool:
        got = sorted(out.unwrap() for out in pool.run(jobs.state_and_job, range(3)))
    assert got == [("settings", 0), ("settings", 1), ("settings", 2)]


def test_a_finished_run_leaves_the_workers_for_the_next_and_close_lets_them_exit() -> None:
    pool = WorkerPool(2)
    first = {out.unwrap()[0] for out in pool.run(jobs.pid_and_key, [("a", i) for i in range(4)])}
    second = {out.unwrap()[0] for out in pool.run(jobs.pid_and_key, [("a", i) for i in range(4)])}
    assert second <= first and len(first) <= 2
    procs = [w.proc for w in pool._live if w.proc.pid in first]
    pool.close()
    # those that ran jobs were told to exit, not killed (one still starting is killed)
    assert procs and [p.exitcode for p in procs] == [0] * len(procs)
    assert all(gone(pid) for pid in first)
    with pytest.raises(RuntimeError, match="is closed"):
        pool.run(jobs.square, [1])


def test_job_exceptions_are_outcomes_with_the_traceback_and_are_not_retried(
    tmp_path: Path,
) -> None:
    with WorkerPool(2) as pool:
        got = by_index(list(pool.run(jobs.raises, range(6))))
    assert [i for i, out in got.items() if out.ok] == [0, 2]
    odd = got[3]
    assert isinstance(odd.error, ValueError) and str(odd.error) == "odd job 3"
    assert odd.failure == "ValueError: odd job 3" and not odd.crashed
    assert odd.traceback is not None and "in raises" in odd.traceback
    assert isinstance(odd.error.__cause__, RemoteTraceback)
    with pytest.raises(ValueError, match="odd job 3"):
        odd.unwrap()
    # an exception that does not pickle arrives as its type name and message
    assert isinstance(got[4].error, JobError)
    assert got[4].failure == "UnpicklableError: cannot travel"
    # not retried: one call
    with WorkerPool(1) as pool:
        (out,) = pool.run(jobs.counted_raise, [str(tmp_path)])
    assert out.failure == "RuntimeError: always fails"
    assert len(list(tmp_path.iterdir())) == 1


@pytest.mark.parametrize(
    ("how", "reason"), [("sigkill", "killed by signal SIGKILL"), ("exit3", "exit code 3")]
)
def test_a_worker_that_dies_mid_job_is_replaced_and_the_job_retried_once(
    tmp_path: Path, how: str, reason: str
) -> None:
    once, twice = tmp_path / "once", tmp_path / "twice"
    once.mkdir(), twice.mkdir()
    work = [(str(once), how, 1), (str(twice), how, 2)]
    with WorkerPool(2, name="test") as pool:
        got = by_index(list(pool.run(jobs.die, work)))
        others = sorted(out.unwrap() for out in pool.run(jobs.square, range(4)))
    assert got[0].ok and got[0].result == "survived" and got[0].crashes == (reason,)
    assert got[1].crashed and isinstance(got[1].error, WorkerCrashError)
    assert got[1].error.reasons == (reason, reason)
    assert got[1].failure == f"worker process died twice ({reason}; {reason})"
    assert len(list(twice.iterdir())) == 2  # run twice, not a third time
    assert others == [0, 1, 4, 9]  # the replaced workers go on working


def test_a_hung_job_is_killed_after_its_timeout_while_the_others_finish() -> None:
    start = time.monotonic()
    with WorkerPool(2, timeout=1.0) as pool:
        got = by_index(list(pool.run(jobs.hang_or_square, [-1, 2, 3, 4])))
    assert time.monotonic() - start < 15  # two 1 s timeouts and restarts, never 60 s
    assert [got[i].result for i in (1, 2, 3)] == [4, 9, 16]
    assert got[0].crashed
    assert got[0].failure == "worker process died twice (timed out after 1 s; timed out after 1 s)"


def test_a_worker_dead_while_a_forked_grandchild_holds_its_socket_is_detected(
    tmp_path: Path,
) -> None:
    """The worker's exit sentinel and socket stay open in the grandchild: only asking the
    kernel (waitpid) finds the death."""
    start = time.monotonic()
    try:
        with WorkerPool(1) as pool:
            (out,) = pool.run(jobs.fork_then_die, [str(tmp_path)])
    finally:
        for marker in tmp_path.glob("grandchild_*"):
            pid = int(marker.name.split("_")[1])
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert out.ok and out.result == "survived"
    assert out.crashes == ("killed by signal SIGKILL",)
    assert list(tmp_path.glob("grandchild_*")), "the job did not fork"
    assert time.monotonic() - start < 10


def test_large_results_while_the_parent_still_sends_large_jobs() -> None:
    """Each result (8 MB) and job (2 MB) is far above a socket's buffer: a worker blocked
    writing its result and the parent sending the other one its job must not wait on each
    other."""
    blobs = [bytes([i]) * (2 << 20) for i in range(8)]
    with WorkerPool(2, timeout=60) as pool:
        got = by_index(list(pool.run(jobs.echo_bytes, blobs)))
    assert all(got[i].result == blobs[i] * 4 for i in range(8))


def test_affinity_prefers_a_job_with_the_previous_jobs_key() -> None:
    work = [("a", 0), ("b", 1), ("a", 2), ("b", 3), ("c", 4), ("a", 5)]
    with WorkerPool(1) as pool:
        order = [out.index for out in pool.run(jobs.pid_and_key, work, key=lambda j: j[0])]
    assert order == [0, 2, 5, 1, 3, 4]


def test_an_initializer_that_raises_fails_the_run_with_its_traceback() -> None:
    pool = WorkerPool(2, jobs.init_raises, ("checkpoint missing.ckpt not found",))
    with pytest.raises(WorkerStartupError, match=r"missing\.ckpt not found") as info, pool:
        list(pool.run(jobs.square, range(3)))
    assert info.value.traceback is not None and "init_raises" in info.value.traceback


def test_workers_that_exit_while_starting_raise_naming_the_main_guard() -> None:
    pool = WorkerPool(
        2, jobs.init_exits, (5,), name="collection", job_name="a demo slot", max_startup_failures=2
    )
    with pytest.raises(WorkerStartupError) as info, pool:
        list(pool.run(jobs.square, range(3)))
    message = str(info.value)
    assert message.startswith("collection workers died before running a demo slot 3 times")
    assert "(last: exit code 5)" in message and 'if __name__ == "__main__":' in message
    assert info.value.reasons == ("exit code 5",)
    assert not pool._live  # every worker reaped


def test_a_worker_that_hangs_while_starting_is_killed_at_the_start_up_timeout() -> None:
    start = time.monotonic()
    pool = WorkerPool(1, jobs.init_hangs, (60,), startup_timeout=1.0, max_startup_failures=0)
    with pytest.raises(WorkerStartupError, match="did not start within 1 s"), pool:
        list(pool.run(jobs.square, [1]))
    assert time.monotonic() - start < 10


def test_an_abandoned_iterator_kills_the_workers_at_once(tmp_path: Path) -> None:
    # the first job ends once both workers are busy: the parent hands out jobs only while
    # it is iterated
    work = [(str(tmp_path), 1.0)] + [(str(tmp_path), 60.0)] * 3
    with WorkerPool(2) as pool:
        outcomes = pool.run(jobs.sleep_and_record, work)
        first = next(outcomes)
        assert first.index == 0
        deadline = time.monotonic() + 10
        while len(list(tmp_path.iterdir())) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        start = time.monotonic()
        del outcomes  # closes the generator
        assert time.monotonic() - start < 5
    pids = [int(p.name.split("_")[1]) for p in tmp_path.iterdir()]
    assert pids and all(gone(pid) for pid in pids)


def test_ctrl_c_in_the_parent_kills_the_workers(tmp_path: Path) -> None:
    timer = threading.Timer(1.0, _thread.interrupt_main)
    pool = WorkerPool(2)
    start = time.monotonic()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt), pool:
            list(pool.run(jobs.sleep_and_record, [(str(tmp_path), 60.0)] * 2))
    finally:
        timer.cancel()
    assert time.monotonic() - start < 10
    pids = [int(p.name.split("_")[1]) for p in tmp_path.iterdir()]
    assert all(gone(pid) for pid in pids) and not pool._live


def test_threads_per_worker(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with WorkerPool(2) as pool:
        got = {out.unwrap() for out in pool.run(jobs.threads, range(2))}
    assert got == {str(max(1, available_cores() // 2))}
    with WorkerPool(2, threads=3) as pool:
        assert {out.unwrap() for out in pool.run(jobs.threads, range(2))} == {"3"}
    monkeypatch.setenv("OMP_NUM_THREADS", "7")  # the user's setting is kept
    with WorkerPool(2) as pool:
        assert {out.unwrap() for out in pool.run(jobs.threads, range(2))} == {"7"}


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        WorkerPool(0)
    with pytest.raises(ValueError, match="timeout must be > 0"):
        WorkerPool(1, timeout=0)
    with pytest.raises(TypeError, match="must be picklable"):
        WorkerPool(1, jobs.init, (lambda: None,))
    assert death_reason(-9) == "killed by signal SIGKILL" and death_reason(3) == "exit code 3"


def test_progress_bar_counts_from_its_initial_value(capsys: pytest.CaptureFixture[str]) -> None:
    bar = progress_bar(5, "demos", unit="demo", initial=2)
    bar.update(1)
    bar.set_postfix_str("failed 0")
    assert (bar.n, bar.total) == (3, 5)  # type: ignore[attr-defined]
    bar.close()
    err = capsys.readouterr().err
    assert "demos:" in err and "3/5" in err
    quiet = progress_bar(5, "quiet", enabled=False)
    quiet.update(1)
    quiet.close()
    assert "quiet" not in capsys.readouterr().err
