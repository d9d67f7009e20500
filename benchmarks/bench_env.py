"""Embedded suite speed: env steps/s by render schedule, and collector demos/minute.

Steps run a zero action (physics cost does not depend on it). Rendering means the two
fixed 128×128 views with RGB, metric depth and instance segmentation, as a policy needs.

    python benchmarks/bench_env.py                       # ~2 min on 2 cores
    python benchmarks/bench_env.py --steps 200 --demos 6 --workers 1 2

Writes ``benchmarks/results/env.json`` and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "env.json"


def steps_per_second(task: str, steps: int, every: int | None) -> float:
    """Control steps/s rendering every ``every`` steps (``None``: never)."""
    from sir_pyg.envs.make_env import make_env

    env = make_env(task, seed=0, render=every is not None)
    env.reset(seed=0, observe=False)
    action = np.zeros(7)
    if every is not None:
        env.observation()  # warm-up: the first render of a process is slow
    start = time.perf_counter()
    for t in range(steps):
        env.step(action, observe=every is not None and t % every == 0)
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def demos_per_minute(task: str, demos: int, workers: int) -> float:
    from sir_pyg.envs.collect import collect

    with tempfile.TemporaryDirectory() as tmp:
        report = collect(Path(tmp) / "demos.hdf5", [task], demos, workers=workers, progress=False)
    return float(report.demos_per_minute)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="lift_red_cube")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--demos", type=int, default=6)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    rows: dict[str, float] = {}
    for name, every in (
        ("no rendering", None),
        ("render every step", 1),
        ("render every 10th", 10),
    ):
        n = args.steps if every != 1 else max(20, args.steps // 10)
        rows[f"steps/s, {name}"] = steps_per_second(args.task, n, every)
        print(f"steps/s, {name}: {rows[f'steps/s, {name}']:.1f}", flush=True)
    for w in args.workers:
        rows[f"demos/min, {w} worker(s)"] = demos_per_minute(args.task, args.demos, w)
        print(f"demos/min, {w} worker(s): {rows[f'demos/min, {w} worker(s)']:.1f}", flush=True)
    meta = {"command": " ".join(sys.argv), "task": args.task, "image_size": 128, "cameras": 2}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "results": rows}, indent=1))
    print("\n| measure | value |\n|---|---|")
    for name, value in rows.items():
        print(f"| {name} | {value:.1f} |")


if __name__ == "__main__":
    main()
