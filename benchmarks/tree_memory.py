"""Run a command and report its wall time and the peak memory of its whole process tree.

    python benchmarks/tree_memory.py [--interval 0.5] [--out tree_memory.json] -- make train

``/usr/bin/time -v`` reports the largest single process; a job with worker processes (demo
collection, cache build, rollouts) needs the sum over the tree at the same moment. Every
``--interval`` seconds this sums the proportional set size (PSS: shared pages split between
the processes that map them, so torch's libraries are not counted once per worker) and the
resident set size (RSS) of the command and all its descendants (Linux ``/proc``), and keeps
the peaks. Exit status: the command's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def children(pid: int) -> list[int]:
    """Direct children of ``pid`` (every thread's list)."""
    out: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            text = (task / "children").read_text()
            out += [int(c) for c in text.split()]
    except OSError:
        pass
    return out


def tree(pid: int) -> list[int]:
    """``pid`` and all its descendants."""
    seen, todo = [], [pid]
    while todo:
        p = todo.pop()
        seen.append(p)
        todo += children(p)
    return seen


def memory_kib(pid: int) -> tuple[int, int]:
    """(PSS, RSS) of ``pid`` in KiB; (0, 0) once it is gone."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return 0, 0
    fields = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].endswith(":") and parts[1].isdigit():
            fields[parts[0][:-1]] = int(parts[1])
    return fields.get("Pss", 0), fields.get("Rss", 0)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if "--" not in args:
        sys.stderr.write("usage: tree_memory.py [--interval S] [--out F] -- COMMAND ...\n")
        return 2
    cut = args.index("--")
    p = argparse.ArgumentParser()
    p.add_argument("--interval", type=float, default=0.5)
    p.add_argument("--out", default=None)
    opts = p.parse_args(args[:cut])
    command = args[cut + 1 :]
    start = time.perf_counter()
    proc = subprocess.Popen(command)
    peak_pss = peak_rss = peak_procs = 0
    while proc.poll() is None:
        pids = tree(proc.pid)
        sizes = [memory_kib(q) for q in pids]
        peak_pss = max(peak_pss, sum(s[0] for s in sizes))
        peak_rss = max(peak_rss, sum(s[1] for s in sizes))
        peak_procs = max(peak_procs, len(pids))
        time.sleep(opts.interval)
    wall = time.perf_counter() - start
    result = {
        "command": command,
        "exit_code": proc.returncode,
        "wall_s": round(wall, 1),
        "peak_tree_pss_gib": round(peak_pss / 2**20, 2),
        "peak_tree_rss_gib": round(peak_rss / 2**20, 2),
        "peak_processes": peak_procs,
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(result), file=sys.stderr)
    if opts.out:
        Path(opts.out).write_text(json.dumps(result, indent=2) + "\n")
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
