"""Frames/s to build scene graphs from observations (two 128×128 cameras, 2 CPU cores).

Observations are the project's synthetic ray-cast scenes (a table, robot, gripper and
five cubes), prepared before timing; encoders have random weights (speed does not depend
on them). Targets (issue "scene graphs"): label+boxes ≥ 2000, +crops ≥ 500, +points ≥ 300.
Two rates per configuration: one frame at a time (``transform(frame)``, the control step)
and ``--batch`` frames per call (``apply_many``, as the dataset builds its cache), and
the better of the two as a fraction of the target. The crop rows use the default ResNet8
(stem max-pool: stages at 16/8/4 pixels); the ``no stem pool`` row is the same transform
with ``ResNet8(stem_pool=False)`` (32/16/8 pixels, the encoder before the pool), in the
same run.

    python benchmarks/bench_scene_graphs.py [--seconds 5] [--out results/scene_graphs.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch
from _machine import machine_info

from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms import apply_many, scene_graph_transform
from sir_pyg.data.vocabulary import LabelVocabulary
from sir_pyg.encoders.inference import resolve_precision

RESULTS = Path(__file__).resolve().parent / "results" / "scene_graphs.json"
# name: (modalities, views, crop encoder, target frames/s)
CASES = {
    "label+box, split": (("label", "box"), "split", "pooled", 2000),
    "label+box, fusion": (("label", "box"), "fusion", "pooled", 2000),
    "crop+box, split": (("box", "crop"), "split", "pooled", 500),
    "crop+box, fusion": (("box", "crop"), "fusion", "pooled", 500),
    "crop+box, split, no stem pool": (("box", "crop"), "split", "no_pool", 500),
    "label+points, split": (("label", "points"), "split", "pooled", 300),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--frames", type=int, default=32, help="distinct observations")
    parser.add_argument(
        "--batch", type=int, default=32, help="frames per apply_many call (the cache build's)"
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument(
        "--precision",
        default="auto",
        choices=["auto", "float32", "bfloat16"],
        help="encoder precision (scene_graph.encoder_precision; the data module's default: auto)",
    )
    args = parser.parse_args()
    from sir_pyg.encoders import PointNetEncoder, ResNet8, save_encoder

    vocab = LabelVocabulary(
        ["table", "robot", "gripper", "cube"], aliases={f"cube_{i}": "cube" for i in range(9)}
    )
    # Checkpoint paths, as the data module and the rollout agent pass them (the transforms
    # load them as inference copies: sir_pyg.encoders.inference).
    tmp = Path(tempfile.mkdtemp(prefix="bench_scene_graphs_"))
    crop_encoders = {
        "pooled": str(save_encoder(ResNet8(embedding_dim=37), tmp / "crop.pt")),
        "no_pool": str(save_encoder(ResNet8(embedding_dim=37, stem_pool=False), tmp / "c0.pt")),
    }
    point_encoder = str(save_encoder(PointNetEncoder(embedding_dim=64), tmp / "points.pt"))
    frames = [synthetic_observation(seed=i, num_objects=5, size=128) for i in range(args.frames)]
    results = {}
    for name, (mods, views, crop, target) in CASES.items():
        transform = scene_graph_transform(
            mods,
            vocabulary=vocab,
            crop_encoder=crop_encoders[crop],
            point_encoder=point_encoder,
            views=views,
            encoder_precision=args.precision,
        )
        transform(frames[0])  # warm-up
        count, start = 0, time.perf_counter()
        with torch.inference_mode():
            while time.perf_counter() - start < args.seconds:
                transform(frames[count % len(frames)])
                count += 1
        rate = count / (time.perf_counter() - start)
        batch = [frames[i % len(frames)] for i in range(args.batch)]
        apply_many(transform, batch)  # warm-up
        batched, start = 0, time.perf_counter()
        with torch.inference_mode():
            while time.perf_counter() - start < args.seconds:
                apply_many(transform, batch)
                batched += len(batch)
        batched_rate = batched / (time.perf_counter() - start)
        results[name] = {
            "frames_per_s": rate,
            "frames": count,
            "batched_frames_per_s": batched_rate,
            "batched_frames": batched,
            "target_frames_per_s": target,
            "fraction_of_target": max(rate, batched_rate) / target,
        }
        print(f"{name:>22}: {rate:8.1f} frames/s, {batched_rate:8.1f} batched", flush=True)
    shutil.rmtree(tmp)
    meta = {
        "command": " ".join(sys.argv),
        **machine_info(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset)"),
        "torch_threads": torch.get_num_threads(),
        "encoder_precision": args.precision,
        "encoder_dtype": str(resolve_precision(args.precision)),
        "image_size": 128,
        "cameras": 2,
        "batch": args.batch,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=1))
    print(
        f"\n| configuration | frames/s, one at a time | frames/s, {args.batch} per call "
        "| target | × target |"
    )
    print("|---|---|---|---|---|")
    for name, r in results.items():
        print(
            f"| {name} | {r['frames_per_s']:.0f} | {r['batched_frames_per_s']:.0f} "
            f"| {r['target_frames_per_s']} | {r['fraction_of_target']:.2f} |"
        )


if __name__ == "__main__":
    main()
