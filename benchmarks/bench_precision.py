"""bfloat16 against float32 node encoders: what a trained policy reads, plans and achieves.

``scene_graph.encoder_precision: auto`` runs the frozen crop and point encoders in bfloat16
where the CPU has bfloat16 units (AVX512-BF16, AMX) and in float32 elsewhere, so suite cells
run on different machine kinds compute their node features in different arithmetic. This
measures the effect on one trained suite cell's checkpoint, in three steps on the same
inputs:

1. **features**: the node features of demo frames (every ``--demo-every``-th demo of the
   suite's demo file, steps ``0, --stride, ...``) built in both precisions: relative
   error ``‖x_a − x_b‖ / ‖x_b‖`` per view graph and the cosine of each node's features;
2. **plans**: the policy's first action chunk on those graphs, each precision's agent with
   the same sampling seed, so only the features differ: ``‖Δchunk‖`` relative to the
   root-mean-square spread of the float32 chunks over the frames, and the share of views
   whose kept sub-graph is the same;
3. **rollouts**: the cell's evaluation episodes (its tasks, evaluation seeds, horizons) in
   each precision (``runs/precision/<row>_seed<k>/<precision>.jsonl``, resumed when
   killed), success per precision and the paired difference with its bootstrap interval;
   the episodes whose outcome flips; the cell's own rollouts against the rerun in the
   cell's precision (the evaluation's determinism on this machine).

Run from the repository root; the cell's checkpoint names its encoders relative to the
suite's profile directory (``--root``)::

    python benchmarks/bench_precision.py runs/suite/quick/cells/bc_sir/seed0 \\
        [--root runs/suite/quick] [--precisions bfloat16 float32] [--demo-every 20]
        [--stride 20] [--workers 2] [--no-rollouts] [--out results/precision_bc_sir_seed0.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _machine import machine_info

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the benchmarks package
from benchmarks.suite.runner import working_directory
from sir_pyg.data.hdf5 import DemoReader
from sir_pyg.data.observation import Observation
from sir_pyg.encoders.inference import native_bfloat16
from sir_pyg.eval.results import read_jsonl
from sir_pyg.pipeline.evaluate import (
    checkpoint_agent_factory,
    evaluate_checkpoint,
    override_scene_graph,
)
from sir_pyg.policies.agent import PolicyAgent
from sir_pyg.statistics import paired_difference, wilson_interval

RESULTS = Path(__file__).resolve().parent / "results"
PRECISIONS = ("bfloat16", "float32")


def read_cell(cell: Path) -> dict[str, Any]:
    """The cell's spec (``spec.json``), checked to have what this benchmark reads."""
    spec_path = cell / "spec.json"
    ckpt = cell / "checkpoints" / "last.ckpt"
    if not spec_path.is_file():
        raise FileNotFoundError(f"{spec_path}: not a suite cell directory (no spec.json)")
    if not ckpt.is_file():
        raise FileNotFoundError(f"{ckpt}: the cell has no checkpoint (not trained here)")
    spec: dict[str, Any] = json.loads(spec_path.read_text())
    for key in ("row", "seed", "tasks", "eval_seeds", "fit_args"):
        if key not in spec:
            raise KeyError(f"{spec_path}: no {key!r}")
    return spec


def demo_file(spec: dict[str, Any]) -> str:
    """The ``--data.init_args.data_path`` of the cell's fit (relative to ``--root``)."""
    args = list(spec["fit_args"])
    flag = "--data.init_args.data_path"
    if flag not in args or args.index(flag) + 1 >= len(args):
        raise KeyError(f"the cell's fit_args have no {flag}: {args}")
    return str(args[args.index(flag) + 1])


def read_frames(path: str, demo_every: int, stride: int) -> list[Observation]:
    with DemoReader(path) as reader:
        demos = list(reader.demo_keys)[::demo_every]
        return [obs for d in demos for obs in reader.iter_observations(d, stride)]


def _graphs(batch: Any) -> dict[str, Any]:
    return batch if isinstance(batch, dict) else {"graph": batch}


