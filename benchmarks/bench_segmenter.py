"""The RGB-D segmenter against the simulator's instance segmentation: quality of the
predicted node sets and inference time per frame, in one run.

Trains :func:`sir_pyg.pretrain.segmenter.train_segmenter` on a demo file (or reuses the
checkpoint when it holds a run with the same settings), then evaluates
:class:`~sir_pyg.data.transforms.PredictedInstances` against
:class:`~sir_pyg.data.transforms.ExtractInstances` (the ground truth) on held-out demos:
the training run's validation demos of the same file, or every demo of ``--holdout``; with
``--distractors``, also on that file (its distractor objects are labels the segmenter
never saw: their ground-truth nodes are left out of the metrics, and predictions matched
to one are counted as ``distractor_confusions``). Metrics
(:class:`~sir_pyg.pretrain.segmenter_quality.SegmentationQuality`): mask IoU and box AP at
IoU 0.5 per label and their means, node-set accuracy per view and per frame, and the share
of relevant ground-truth instances with a matched node. Timing: one frame at a time (the
control step) of both transforms on the same frames, for ``--seconds`` each, and the ratio;
``PredictedInstances`` gets the frames without their segmentation, as on a robot (no
ground-truth matching).

    python benchmarks/bench_segmenter.py data/tabletop_lift.hdf5 [--holdout FILE]
        [--distractors FILE] [--checkpoint data/encoders/segmenter.pt] [--epochs 15]
        [--every 5] [--eval-every 5] [--seconds 10] [--out results/segmenter.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import torch
from _machine import machine_info

from sir_pyg import constants as c
from sir_pyg.data.datamodule import split_demos
from sir_pyg.data.hdf5 import DemoReader
from sir_pyg.data.observation import Observation
from sir_pyg.data.transforms import ExtractInstances
from sir_pyg.data.transforms.predicted_instances import (
    MATCHED_INSTANCE,
    PredictedInstances,
)
from sir_pyg.encoders.checkpoint import read_checkpoint
from sir_pyg.encoders.inference import for_inference
from sir_pyg.encoders.instance_segmenter import (
    COMPONENT_RULES,
    SEGMENTER_ARCHS,
    InstanceSegmenter,
    load_segmenter,
)
from sir_pyg.pretrain.segmenter import SegmenterTraining, train_segmenter
from sir_pyg.pretrain.segmenter_quality import SegmentationQuality
from sir_pyg.processes import no_full_gc

RESULTS = Path(__file__).resolve().parent / "results" / "segmenter.json"


def read_frames(
    path: Path, demos: list[str] | None, every: int, cameras: list[str] | None
) -> list[Observation]:
    """Steps ``0, every, ...`` of ``demos`` (default: all) of a demo file."""
    with DemoReader(path) as reader:
        keys = list(reader.demo_keys) if demos is None else demos
        return [
            obs
            for demo in keys
            for obs in reader.iter_observations(demo, every, cameras, validate=True)
        ]


def known_only(views: dict[str, Any], labels: set[str]) -> dict[str, Any]:
    """The ground-truth node sets cut to the segmenter's labels."""
    out = {}
    for cam, view in views.items():
        keep = [i for i, n in enumerate(view[c.NAMES]) if n in labels]
        out[cam] = {
            "names": [view[c.NAMES][i] for i in keep],
            "mask": view.mask[keep],
            "box": view.box[keep],
            "relevant": view.relevant[keep],
            "instance": view.instance[keep],
        }
    return out


def evaluate(
    frames: list[Observation], predicted: PredictedInstances, truth: ExtractInstances
) -> dict[str, Any]:
    """Quality of ``predicted`` against ``truth`` on ``frames``."""
    labels = set(predicted.labels)
    quality = SegmentationQuality()
    relevant = found = confusions = 0
    with no_full_gc():
        for obs in frames:
            want = truth(obs)
            got = predicted(obs)
            cut = known_only(want, labels)
            quality.update(got, cut)
            for cam, view in want.items():
                matched = set(got[cam][MATCHED_INSTANCE].tolist())
                known_ids = set(cut[cam]["instance"].tolist())
                for inst, rel in zip(view.instance.tolist(), view.relevant.tolist()):
                    if rel and inst in known_ids:
                        relevant += 1
                        found += int(inst in matched)
                confusions += len(matched - known_ids - {-1})
    out = quality.compute()
    out["relevant_recall"] = found / relevant if relevant else math.nan
    out["relevant_instances"] = relevant
    out["distractor_confusions"] = confusions
    return out


def without_segmentation(obs: Observation) -> Observation:
    frames = {cam: dataclasses.replace(f, segmentation=None) for cam, f in obs.cameras.items()}
    return dataclasses.replace(obs, cameras=frames)


