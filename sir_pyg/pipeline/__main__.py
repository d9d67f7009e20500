"""``python -m sir_pyg.pipeline <stage> ...``: one stage of the main job on its own.

The data stages read the same configs as ``lightning fit`` (and take its overrides)::

    python -m sir_pyg.pipeline collect  -c conf/sir.yaml [--collect.demos_per_task 5]
    python -m sir_pyg.pipeline pretrain -c conf/sir.yaml    # collect, then pre-train
    python -m sir_pyg.pipeline cache    -c conf/sir.yaml    # collect, pre-train, then cache
    python -m sir_pyg.pipeline train    -c conf/sir.yaml [--ckpt_path last]  # lightning fit

The others take their own arguments::

    python -m sir_pyg.pipeline evaluate --checkpoint runs/sir/checkpoints/last.ckpt \\
        --out runs/sir/eval.jsonl [--tasks lift] [--episodes 4] [--workers 2] \\
        [--scene-graph segmenter=data/encoders/segmenter.pt min_confidence=0.5]
    python -m sir_pyg.pipeline report runs/sir/eval.jsonl --out runs/sir/eval_report

Each stage does nothing when its output is already there and keeps what a killed run
finished. An expected error is one line ``<prog>: error: ...`` and exit status 2.

This module is an entry point: nothing in the package imports it (it imports
:mod:`sir_pyg.cli`, which imports the stages).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

PROG = "python -m sir_pyg.pipeline"
DATA_STAGES = ("collect", "pretrain", "cache")
STAGES = (*DATA_STAGES, "train", "evaluate", "report")


def _int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse type: an integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


_positive, _non_negative = _int_at_least(1), _int_at_least(0)


def _setting(text: str) -> tuple[str, object]:
    """An argparse type: ``KEY=VALUE``, the value read as a YAML scalar (``0.5`` a number,
    ``null`` None, anything else a string)."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, yaml.safe_load(value) if value else ""
    except yaml.YAMLError:
        return key, value


def _evaluate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"{PROG} evaluate", description="rollouts of a checkpoint")
    p.add_argument("--checkpoint", required=True, help="Lightning checkpoint of PolicyModule")
    p.add_argument("--out", required=True, help="JSONL results file (appended to, resumed)")
    p.add_argument("--tasks", nargs="+", default=["lift"], help="task ids, families or 'all'")
    p.add_argument("--episodes", type=_positive, default=4, help="episodes per task")
    p.add_argument("--seeds", type=_non_negative, nargs="+", default=None)
    p.add_argument("--distractors", type=_non_negative, nargs="+", default=[0])
    p.add_argument("--workers", type=_positive, default=1, help="rollout processes")
    p.add_argument("--model", default="", help="model name in the records")
    p.add_argument("--train-seed", type=int, default=None)
    p.add_argument("--save-frames", action="store_true")
    p.add_argument("--compile", action="store_true", help="compile the inference paths")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--scene-graph",
        type=_setting,
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="scene-graph settings to replace for this evaluation (those that change how "
        "nodes are found or the encoders' precision, e.g. segmenter=PATH: a policy trained "
        "on the simulator's graphs run on predicted ones)",
    )
    return p


def _report_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"{PROG} report", description="report of rollout files")
    p.add_argument("rollouts", nargs="+", help="rollout JSONL files or folders of them")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--title", default=None)
    p.add_argument("--max-frames", type=_non_negative, default=4)
    return p


def _usage() -> str:
    return f"usage: {PROG} {{{','.join(STAGES)}}} ...  (see `{PROG} <stage> --help`)\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Run one stage; returns the exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        sys.stdout.write(_usage() + (__doc__ or ""))
        return 0 if args else 2
    stage, rest = args[0], args[1:]
    if stage not in STAGES:
        sys.stderr.write(_usage() + f"{PROG}: error: unknown stage {stage!r}\n")
        return 2
    from sir_pyg.debug import DEBUG_FLAG, debug_requested

    debug = debug_requested(rest)
    own = [a for a in rest if a != DEBUG_FLAG]  # the CLI stages take --debug themselves
    try:
        if stage == "train":
            from sir_pyg.cli import main as cli_main

            cli_main(["fit", *rest])
        elif stage in DATA_STAGES:
            from sir_pyg.cli import main as cli_main

            cli = cli_main(rest, run=False)
            cli.run_data_stages(upto=stage)  # type: ignore[attr-defined]
        elif stage == "evaluate":
            from sir_pyg.pipeline.evaluate import evaluate_checkpoint

            a = _evaluate_parser().parse_args(own)
            results = evaluate_checkpoint(
                a.checkpoint,
                a.out,
                tasks=a.tasks,
                episodes=a.episodes,
                seeds=a.seeds,
                distractors=a.distractors,
                workers=a.workers,
                model=a.model,
                train_seed=a.train_seed,
                save_frames=a.save_frames,
                compile=a.compile,
                progress=not a.no_progress,
                scene_graph=dict(a.scene_graph) or None,
            )
            print(results)
        else:
            from sir_pyg.pipeline.report import report_rollouts

            r = _report_parser().parse_args(own)
            html = report_rollouts(
                r.rollouts, r.out, title=r.title, max_frames_per_episode=r.max_frames
            )
            print(html)
    except (FileNotFoundError, ValueError, RuntimeError) as err:
        if debug:
            raise
        sys.stderr.write(f"{PROG} {stage}: error: {err}\n")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
