"""A checkpoint trained on the simulator's segmentation, evaluated on the learned
segmenter's scene graphs: the same episodes, paired.

The suite's ``*_on_predicted`` rows do this for the rows whose cells were planned with
them (FC-Graph, SIR (L1)); this runs it for any trained suite cell afterwards, without
changing its spec: the cell's 0-distractor evaluation episodes (its tasks, evaluation
seeds, horizons) with the scene-graph settings of ``conf/graphs/predicted.yaml`` (the
segmenter checkpoint ``data/encoders/segmenter.pt`` of the profile folder, its confidence
threshold), written to ``runs/predicted_eval/<row>_seed<k>.jsonl`` (resumed when killed),
against the cell's own rollouts on ground-truth graphs: success per family and overall,
the paired difference with its bootstrap interval, the episodes that flip.

    python benchmarks/bench_predicted_eval.py runs/suite/quick/cells/bc_sir/seed0 \\
        [--root runs/suite/quick] [--workers 2] [--out results/predicted_eval_bc_sir_seed0.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from _machine import machine_info
from bench_precision import Key, families, outcomes, paired_by_family, read_cell

from benchmarks.suite.runner import predicted_scene_graph, working_directory
from sir_pyg.pipeline.evaluate import evaluate_checkpoint

RESULTS = Path(__file__).resolve().parent / "results"


def summary(
    predicted: dict[Key, bool], truth: dict[Key, bool], family: dict[str, str]
) -> dict[str, Any]:
    """Success on both kinds of graph (per family and overall), paired on shared episodes;
    ``family`` maps each task id to its family."""
    return paired_by_family(
        predicted,
        truth,
        family,
        ("predicted", "ground_truth"),
        ("predicted graphs", "ground-truth graphs"),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("cell", type=Path, help="a suite cell directory with a checkpoint")
    parser.add_argument("--root", type=Path, default=None, help="default: the cell's ../../..")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    cell = args.cell.resolve()
    spec = read_cell(cell)
    truth_path = cell / "rollouts.jsonl"
    if not truth_path.is_file():
        raise FileNotFoundError(f"{truth_path}: the cell has not been evaluated")
    truth = {k: v for k, v in outcomes(truth_path).items() if k[2] == 0}
    root = (args.root or cell.parent.parent.parent).resolve()
    name = f"{spec['row']}_seed{spec['seed']}"
    out_path = args.out or RESULTS / f"predicted_eval_{name}.json"
    rollouts = Path("runs/predicted_eval").resolve() / f"{name}.jsonl"
    rollouts.parent.mkdir(parents=True, exist_ok=True)
    settings = predicted_scene_graph()
    with working_directory(root):
        if not Path(settings["segmenter"]).is_file():
            raise FileNotFoundError(
                f"{root / settings['segmenter']}: no segmenter checkpoint (a suite cell of a "
                "predicted-graph row trains it)"
            )
        start = time.monotonic()
        evaluate_checkpoint(
            cell / "checkpoints" / "last.ckpt",
            rollouts,
            tasks=list(spec["tasks"]),
            episodes=len(spec["eval_seeds"]),
            seeds=list(spec["eval_seeds"]),
            distractors=0,
            workers=args.workers,
            model=f"{spec['row']}_on_predicted",
            train_seed=int(spec["seed"]),
            progress=False,
            horizons=spec.get("horizons") or None,
            scene_graph=settings,
        )
        wall = time.monotonic() - start
    result = {
        "meta": {
            "cell": str(args.cell),
            "row": spec["row"],
            "seed": spec["seed"],
            "scene_graph": settings,
            "wall_s": wall,
            "machine": machine_info(),
            "argv": sys.argv[1:],
        },
        **summary(outcomes(rollouts), truth, families(truth_path)),
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=1) + "\n")
    s = result["success"]
    print(f"{name}: predicted {s['predicted']['successes']}/{s['predicted']['n']}, ground truth "
          f"{s['ground_truth']['successes']}/{s['ground_truth']['n']}")  # fmt: skip
    for family, f in result["per_family"].items():
        print(f"  {family}: {f['predicted']} against {f['ground_truth']} of {f['n']}")
    print(f"  {result['paired_difference_text']}; {len(result['flipped'])} episodes flip")
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