def compare_features_and_plans(
    checkpoint: Path, frames: Sequence[Observation], precisions: Sequence[str]
) -> dict[str, Any]:
    """Steps 1 and 2: ``precisions[0]`` against the reference ``precisions[1]``."""
    factory = checkpoint_agent_factory(checkpoint)
    settings = factory.hparams["scene_graph"]
    agents: dict[str, PolicyAgent] = {}
    for p in precisions:
        factory.hparams = {
            **factory.hparams,
            "scene_graph": override_scene_graph(settings, {"encoder_precision": p}),
        }
        agent = factory()
        if not isinstance(agent, PolicyAgent):
            raise TypeError(
                f"{checkpoint}: its agent is a {type(agent).__name__}, not a PolicyAgent"
            )
        agents[p] = agent
    test, ref = precisions
    rel_errors: list[float] = []
    cosines: list[np.ndarray] = []
    chunks: dict[str, list[np.ndarray]] = {p: [] for p in precisions}
    same_kept, views = 0, 0
    for obs in frames:
        batches = {p: _graphs(agents[p].batch(obs)) for p in precisions}
        for view, g_ref in batches[ref].items():
            a, b = batches[test][view].x.double(), g_ref.x.double()
            if a.shape != b.shape:
                raise AssertionError(f"view {view}: node features {a.shape} vs {b.shape}")
            rel_errors.append(float((a - b).norm() / b.norm().clamp_min(1e-12)))
            cosines.append(torch.nn.functional.cosine_similarity(a, b, dim=1).numpy())
        subgraphs = {}
        for p in precisions:
            agents[p].reset()  # the same sampling seed for both
            chunk, subgraphs[p] = agents[p].plan(obs)
            chunks[p].append(chunk)
        for view, sg in subgraphs[ref].items():
            views += 1
            same_kept += int(list(sg.kept) == list(subgraphs[test][view].kept))
    ref_chunks = np.stack(chunks[ref])
    spread = float(np.sqrt(((ref_chunks - ref_chunks.mean(axis=0)) ** 2).sum(axis=(1, 2)).mean()))
    deltas = np.sqrt(((np.stack(chunks[test]) - ref_chunks) ** 2).sum(axis=(1, 2))) / spread
    cos = np.concatenate(cosines)
    return {
        "frames": len(frames),
        "view_graphs": len(rel_errors),
        "nodes": int(cos.size),
        "feature_relative_error": {
            "median": float(np.median(rel_errors)),
            "max": float(np.max(rel_errors)),
        },
        "node_cosine": {"min": float(cos.min()), "median": float(np.median(cos))},
        "chunk_delta_over_spread": {
            "median": float(np.median(deltas)),
            "p90": float(np.quantile(deltas, 0.9)),
            "max": float(deltas.max()),
        },
        "same_kept_subgraph_share": same_kept / max(views, 1),
        "views": views,
    }


def outcomes(path: Path) -> dict[Key, bool]:
    records, _ = read_jsonl(path)
    return {(r["task"], int(r["seed"]), int(r["distractors"])): bool(r["success"]) for r in records}


Key = tuple[str, int, int]


def paired_outcomes(
    a: dict[Key, bool], b: dict[Key, bool], keys: tuple[str, str], names: tuple[str, str]
) -> dict[str, Any]:
    """Two evaluations of the same episodes: success of each (under ``keys``) over the
    episodes both ran, the paired difference ``a − b`` (its text with ``names``), and the
    episodes whose outcome differs."""
    shared = sorted(set(a) & set(b))
    out: dict[str, Any] = {"success": {}}
    for key, res in zip(keys, (a, b)):
        wins = sum(res[k] for k in shared)
        iv = wilson_interval(wins, len(shared))
        out["success"][key] = {"successes": wins, "n": len(shared), **iv.to_dict()}
    diff = paired_difference(
        {k: a[k] for k in shared}, {k: b[k] for k in shared}, name_a=names[0], name_b=names[1]
    )
    out["paired_difference"] = diff.to_dict()
    out["paired_difference_text"] = diff.text()
    out["flipped"] = [list(k) for k in shared if a[k] != b[k]]
    return out


def paired_by_family(
    a: dict[Key, bool],
    b: dict[Key, bool],
    family: dict[str, str],
    keys: tuple[str, str],
    names: tuple[str, str],
) -> dict[str, Any]:
    """:func:`paired_outcomes` over the episodes both ran, with each family's successes
    (``family`` maps a task id to its family).

    Raises:
        ValueError: no episode is in both.
    """
    shared = sorted(set(a) & set(b))
    if not shared:
        raise ValueError(
            f"no episode in both the {names[0]} ({len(a)}) and the {names[1]} ({len(b)}) rollouts"
        )
    per_family = {}
    for name in sorted({family[k[0]] for k in shared}):
        ks = [k for k in shared if family[k[0]] == name]
        per_family[name] = {
            "n": len(ks),
            keys[0]: sum(a[k] for k in ks),
            keys[1]: sum(b[k] for k in ks),
        }
    return {"episodes": len(shared), **paired_outcomes(a, b, keys, names), "per_family": per_family}


def families(path: Path) -> dict[str, str]:
    """Task id → family, from a rollouts file's records."""
    records, _ = read_jsonl(path)
    return {str(r["task"]): str(r["family"]) for r in records}


