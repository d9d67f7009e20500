"""Scripted-expert success over seeded episodes, per task and per task family.

Each episode is a physics-only run of the task family's scripted expert
(:func:`sir_pyg.envs.experts.run_expert_episode`, no action noise) from ``reset(seed)`` with
evaluation seeds ``0 .. episodes-1``. Per task it records successes, the mean number of
control steps (all episodes, and successful ones) and the wall time.

Resumable: each task's result is written to the JSON file as soon as the task finishes; a
re-run with the same ``--episodes`` and ``--distractors`` skips the tasks already there
(``--fresh`` starts over).

    python benchmarks/bench_experts.py                          # all tasks, 50 episodes
    python benchmarks/bench_experts.py --tasks lift_red_cube --episodes 5 --distractors 9

Prints a markdown table per task and one per family; writes ``benchmarks/results/experts.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results" / "experts.json"


class _CountingEnv:
    """A proxy of a :class:`~sir_pyg.envs.make_env.TabletopTask` counting ``step`` calls."""

    def __init__(self, env: Any) -> None:
        self._env = env
        self.steps = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def reset(self, seed: int | None = None, observe: bool | None = None) -> Any:
        self.steps = 0
        return self._env.reset(seed=seed, observe=observe)

    def step(self, action: Any, observe: bool | None = None) -> Any:
        self.steps += 1
        return self._env.step(action, observe=observe)


def run_task(task: str, episodes: int, distractors: int) -> dict[str, Any]:
    """Expert outcome of ``task`` over seeds ``0 .. episodes-1``."""
    from sir_pyg.envs.experts import run_expert_episode
    from sir_pyg.envs.make_env import make_env

    start = time.perf_counter()
    env = make_env(task, seed=0, distractors=distractors, render=False)
    counting = _CountingEnv(env)
    outcomes: list[bool] = []
    steps: list[int] = []
    try:
        for seed in range(episodes):
            outcomes.append(bool(run_expert_episode(counting, seed)))  # type: ignore[arg-type]
            steps.append(counting.steps)
    finally:
        env.close()
    ok_steps = [s for s, ok in zip(steps, outcomes, strict=True) if ok]
    return {
        "task": task,
        "family": env.spec.family,
        "episodes": episodes,
        "successes": sum(outcomes),
        "failed_seeds": [s for s, ok in enumerate(outcomes) if not ok],
        "mean_steps": sum(steps) / len(steps),
        "mean_steps_success": sum(ok_steps) / len(ok_steps) if ok_steps else None,
        "total_steps": sum(steps),
        "wall_time_s": time.perf_counter() - start,
    }


def family_rows(results: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per-family sums of successes, episodes, steps and wall time."""
    out: dict[str, dict[str, Any]] = {}
    for r in results.values():
        f = out.setdefault(
            r["family"],
            {"tasks": 0, "episodes": 0, "successes": 0, "total_steps": 0, "wall_time_s": 0.0},
        )
        f["tasks"] += 1
        for key in ("episodes", "successes", "total_steps", "wall_time_s"):
            f[key] += r[key]
    for f in out.values():
        f["mean_steps"] = f["total_steps"] / f["episodes"]
    return out


def format_tables(results: dict[str, dict[str, Any]]) -> str:
    """Markdown: one row per task, then one row per family and the total."""
    lines = [
        "| task | success | mean steps | wall time (s) |",
        "|---|---|---|---|",
    ]
    for name in sorted(results, key=lambda t: (results[t]["family"], t)):
        r = results[name]
        lines.append(
            f"| `{name}` | {r['successes']}/{r['episodes']} | {r['mean_steps']:.0f} | "
            f"{r['wall_time_s']:.0f} |"
        )
    fams = family_rows(results)
    lines += [
        "",
        "| family | tasks | success | mean steps | wall time (s) |",
        "|---|---|---|---|---|",
    ]
    for name, f in sorted(fams.items()):
        rate = 100.0 * f["successes"] / f["episodes"]
        lines.append(
            f"| {name} | {f['tasks']} | {f['successes']}/{f['episodes']} ({rate:.1f} %) | "
            f"{f['mean_steps']:.0f} | {f['wall_time_s']:.0f} |"
        )
    if fams:
        eps = sum(f["episodes"] for f in fams.values())
        succ = sum(f["successes"] for f in fams.values())
        steps = sum(f["total_steps"] for f in fams.values())
        wall = sum(f["wall_time_s"] for f in fams.values())
        lines.append(
            f"| **all** | {len(results)} | {succ}/{eps} ({100.0 * succ / eps:.1f} %) | "
            f"{steps / eps:.0f} | {wall:.0f} |"
        )
    return "\n".join(lines)


def _load(path: Path, episodes: int, distractors: int, fresh: bool) -> dict[str, Any]:
    """The results file's tasks, if it was written with the same settings (and not fresh)."""
    if fresh or not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SystemExit(f"error: {path} is not valid JSON ({err}); rerun with --fresh") from err
    meta = data.get("meta", {})
    if meta.get("episodes") != episodes or meta.get("distractors") != distractors:
        print(
            f"{path} holds episodes={meta.get('episodes')}, distractors={meta.get('distractors')}"
            f"; starting over for episodes={episodes}, distractors={distractors}",
            file=sys.stderr,
        )
        return {}
    tasks = data.get("tasks", {})
    return tasks if isinstance(tasks, dict) else {}


def _write(path: Path, meta: dict[str, Any], tasks: dict[str, Any]) -> None:
    """Write atomically (a killed run never leaves a half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    payload = {"meta": meta, "tasks": tasks, "families": family_rows(tasks)}
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Scripted-expert success per task over seeded episodes (resumable)."
    )
    parser.add_argument("--episodes", type=int, default=50, help="seeded episodes per task")
    parser.add_argument("--tasks", nargs="+", default=["all"], help="task ids or 'all'")
    parser.add_argument("--distractors", type=int, default=0, help="distractor objects (0-9)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON results file")
    parser.add_argument("--fresh", action="store_true", help="ignore finished tasks in --out")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")

    from sir_pyg.envs.collect import resolve_tasks

    try:
        tasks = resolve_tasks(args.tasks)
    except ValueError as err:
        parser.error(str(err))
    done = _load(args.out, args.episodes, args.distractors, args.fresh)
    meta = {
        "command": " ".join(sys.argv),
        "episodes": args.episodes,
        "distractors": args.distractors,
        "seeds": f"0..{args.episodes - 1}",
        "noise": 0.0,
        "rendering": False,
        "cpu_count": os.cpu_count(),
    }
    for task in tasks:
        if task in done:
            print(f"{task}: done earlier, skipped", flush=True)
            continue
        r = run_task(task, args.episodes, args.distractors)
        done[task] = r
        _write(args.out, meta, done)
        print(
            f"{task}: {r['successes']}/{r['episodes']}, mean steps {r['mean_steps']:.0f}, "
            f"{r['wall_time_s']:.0f} s",
            flush=True,
        )
    selected = {t: done[t] for t in tasks}
    print()
    print(format_tables(selected))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
