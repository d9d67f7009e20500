"""Frames/s to build scene graphs from observations (two 128×128 cameras, 2 CPU cores).

Observations are the project's synthetic ray-cast scenes (a table, robot, gripper and
five cubes), prepared before timing; encoders have random weights (speed does not depend
on them). Targets (issue "scene graphs"): label+boxes ≥ 2000, +crops ≥ 500, +points ≥ 300.
Three rates per configuration: one frame at a time (``transform(frame)``, the control
step), ``--batch`` frames per call (``apply_many``, as the dataset builds its cache in one
process), and the same in ``--processes`` spawned processes at once, each with
``torch threads // processes`` threads (summed: the cache build with
``build_workers=--processes``); the best of them as a fraction of the target. The crop
rows use the default ResNet8 (stem max-pool: stages at 16/8/4 pixels); the ``no stem
pool`` row is the same transform with ``ResNet8(stem_pool=False)`` (32/16/8 pixels, the
encoder before the pool), in the same run. Every timed loop runs under
:func:`sir_pyg.processes.no_full_gc`, as the cache build and the rollouts' control loop do
(a full garbage collection costs ~0.25 s here). For the configurations with a frozen
encoder (crops, points) a fourth number is the encoder alone on the ``--batch`` frames'
prepared inputs, in this process: a ceiling that no arrangement of the rest of the
transform can pass with these threads.

    python benchmarks/bench_scene_graphs.py [--seconds 5] [--processes 2]
        [--out results/scene_graphs.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from _machine import machine_info
from torch_geometric.transforms import BaseTransform

from sir_pyg.data.synthetic import synthetic_observation
from sir_pyg.data.transforms import EncodedViewTransform, apply_many, scene_graph_transform
from sir_pyg.data.vocabulary import LabelVocabulary
from sir_pyg.encoders.inference import resolve_precision
from sir_pyg.processes import no_full_gc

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


def make_transform(
    mods: tuple[str, ...], views: str, crop: str, point: str, precision: str
) -> BaseTransform:
    """The benchmark's transform of one configuration (encoder checkpoints by path)."""
    vocab = LabelVocabulary(
        ["table", "robot", "gripper", "cube"], aliases={f"cube_{i}": "cube" for i in range(9)}
    )
    return scene_graph_transform(
        mods,
        vocabulary=vocab,
        crop_encoder=crop,
        point_encoder=point,
        views=views,
        encoder_precision=precision,
    )


def _process_worker(
    spec: tuple[Any, ...], threads: int, seconds: float, barrier: Any, results: Any
) -> None:
    """One of the ``--processes`` workers: batched calls for ``seconds`` once all are ready."""
    torch.set_num_threads(threads)
    transform, batch_size, frames = make_transform(*spec[:5]), spec[5], spec[6]
    batch = [
        synthetic_observation(seed=i % frames, num_objects=5, size=128) for i in range(batch_size)
    ]
    with torch.inference_mode(), no_full_gc():
        apply_many(transform, batch)  # warm-up
        barrier.wait()
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            apply_many(transform, batch)
            count += len(batch)
    results.put((count, time.perf_counter() - start))


def in_processes(spec: tuple[Any, ...], processes: int, seconds: float) -> float:
    """Summed frames/s of ``processes`` spawned workers running at the same time."""
    ctx = multiprocessing.get_context("spawn")
    barrier, results = ctx.Barrier(processes), ctx.Queue()
    threads = max(1, torch.get_num_threads() // processes)
    workers = [
        ctx.Process(target=_process_worker, args=(spec, threads, seconds, barrier, results))
        for _ in range(processes)
    ]
    for w in workers:
        w.start()
    rates = [count / elapsed for count, elapsed in (results.get() for _ in workers)]
    for w in workers:
        w.join()
    return sum(rates)


def encoder_ceiling(transform: BaseTransform, batch: list[Any], seconds: float) -> float | None:
    """Frames/s of the transform's frozen encoders alone (summed time of each encoder
    stage over the prepared inputs of ``batch``), or ``None`` without an encoder."""
    stages = transform.transforms if hasattr(transform, "transforms") else [transform]
    samples, total = batch, 0.0
    for stage in stages:
        if isinstance(stage, EncodedViewTransform) and stage.encoder is not None:
            copies = [stage._copies(sample) for sample in samples]
            inputs = torch.cat(
                stage.inputs_many([(v, cam) for sample in copies for cam, v in sample.items()])
            )
            stage._encode(inputs)  # warm-up
            calls, start = 0, time.perf_counter()
            while calls < 1 or time.perf_counter() - start < seconds:
                stage._encode(inputs)
                calls += 1
            total += (time.perf_counter() - start) / calls
        samples = apply_many(stage, samples)
    return len(batch) / total if total else None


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
    parser.add_argument(
        "--processes",
        type=int,
        default=2,
        help="spawned processes of the third rate (the cache build's build_workers); 0 skips it",
    )
    parser.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    args = parser.parse_args()
    from sir_pyg.encoders import PointNetEncoder, ResNet8, save_encoder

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
    for name in args.cases:
        mods, views, crop, target = CASES[name]
        spec = (mods, views, crop_encoders[crop], point_encoder, args.precision)
        transform = make_transform(*spec)
        transform(frames[0])  # warm-up
        count, start = 0, time.perf_counter()
        with torch.inference_mode(), no_full_gc():
            while time.perf_counter() - start < args.seconds:
                transform(frames[count % len(frames)])
                count += 1
        rate = count / (time.perf_counter() - start)
        batch = [frames[i % len(frames)] for i in range(args.batch)]
        apply_many(transform, batch)  # warm-up
        batched, start = 0, time.perf_counter()
        with torch.inference_mode(), no_full_gc():
            while time.perf_counter() - start < args.seconds:
                apply_many(transform, batch)
                batched += len(batch)
        batched_rate = batched / (time.perf_counter() - start)
        with torch.inference_mode(), no_full_gc():
            ceiling = encoder_ceiling(transform, batch, args.seconds)
        parallel = (
            in_processes((*spec, args.batch, args.frames), args.processes, args.seconds)
            if args.processes > 0
            else None
        )
        results[name] = {
            "frames_per_s": rate,
            "frames": count,
            "batched_frames_per_s": batched_rate,
            "batched_frames": batched,
            "processes_frames_per_s": parallel,
            "encoder_alone_frames_per_s": ceiling,
            "target_frames_per_s": target,
            "fraction_of_target": max(rate, batched_rate, parallel or 0.0) / target,
        }
        both = f", {parallel:8.1f} in {args.processes} processes" if parallel else ""
        enc = f", encoder alone {ceiling:8.1f}" if ceiling else ""
        print(
            f"{name:>22}: {rate:8.1f} frames/s, {batched_rate:8.1f} batched{both}{enc}",
            flush=True,
        )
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
        "processes": args.processes,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=1))
    print(
        f"\n| configuration | frames/s, one at a time | frames/s, {args.batch} per call "
        f"| {args.batch} per call in {args.processes} processes | encoder alone "
        f"| target | × target |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, r in results.items():
        print(
            f"| {name} | {r['frames_per_s']:.0f} | {r['batched_frames_per_s']:.0f} "
            f"| {_rate(r['processes_frames_per_s'])} "
            f"| {_rate(r['encoder_alone_frames_per_s'])} "
            f"| {r['target_frames_per_s']} | {r['fraction_of_target']:.2f} |"
        )


def _rate(value: float | None) -> str:
    return "–" if value is None else f"{value:.0f}"


if __name__ == "__main__":
    main()