def time_per_frame(transform: Any, frames: list[Observation], seconds: float) -> float:
    """Seconds per frame of ``transform(frame)``, one frame per call, for ``seconds``."""
    transform(frames[0])  # warm-up
    n = 0
    with no_full_gc():
        start = time.perf_counter()
        while True:
            transform(frames[n % len(frames)])
            n += 1
            elapsed = time.perf_counter() - start
            if elapsed >= seconds and n >= len(frames):
                return elapsed / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("train_file", type=Path, help="the demo file to train on")
    parser.add_argument("--holdout", type=Path, help="a demo file of held-out demos")
    parser.add_argument("--distractors", type=Path, help="a demo file with distractors")
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=Path("data/encoders/segmenter.pt"),
        help="the segmenter checkpoint (trained when missing)",
    )
    defaults = SegmenterTraining()
    parser.add_argument("--epochs", type=int, default=defaults.epochs)
    parser.add_argument("--every", type=int, default=defaults.every)
    parser.add_argument(
        "--max-frames", type=int, default=defaults.max_frames, help="demo steps at most"
    )
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--arch", choices=SEGMENTER_ARCHS, default=defaults.arch)
    parser.add_argument("--stem-stride", type=int, choices=(1, 2), default=defaults.stem_stride)
    parser.add_argument("--rgb-only", action="store_true", help="train without depth")
    parser.add_argument("--cameras", nargs="+", default=None)
    parser.add_argument("--eval-every", type=int, default=5, help="step stride of evaluation")
    parser.add_argument("--min-confidence", type=float, default=0.5)
    parser.add_argument("--components", choices=COMPONENT_RULES, default="all")
    parser.add_argument("--seconds", type=float, default=10.0, help="timing per transform")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    settings = dataclasses.replace(
        defaults,
        epochs=args.epochs,
        every=args.every,
        max_frames=args.max_frames,
        batch_size=args.batch_size,
        arch=args.arch,
        stem_stride=args.stem_stride,
        use_depth=not args.rgb_only,
    )
    if args.cameras is None:
        # The file's cameras by name, as the pipeline's pretrain stage records them (its
        # scene-graph cameras): either then reuses the other's checkpoint.
        with DemoReader(args.train_file) as reader:
            args.cameras = list(reader.cameras(reader.demo_keys[0]))
    existed = args.checkpoint.exists()
    start = time.perf_counter()
    train_segmenter(args.train_file, args.checkpoint, settings, cameras=args.cameras)
    train_s = None if existed else time.perf_counter() - start
    meta = read_checkpoint(args.checkpoint)["meta"]
    # The inference copy PredictedInstances makes of a checkpoint path (BatchNorms folded).
    segmenter = for_inference(load_segmenter(args.checkpoint))
    assert isinstance(segmenter, InstanceSegmenter)

    with DemoReader(args.train_file) as reader:
        demos = list(reader.demo_keys)
    _, val_demos = split_demos(demos, settings.val_fraction, settings.seed)
    sets: dict[str, list[Observation]] = {}
    if args.holdout is not None:
        sets["holdout"] = read_frames(args.holdout, None, args.eval_every, args.cameras)
    elif val_demos:
        sets["validation demos"] = read_frames(
            args.train_file, val_demos, args.eval_every, args.cameras
        )
    else:
        sys.exit("no held-out demo: pass --holdout or a file with at least two demos")
    if args.distractors is not None:
        sets["distractors"] = read_frames(args.distractors, None, args.eval_every, args.cameras)

    truth = ExtractInstances(args.cameras)
    predicted = PredictedInstances(
        segmenter,
        args.cameras,
        min_confidence=args.min_confidence,
        components=args.components,
    )
    quality = {name: evaluate(frames, predicted, truth) for name, frames in sets.items()}
    timing_frames = next(iter(sets.values()))[:32]
    truth_s = time_per_frame(truth, timing_frames, args.seconds)
    predicted_s = time_per_frame(
        predicted, [without_segmentation(f) for f in timing_frames], args.seconds
    )

    result = {
        "meta": {
            "command": " ".join(["benchmarks/bench_segmenter.py", *sys.argv[1:]]),
            **machine_info(),
            "torch_threads": torch.get_num_threads(),
            "checkpoint": str(args.checkpoint),
            "segmenter": repr(segmenter),
            "training": meta.get("training"),
            "data": meta.get("data"),
            "trained_in_this_run": train_s is not None,
        },
        "train_s": train_s,
        "val_pixel_iou": meta.get("val_iou"),
        "quality": quality,
        "timing": {
            "extract_instances_ms_per_frame": truth_s * 1e3,
            "predicted_instances_ms_per_frame": predicted_s * 1e3,
            "ratio": predicted_s / truth_s,
            "frames": len(timing_frames),
            "views_per_frame": len(timing_frames[0].cameras)
            if args.cameras is None
            else len(args.cameras),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, allow_nan=True))

    print(f"segmenter: {segmenter!r}")
    if train_s is not None:
        print(f"trained in {train_s:.0f} s ({meta['steps']} steps)")
    for name, q in quality.items():
        frames = len(sets[name])
        print(f"\n{name}: {frames} frames, {q['views']} views")
        print("| label | mask IoU | box AP@0.5 |")
        print("|---|---|---|")
        for label in sorted(set(q["mask_iou"]) | set(q["box_ap"])):
            iou = q["mask_iou"].get(label, math.nan)
            ap = q["box_ap"].get(label, math.nan)
            print(f"| {label} | {iou:.3f} | {ap:.3f} |")
        print(f"| **mean** | {q['mean_mask_iou']:.3f} | {q['mean_box_ap']:.3f} |")
        print(
            f"node-set accuracy: views {q['node_set_accuracy']:.3f}, frames "
            f"{q['frame_node_set_accuracy']:.3f}; relevant recall {q['relevant_recall']:.3f}; "
            f"distractor confusions {q['distractor_confusions']}"
        )
    t = result["timing"]
    print(
        f"\nper frame: ExtractInstances {t['extract_instances_ms_per_frame']:.2f} ms, "
        f"PredictedInstances {t['predicted_instances_ms_per_frame']:.2f} ms "
        f"(ratio {t['ratio']:.1f}×, {torch.get_num_threads()} threads)"
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