def run_rollouts(
    checkpoint: Path, spec: dict[str, Any], precisions: Sequence[str], out_dir: Path, workers: int
) -> dict[str, Any]:
    """Step 3: the cell's 0-distractor episodes in each precision."""
    out_dir.mkdir(parents=True, exist_ok=True)
    per: dict[str, dict[Key, bool]] = {}
    walls: dict[str, float] = {}
    for p in precisions:
        path = out_dir / f"{p}.jsonl"
        start = time.monotonic()
        evaluate_checkpoint(
            checkpoint,
            path,
            tasks=list(spec["tasks"]),
            episodes=len(spec["eval_seeds"]),
            seeds=list(spec["eval_seeds"]),
            distractors=0,
            workers=workers,
            model=f"{spec['row']}_{p}",
            train_seed=int(spec["seed"]),
            progress=False,
            horizons=spec.get("horizons") or None,
            scene_graph={"encoder_precision": p},
        )
        walls[p] = time.monotonic() - start
        per[p] = outcomes(path)
    test, ref = precisions
    return {"wall_s": walls, **paired_outcomes(per[test], per[ref], (test, ref), (test, ref))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("cell", type=Path, help="a suite cell directory with a checkpoint")
    parser.add_argument("--root", type=Path, default=None, help="default: the cell's ../..")
    parser.add_argument("--precisions", nargs=2, default=list(PRECISIONS), metavar="P")
    parser.add_argument("--demo-every", type=int, default=20)
    parser.add_argument("--stride", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-rollouts", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    for p in args.precisions:
        if p not in PRECISIONS:
            parser.error(f"--precisions: {p!r} is not one of {list(PRECISIONS)}")
    if args.precisions[0] == args.precisions[1]:
        parser.error(f"--precisions: two different ones, got {args.precisions}")
    if args.demo_every < 1 or args.stride < 1:
        parser.error("--demo-every and --stride must be >= 1")
    cell = args.cell.resolve()
    spec = read_cell(cell)
    root = (args.root or cell.parent.parent.parent).resolve()
    checkpoint = cell / "checkpoints" / "last.ckpt"
    name = f"{spec['row']}_seed{spec['seed']}"
    out_path = args.out or RESULTS / f"precision_{name}.json"
    rollouts_dir = Path("runs/precision").resolve() / name

    result: dict[str, Any] = {
        "meta": {
            "cell": str(args.cell),
            "row": spec["row"],
            "seed": spec["seed"],
            "precisions": list(args.precisions),
            "native_bfloat16": native_bfloat16(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "machine": machine_info(),
            "argv": sys.argv[1:],
        }
    }
    with working_directory(root):
        start = time.monotonic()
        frames = read_frames(demo_file(spec), args.demo_every, args.stride)
        result["features_and_plans"] = compare_features_and_plans(
            checkpoint, frames, args.precisions
        )
        result["features_and_plans"]["wall_s"] = time.monotonic() - start
        if not args.no_rollouts:
            result["rollouts"] = run_rollouts(
                checkpoint, spec, args.precisions, rollouts_dir, args.workers
            )
            own = cell / "rollouts.jsonl"
            if own.is_file():
                cell_runs = {k: v for k, v in outcomes(own).items() if k[2] == 0}
                native = "bfloat16" if native_bfloat16() else "float32"
                rerun = outcomes(rollouts_dir / f"{native}.jsonl")
                shared = set(cell_runs) & set(rerun)
                result["rollouts"]["rerun_of_cell"] = {
                    "precision": native,
                    "episodes": len(shared),
                    "same_outcome": sum(cell_runs[k] == rerun[k] for k in shared),
                }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=1) + "\n")

    f = result["features_and_plans"]
    test, ref = args.precisions
    print(f"{name}: {test} against {ref} ({f['frames']} frames, {f['nodes']} nodes)")
    print("| measure | value |")
    print("|---|---|")
    e = f["feature_relative_error"]
    print(f"| node-feature relative error, median / max | {e['median']:.2e} / {e['max']:.2e} |")
    print(f"| node cosine, min / median | {f['node_cosine']['min']:.5f} / "
          f"{f['node_cosine']['median']:.5f} |")  # fmt: skip
    c = f["chunk_delta_over_spread"]
    print(f"| ‖Δ chunk‖ / spread, median / p90 / max | {c['median']:.3f} / {c['p90']:.3f} / "
          f"{c['max']:.3f} |")  # fmt: skip
    share = 100 * f["same_kept_subgraph_share"]
    print(f"| same kept sub-graph | {share:.1f} % of {f['views']} views |")
    if "rollouts" in result:
        r = result["rollouts"]
        for p in args.precisions:
            s = r["success"][p]
            print(f"| success, {p} | {s['successes']}/{s['n']} |")
        print(f"| paired | {r['paired_difference_text']} |")
        print(f"| episodes that flip | {len(r['flipped'])} |")
        if "rerun_of_cell" in r:
            rr = r["rerun_of_cell"]
            print(f"| cell's rollouts vs rerun in {rr['precision']} | "
                  f"{rr['same_outcome']}/{rr['episodes']} same |")  # fmt: skip
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
