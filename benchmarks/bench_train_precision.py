"""A suite cell trained again with its node encoders in another precision: what the
bfloat16 scene-graph cache does to training, against the cell itself.

``scene_graph.encoder_precision: auto`` builds the scene-graph cache (the crop and point
features a cell trains on) in bfloat16 where the CPU has bfloat16 units and in float32
elsewhere. ``bench_precision.py`` measures the precision at evaluation only, on one trained
checkpoint; this retrains the cell: the cell's own ``lightning fit`` arguments (its row,
seed, epochs, data) with ``--data.init_args.scene_graph.encoder_precision <precision>``
added, in ``runs/train_precision/<row>_seed<k>_<precision>/`` (a new cache is built when
the precision's differs from the existing ones'; a killed run resumes from ``last.ckpt``,
its evaluation from the JSONL), then the cell's 0-distractor evaluation episodes in that
precision, paired with the cell's rollouts (and with any ``--reference`` rollouts, e.g.
``bench_precision.py``'s run of the cell's checkpoint in float32), per family and overall.

Retraining in the cell's own precision (``--precision bfloat16`` for a cell trained on a
machine with bfloat16 units) measures whether training is reproducible on this machine;
only then does a difference in the other precision belong to the precision.

    python benchmarks/bench_train_precision.py runs/suite/quick/cells/fusion/seed0 \\
        --precision float32 [--root runs/suite/quick] [--workers 2] \\
        [--reference runs/precision/fusion_seed0/float32.jsonl] [--out results/...json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from _machine import machine_info
from bench_precision import PRECISIONS, Key, families, outcomes, paired_by_family, read_cell

from benchmarks.suite.cells import REPO
from benchmarks.suite.runner import lightning_command, working_directory
from sir_pyg.encoders.inference import native_bfloat16
from sir_pyg.pipeline.evaluate import evaluate_checkpoint

RESULTS = Path(__file__).resolve().parent / "results"
ROOT_DIR = "--trainer.default_root_dir"
PRECISION_FLAG = "--data.init_args.scene_graph.encoder_precision"


def retrain_args(fit_args: Sequence[str], run_dir: Path, precision: str) -> list[str]:
    """The cell's ``lightning fit`` arguments with its run directory replaced by
    ``run_dir``, its configs made absolute (``conf/...`` of this repository) and the node
    encoders' precision set (replacing one the cell already gave).

    Raises:
        ValueError: ``fit_args`` has no ``--trainer.default_root_dir VALUE``, or
            ``precision`` is not one of :data:`PRECISIONS`.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    args = [str(REPO / a) if a.startswith("conf/") else str(a) for a in fit_args]
    if ROOT_DIR not in args or args.index(ROOT_DIR) + 1 >= len(args):
        raise ValueError(f"the cell's fit_args have no {ROOT_DIR} VALUE: {list(fit_args)}")
    args[args.index(ROOT_DIR) + 1] = str(run_dir)
    while PRECISION_FLAG in args:
        i = args.index(PRECISION_FLAG)
        del args[i : i + 2]
    return [*args, PRECISION_FLAG, precision]


def fit(args: list[str], root: Path, run_dir: Path) -> float:
    """``lightning fit`` in ``root`` (resumed from ``last.ckpt``) unless ``run_dir`` holds
    ``fit.done``; the seconds it took (0 when done before)."""
    done = run_dir / "fit.done"
    if done.is_file():
        return 0.0
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = [*lightning_command(), "fit", *args, "--ckpt_path", "last"]
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    start = time.monotonic()
    with open(run_dir / "fit.log", "ab") as log:
        log.write(f"\n$ {' '.join(cmd)}\n".encode())
        log.flush()
        code = subprocess.run(
            cmd, cwd=root, stdout=log, stderr=subprocess.STDOUT, env=env
        ).returncode
    if code != 0:
        tail = (run_dir / "fit.log").read_text(errors="replace").strip().splitlines()[-15:]
        raise RuntimeError(f"lightning fit exited with {code}:\n" + "\n".join(tail))
    done.write_text(f"{time.time()}\n")
    return time.monotonic() - start


def compare(
    retrained: dict[Key, bool],
    references: dict[str, Path],
    family: dict[str, str],
    precision: str,
) -> dict[str, Any]:
    """The retrained cell's outcomes paired with each reference's 0-distractor episodes."""
    out = {}
    for name, path in references.items():
        ref = {k: v for k, v in outcomes(path).items() if k[2] == 0}
        out[name] = {
            "rollouts": str(path),
            **paired_by_family(
                retrained,
                ref,
                family,
                ("retrained", "reference"),
                (f"trained in {precision}", name),
            ),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("cell", type=Path, help="a suite cell directory with its rollouts")
    parser.add_argument("--precision", required=True, choices=PRECISIONS)
    parser.add_argument("--root", type=Path, default=None, help="default: the cell's ../../..")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--reference", type=Path, action="append", default=[])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    cell = args.cell.resolve()
    spec = read_cell(cell)
    own = cell / "rollouts.jsonl"
    references = {"the cell": own, **{str(p): p.resolve() for p in args.reference}}
    for path in references.values():
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such rollouts file")
    root = (args.root or cell.parent.parent.parent).resolve()
    name = f"{spec['row']}_seed{spec['seed']}_{args.precision}"
    run_dir = Path("runs/train_precision").resolve() / name
    out_path = args.out or RESULTS / f"train_precision_{name}.json"
    fit_args = retrain_args(spec["fit_args"], run_dir, args.precision)
    fit_s = fit(fit_args, root, run_dir)
    rollouts = run_dir / "rollouts.jsonl"
    start = time.monotonic()
    with working_directory(root):
        evaluate_checkpoint(
            run_dir / "checkpoints" / "last.ckpt",
            rollouts,
            tasks=list(spec["tasks"]),
            episodes=len(spec["eval_seeds"]),
            seeds=list(spec["eval_seeds"]),
            distractors=0,
            workers=args.workers,
            model=f"{spec['row']}_trained_{args.precision}",
            train_seed=int(spec["seed"]),
            progress=False,
            horizons=spec.get("horizons") or None,
            scene_graph={"encoder_precision": args.precision},
        )
    evaluate_s = time.monotonic() - start
    cell_metrics = cell / "metrics.json"
    result = {
        "meta": {
            "cell": str(args.cell),
            "row": spec["row"],
            "seed": spec["seed"],
            "precision": args.precision,
            "cell_machine": (
                json.loads(cell_metrics.read_text()).get("machine")
                if cell_metrics.is_file()
                else None
            ),
            "native_bfloat16": native_bfloat16(),
            "torch": torch.__version__,
            "machine": machine_info(),
            "wall_s": {"fit": fit_s, "evaluate": evaluate_s},
            "fit_args": fit_args,
            "argv": sys.argv[1:],
        },
        "comparisons": compare(outcomes(rollouts), references, families(own), args.precision),
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=1) + "\n")
    print(f"{name}: fit {fit_s / 60:.1f} min, evaluation {evaluate_s / 60:.1f} min")
    for ref, c in result["comparisons"].items():
        s = c["success"]
        won = f"{s['retrained']['successes']} vs {s['reference']['successes']}"
        print(f"  against {ref}: {won} of {c['episodes']}; {c['paired_difference_text']}; "
              f"{len(c['flipped'])} flip")  # fmt: skip
        for family, f in c["per_family"].items():
            print(f"    {family}: {f['retrained']} vs {f['reference']} of {f['n']}")
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
