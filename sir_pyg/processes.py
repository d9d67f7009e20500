"""Helpers for the worker processes this package starts (demo collection, cache builds)."""

from __future__ import annotations

import os
import signal
import sys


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
