"""Helpers for the processes this package runs: worker processes
(:class:`~sir_pyg.worker_pool.WorkerPool`, a collection run in a process of its own) and long
loops (cache builds, rollouts)."""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import sys
from collections.abc import Iterator

#: Oldest-generation threshold while :func:`no_full_gc` is in effect: no automatic full
#: collection happens (CPython collects the oldest generation only once this many
#: younger collections have run since the last one).
_NO_FULL_GC = 2**30


@contextlib.contextmanager
def no_full_gc() -> Iterator[None]:
    """Hold off CPython's automatic full (oldest-generation) garbage collections while the
    block runs; the young generations are still collected, and a full collection runs
    as usual once the block has left.

    A full collection traverses every tracked object of the process: with torch, PyG and
    Lightning imported that is ~400,000 objects, 0.25 s on a 2 GHz core. Objects that a
    loop holds briefly (a batch of frames and their graphs) survive young collections
    and count towards the next full one, so a loop that makes many small objects runs
    one every ~1,000 scene graphs: 19 % of the time of the batched label+box transform
    in the scene-graph benchmark's loop (measured; less in a cache build, where reading the
    demo file takes most of the time).
    Only cyclic garbage waits longer (the scene-graph transforms make almost none);
    memory freed by reference counting is freed as before. Nestable; restores the
    previous thresholds, also on error.
    """
    thresholds = gc.get_threshold()
    gc.set_threshold(thresholds[0], thresholds[1], _NO_FULL_GC)
    try:
        yield
    finally:
        gc.set_threshold(*thresholds)


def die_with_parent(parent: int) -> None:
    """Have the kernel kill this process when ``parent`` (the process that started it)
    dies (Linux; a no-op elsewhere), e.g. a trainer killed with ``kill -9``. Otherwise an
    orphaned collection would go on writing the file that a re-run then opens too, and an
    orphaned pool worker would wait for a job forever. Called in the child itself
    (``preexec_fn`` is unsafe in a threaded parent), hence the check that ``parent`` is
    still its parent."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    if ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL) != 0:
        return  # not supported: carry on without
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(128 + signal.SIGKILL)
