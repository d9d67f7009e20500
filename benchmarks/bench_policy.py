"""Policy budgets: control-step latency and training samples/s (issue 5, "Budgets").

1. **Control-step latency** of the default config (``conf/sir.yaml``: crop (ResNet8, 37-d)
   + box nodes, Split-View over two 128×128 cameras, SIR graph encoder, 10-step diffusion
   head, proprioception): one :meth:`PolicyAgent.plan` call, observation → scene graph →
   action chunk, p50 / p99 over ``--steps`` control steps, with the breakdown transform
   (scene graph + sample fields + collate) / policy (observation encoder, head sampling).
   Targets: p50 ≤ 20 ms, p99 ≤ 40 ms on 2 cores. Also label+box nodes (a cheaper
   transform) and the BC-Transformer head.
2. **Training samples/s** (forward + backward + gradient clipping + AdamW step, batches of
   64) of every graph variant (``none`` = fc_graph, ``random``, ``naive``, ``threshold``,
   ``topk``, ``sir``) with the diffusion head, the BC-Transformer head and the image /
   point-cloud baselines, with ratios against the ``sir`` row of the same run.

Observations are real renders of the embedded suite (``lift_red_cube``, small random
actions), collected first in a child process (rendering is not part of the control step;
the timing process never opens a GL context, and importing triton, which torch_geometric
pulls in, after ``make_env`` has created its renderer segfaults). The crop encoder has
random weights and the action statistics are ``[-1, 1]`` (weights do not change the
latency). The goal embedding is computed once per instruction, as in rollouts
(:class:`EmbeddingCache`).

    python benchmarks/bench_policy.py                         # ~3.5 min on 2 cores
    python benchmarks/bench_policy.py --steps 200 --threads 2 --rows sir label+box
    python benchmarks/bench_policy.py --omp-wait-policy inherit --out /tmp/policy.json
    python benchmarks/bench_policy.py --profile               # torch.profiler of a step

Writes ``benchmarks/results/policy.json`` (resumable: finished measurements are kept and
skipped on re-run unless ``--fresh``) and prints markdown tables.
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import pickle
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from _machine import machine_info

if TYPE_CHECKING:
    from sir_pyg.data.observation import Observation
    from sir_pyg.data.scene_graph_config import SceneGraphConfig
    from sir_pyg.text import TextEncoder
    from sir_pyg.training import PolicyModule

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results" / "policy.json"
CONFIG = ROOT / "conf" / "sir.yaml"
TASK = "lift_red_cube"
BATCH = 64
ACTION_DIM = 7
LATENCY_TARGET_MS = {"p50": 20.0, "p99": 40.0}
ANCHOR = "sir"


@dataclass(frozen=True)
class Row:
    """One benchmarked configuration: overrides of ``conf/sir.yaml``."""

    title: str
    observation: str = "graph"
    head: str = "diffusion"
    graph: dict[str, Any] = field(default_factory=dict)
    encoder: dict[str, Any] = field(default_factory=dict)
    modalities: tuple[str, ...] | None = None  # None: the config's
    latency: bool = False
    train: bool = False
    compile: bool = False  # PolicyAgent(compile=True): the sampler and graph encoder compiled
    policy_threads: int | None = None  # PolicyAgent(policy_threads=...); None: the process's
    precision: str | None = None  # scene_graph.encoder_precision; None: the config's
    fused_adamw: bool = True  # PolicyModule.build_optimizer's fused AdamW (False: the loop)
    # Nodes from the RGB-D segmenter (--segmenter) on frames without their segmentation,
    # as on a robot (PredictedInstances in place of ExtractInstances).
    predicted: bool = False


ROWS: dict[str, Row] = {
    "sir": Row("sir: crop+box, diffusion (default)", latency=True, train=True),
    "sir+float32": Row(
        "sir: crop+box, diffusion (default), float32 crop encoder",
        latency=True,
        precision="float32",
    ),
    "sir+compile": Row(
        "sir: crop+box, diffusion (default), compiled agent", latency=True, compile=True
    ),
    "sir+compile+policy1t": Row(
        "sir: crop+box, diffusion (default), compiled agent, policy at 1 thread",
        latency=True,
        compile=True,
        policy_threads=1,
    ),
    "sir+adamw_loop": Row(
        "sir: crop+box, diffusion (default), per-tensor AdamW loop",
        train=True,
        fused_adamw=False,
    ),
    "sir+predicted": Row(
        "sir: crop+box, diffusion (default), predicted graphs (RGB-D segmenter)",
        latency=True,
        predicted=True,
    ),
    "label+box": Row("sir: label+box, diffusion", modalities=("label", "box"), latency=True),
    "bc_transformer": Row(
        "sir: crop+box, BC-Transformer", head="bc_transformer", latency=True, train=True
    ),
    "none": Row("none (fc_graph)", graph={"variant": "none"}, train=True),
    "random": Row("random", graph={"variant": "random"}, train=True),
    "naive": Row("naive, k=3", graph={"variant": "naive", "k": 3}, train=True),
    "threshold": Row("threshold", graph={"variant": "threshold"}, train=True),
    "topk": Row("topk, k=3", graph={"variant": "topk", "k": 3}, train=True),
    "image": Row("image (ResNet18, fine-tuned)", observation="image", train=True),
    # 32 patches: DiffusionHead takes at most 64 condition tokens (64 patches + goal +
    # proprioception would be 66).
    "pointcloud": Row(
        "pointcloud (FPV-Net, 32 patches × 32 points of 1024)",
        observation="pointcloud",
        encoder={"num_patches": 32},
        train=True,
    ),
}


# -- observations (child process: the only one that renders) ------------------------------
def _collect_worker(out: str, frames: int, seed: int) -> None:
    from sir_pyg.envs.make_env import make_env

    env = make_env(TASK, seed=seed)
    obs = env.reset()
    rng = np.random.default_rng(seed)
    observations = [obs]
    while len(observations) < frames:
        action = rng.uniform(-0.3, 0.3, size=env.action_dim)
        obs, _, done, _ = env.step(action, observe=True)
        observations.append(obs)
        if done:
            observations.append(env.reset())
    env.close()
    with open(out, "wb") as f:
        pickle.dump(observations[:frames], f)


def collect_observations(frames: int, seed: int, timeout: float) -> list[Observation]:
    """``frames`` distinct observations of the embedded suite, rendered in a child process."""
    with tempfile.TemporaryDirectory(prefix="bench_policy_") as tmp:
        out = Path(tmp) / "observations.pkl"
        cmd = [sys.executable, __file__, "--collect-worker", str(out), str(frames), str(seed)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
        if proc.returncode != 0 or not out.is_file():
            tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-5:])
            raise RuntimeError(f"observation collection failed (exit {proc.returncode}):\n{tail}")
        with out.open("rb") as f:
            observations: list[Observation] = pickle.load(f)
    return observations


# -- models -------------------------------------------------------------------------------
@dataclass
class Setup:
    """What every row shares: the config, the observations, the goal encoder."""

    model_args: dict[str, Any]
    scene_graph: dict[str, Any]
    grad_clip: float | None
    observations: list[Observation]
    text: TextEncoder
    crop_encoder: str
    labels: tuple[str, ...]
    proprio_dim: int
    segmenter: str | None = None


def scene_graph_config(setup: Setup, row: Row) -> SceneGraphConfig:
    from sir_pyg.data.scene_graph_config import SceneGraphConfig

    sg: dict[str, Any] = {
        k: tuple(v) if isinstance(v, list) else v for k, v in setup.scene_graph.items()
    }
    sg["crop_encoder"] = setup.crop_encoder
    if row.modalities is not None:
        sg["modalities"] = row.modalities
    if row.precision is not None:
        sg["encoder_precision"] = row.precision
    if "label" in sg["modalities"]:
        sg["labels"] = setup.labels
    if "crop" not in sg["modalities"]:
        sg["crop_encoder"], sg["crop_dim"] = None, 0
    if row.predicted:
        if setup.segmenter is None:
            raise ImportError("no segmenter checkpoint (--segmenter)")  # recorded as skipped
        sg["segmenter"] = setup.segmenter
    return SceneGraphConfig(**sg)


def without_segmentation(observations: list[Observation]) -> list[Observation]:
    """The frames as an RGB-D camera gives them: no instance segmentation."""
    import dataclasses

    return [
        dataclasses.replace(
            o,
            cameras={
                name: dataclasses.replace(cam, segmentation=None) for name, cam in o.cameras.items()
            },
        )
        for o in observations
    ]


def build_module(setup: Setup, row: Row, sg: SceneGraphConfig) -> PolicyModule:
    """The :class:`PolicyModule` the training job builds for ``row`` (CLI links filled in)."""
    import torch

    from sir_pyg.training import PolicyModule

    args = copy.deepcopy(setup.model_args)
    args["observation"] = row.observation
    args["head"] = row.head
    args["graph"] = {**args.get("graph", {}), **row.graph}
    args["encoder"] = {**(args.get("encoder") or {}), **row.encoder}
    if row.head == "bc_transformer":  # the head's settings of its experiment config
        overlay = yaml.safe_load((ROOT / "conf" / "heads" / "bc_transformer.yaml").read_text())
        args["bc_transformer"] = overlay["model"]["init_args"]["bc_transformer"]
    views = ["fusion"] if sg.views == "fusion" else list(sg.cameras)
    if row.observation != "graph":
        args.pop("graph")
    module = PolicyModule(
        **args,
        node_dim=sg.node_dim if row.observation == "graph" else 0,
        edge_dim=sg.edge_dim if row.observation == "graph" else 0,
        goal_dim=setup.text.dim,
        action_dim=ACTION_DIM,
        proprio_dim=setup.proprio_dim,
        views=views,
        scene_graph=sg,
        text_encoder=setup.text.name,
    )
    module.policy.normalizer.set_stats(min=-torch.ones(ACTION_DIM), max=torch.ones(ACTION_DIM))
    return module


# -- latency ------------------------------------------------------------------------------
class _Timer:
    """Wraps a callable and records the seconds of each call."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.times: list[float] = []

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = self.fn(*args, **kwargs)
        self.times.append(time.perf_counter() - start)
        return out


def _stats_ms(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    return {
        "p50": float(np.percentile(ms, 50)),
        "p99": float(np.percentile(ms, 99)),
        "mean": float(ms.mean()),
        "max": float(ms.max()),
    }


def measure_latency(setup: Setup, row: Row, steps: int, warmup: int) -> dict[str, Any]:
    """p50/p99 (ms) of ``PolicyAgent.plan`` and of its parts, over ``steps`` control steps."""
    from sir_pyg.policies.agent import PolicyAgent

    sg = scene_graph_config(setup, row)
    module = build_module(setup, row, sg)
    agent = PolicyAgent(
        module.policy, sg, setup.text, compile=row.compile, policy_threads=row.policy_threads
    )
    frames = without_segmentation(setup.observations) if row.predicted else setup.observations
    start = time.perf_counter()
    agent.plan(frames[0])  # compiles the sampler and graph encoder of a compiled agent
    first_ms = (time.perf_counter() - start) * 1e3
    for i in range(1, warmup):
        agent.plan(frames[i % len(frames)])
    # Instance-attribute wrappers: plan() calls self.batch, policy.encode, head.sample.
    stages = {f"transform/{type(s).__name__}": _Timer(s) for s in agent.transform.transforms}
    agent.transform.transforms = list(stages.values())
    parts = {
        "transform": _Timer(agent.batch),
        "policy/encode": _Timer(agent.policy.encode),
        "policy/head": _Timer(agent.policy.head.sample),
    }
    agent.batch = parts["transform"]  # type: ignore[method-assign]
    agent.policy.encode = parts["policy/encode"]  # type: ignore[method-assign]
    agent.policy.head.sample = parts["policy/head"]  # type: ignore[method-assign]
    total: list[float] = []
    nodes = []
    for i in range(steps):
        start = time.perf_counter()
        chunk, sub = agent.plan(frames[i % len(frames)])
        total.append(time.perf_counter() - start)
        nodes.append(sum(len(v.names) for v in sub.values()))
    policy = [t - b for t, b in zip(total, parts["transform"].times)]
    breakdown = {k: _stats_ms(t.times) for k, t in {**parts, **stages}.items()}
    breakdown["policy"] = _stats_ms(policy)
    return {
        "steps": steps,
        "total_ms": _stats_ms(total),
        "breakdown_ms": breakdown,
        "chunk_shape": list(chunk.shape),
        "nodes_per_step": float(np.mean(nodes)),
        "first_step_ms": first_ms,
        "compiled": agent.compiled,
        "parameters": sum(p.numel() for p in module.parameters()),
    }


def profile_step(setup: Setup, steps: int, top: int) -> str:
    """torch.profiler table (self CPU time) of ``steps`` control steps of the default row."""
    import torch

    from sir_pyg.policies.agent import PolicyAgent

    row = ROWS[ANCHOR]
    sg = scene_graph_config(setup, row)
    agent = PolicyAgent(build_module(setup, row, sg).policy, sg, setup.text)
    frames = setup.observations
    for i in range(3):
        agent.plan(frames[i])
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for i in range(steps):
            with torch.profiler.record_function("transform"):
                batch = agent.batch(frames[i % len(frames)])
            with torch.profiler.record_function("policy.plan"):
                agent.policy.plan(batch, generator=agent.generator)
    table: str = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top)
    return table


# -- training -----------------------------------------------------------------------------
def training_batch(setup: Setup, row: Row, sg: SceneGraphConfig, size: int) -> Any:
    """A batch of ``size`` training samples of the observations, through the row's
    transform and :func:`with_sample_fields` (random action chunks, all valid)."""
    import torch
    from torch_geometric.data import Batch

    from sir_pyg.data.transforms import ImageObservation, PointCloudObservation, apply_many
    from sir_pyg.data.window_dataset import with_sample_fields
    from sir_pyg.text.base import EmbeddingCache

    cams = list(sg.cameras)
    frames = [setup.observations[i % len(setup.observations)] for i in range(size)]
    transform: Any
    if row.observation == "graph":
        transform, single = sg.build_transform(), sg.views == "fusion"
    elif row.observation.startswith("image"):
        transform, single = ImageObservation(cams), True
    else:
        transform, single = PointCloudObservation(cams), True
    with torch.no_grad():
        outs = apply_many(transform, frames)
    gen = np.random.default_rng(0)
    goals = EmbeddingCache(setup.text)
    chunk = int(setup.model_args.get("chunk", 10))
    samples = []
    for i, (frame, out) in enumerate(zip(frames, outs)):
        action = gen.uniform(-1, 1, size=(chunk, ACTION_DIM)).astype(np.float32)
        samples.append(
            with_sample_fields(
                out,
                single,
                goals[frame.instruction],
                proprio=frame.proprio,
                action=action,
                action_mask=np.ones(len(action), dtype=bool),
                step=i,
            )
        )
    if single:
        return Batch.from_data_list(samples)
    return {v: Batch.from_data_list([s[v] for s in samples]) for v in samples[0]}


def measure_training(setup: Setup, row: Row, seconds: float, size: int) -> dict[str, Any]:
    """Samples/s of forward + backward + clip + AdamW steps on one batch of ``size``."""
    import torch

    sg = scene_graph_config(setup, row)
    module = build_module(setup, row, sg).train()
    batch = training_batch(setup, row, sg, size)
    params = [p for p in module.parameters() if p.requires_grad]
    opt = module.build_optimizer()  # the training job's optimizer (fused AdamW)
    if not row.fused_adamw:  # PyTorch's default on CPU, for the ratio
        opt = torch.optim.AdamW(params, **{k: opt.defaults[k] for k in ("lr", "weight_decay")})

    def step() -> float:
        loss, _ = module.policy(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if setup.grad_clip:
            torch.nn.utils.clip_grad_norm_(params, setup.grad_clip)
        opt.step()
        return float(loss.detach())

    step()  # warm-up (allocator, lazy inits)
    steps, start, losses = 0, time.perf_counter(), []
    while steps < 2 or time.perf_counter() - start < seconds:
        losses.append(step())
        steps += 1
    elapsed = time.perf_counter() - start
    return {
        "steps": steps,
        "batch": size,
        "seconds_per_step": elapsed / steps,
        "samples_per_s": size * steps / elapsed,
        "final_loss": losses[-1],
        "parameters": sum(p.numel() for p in params),
    }


# -- driver -------------------------------------------------------------------------------
def _setup(args: argparse.Namespace, tmp: Path) -> Setup:
    import torch

    from sir_pyg.encoders import ResNet8, save_encoder
    from sir_pyg.text import make_text_encoder

    cfg = yaml.safe_load(args.config.read_text())
    try:
        model_args = dict(cfg["model"]["init_args"])
        scene_graph = dict(cfg["data"]["init_args"]["scene_graph"])
    except (KeyError, TypeError) as err:
        raise ValueError(
            f"{args.config}: needs model.init_args and data.init_args.scene_graph ({err})"
        ) from None
    t0 = time.perf_counter()
    observations = collect_observations(args.frames, args.seed, args.timeout)
    print(f"collected {len(observations)} observations in {time.perf_counter() - t0:.1f} s")
    torch.manual_seed(0)
    crop = tmp / "crop_resnet8.pt"
    save_encoder(ResNet8(embedding_dim=int(scene_graph.get("crop_dim", 37))), crop)
    labels = tuple(sorted({n for o in observations for n in o.id_to_name.values()}))
    proprio = observations[0].proprio
    if proprio is None:
        raise ValueError(f"the {TASK} observations carry no proprioception")
    return Setup(
        model_args=model_args,
        scene_graph=scene_graph,
        grad_clip=(cfg.get("trainer") or {}).get("gradient_clip_val"),
        observations=observations,
        text=make_text_encoder(args.text_encoder),
        crop_encoder=str(crop),
        labels=labels,
        proprio_dim=len(proprio),
        segmenter=str(args.segmenter) if args.segmenter is not None else None,
    )


def _run(fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    try:
        return fn()
    except ImportError as err:
        return {"skipped": f"does not import: {err}"}
    except Exception as err:  # recorded in the results; the run goes on
        return {"error": f"{type(err).__name__}: {str(err).splitlines()[0][:300]}"}


def _save(out: Path, meta: dict[str, Any], results: dict[str, Any]) -> None:
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"meta": meta, "results": results}, indent=1, sort_keys=True))
    tmp.replace(out)  # atomic: a killed run keeps every finished measurement


def _note(r: dict[str, Any]) -> str | None:
    return r.get("skipped") or r.get("error")


def latency_table(results: dict[str, Any]) -> str:
    lines = [
        "| configuration | threads | p50 ms | p99 ms | transform p50 | policy p50 "
        "(encode / head) | nodes/step |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, r in results.items():
        kind, name, threads = key.split("|")
        if kind != "latency":
            continue
        title = ROWS[name].title if name in ROWS else name
        note = _note(r)
        if note:
            lines.append(f"| {title} | {threads} | {note} | | | | |")
            continue
        b, t = r["breakdown_ms"], r["total_ms"]
        lines.append(
            f"| {title} | {threads} | {t['p50']:.1f} | {t['p99']:.1f} | "
            f"{b['transform']['p50']:.1f} | {b['policy']['p50']:.1f} "
            f"({b['policy/encode']['p50']:.1f} / {b['policy/head']['p50']:.1f}) | "
            f"{r['nodes_per_step']:.1f} |"
        )
    return "\n".join(lines)


def training_table(results: dict[str, Any]) -> str:
    lines = ["| variant | threads | samples/s | × sir | s/step |", "|---|---|---|---|---|"]
    for key, r in results.items():
        kind, name, threads = key.split("|")
        if kind != "train":
            continue
        title = ROWS[name].title if name in ROWS else name
        note = _note(r)
        if note:
            lines.append(f"| {title} | {threads} | {note} | | |")
            continue
        base = results.get(f"train|{ANCHOR}|{threads}", {}).get("samples_per_s")
        ratio = f"×{r['samples_per_s'] / base:.2f}" if base else "–"
        lines.append(
            f"| {title} | {threads} | {r['samples_per_s']:.1f} | {ratio} | "
            f"{r['seconds_per_step']:.2f} |"
        )
    return "\n".join(lines)


def _ordered(results: dict[str, Any]) -> dict[str, Any]:
    order = {name: i for i, name in enumerate(ROWS)}

    def key(k: str) -> tuple[int, int, int]:
        kind, name, threads = k.split("|")
        return (kind != "latency", order.get(name, len(order)), int(threads.rstrip("t")))

    return {k: results[k] for k in sorted(results, key=key)}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=100, help="timed control steps per row")
    parser.add_argument("--seconds", type=float, default=4.0, help="timed training seconds per row")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch threads")
    parser.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--fresh", action="store_true", help="ignore earlier results in --out")
    parser.add_argument("--config", type=Path, default=CONFIG, help="the default job's config")
    parser.add_argument("--frames", type=int, default=BATCH, help="distinct observations")
    parser.add_argument("--batch", type=int, default=BATCH, help="training batch size")
    parser.add_argument("--warmup", type=int, default=5, help="untimed control steps per row")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--text-encoder", default="minilm", help="goal encoder (registry name)")
    parser.add_argument(
        "--omp-wait-policy",
        choices=["passive", "active", "inherit"],
        default="passive",
        help="OMP_WAIT_POLICY set before torch loads; 'inherit' keeps the environment's. "
        "Passive by default: with spinning OpenMP workers, 2 threads on 2 shared cores ran "
        "10-70x slower (default: passive)",
    )
    parser.add_argument("--no-latency", action="store_true", help="skip the latency rows")
    parser.add_argument("--no-training", action="store_true", help="skip the training rows")
    parser.add_argument("--profile", action="store_true", help="print a torch.profiler table")
    parser.add_argument("--timeout", type=float, default=300.0, help="observation collection")
    parser.add_argument(
        "--segmenter",
        type=Path,
        default=None,
        help="a trained segmenter checkpoint for the sir+predicted row (skipped without); "
        "trained weights matter here: the nodes it finds set the step's work",
    )
    parser.add_argument("--table-only", action="store_true", help="print the tables of --out")
    args = parser.parse_args(argv)
    for name in ("steps", "frames", "batch"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.segmenter is not None and not args.segmenter.is_file():
        parser.error(f"--segmenter {args.segmenter}: no such file")
    if any(t < 1 for t in args.threads):
        parser.error(f"--threads must be >= 1, got {args.threads}")
    return args


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--collect-worker"]:
        _collect_worker(argv[1], int(argv[2]), int(argv[3]))
        return
    args = parse_args(argv)
    if args.omp_wait_policy != "inherit":
        os.environ["OMP_WAIT_POLICY"] = args.omp_wait_policy.upper()  # before torch loads
    results: dict[str, Any] = {}
    if args.out.exists() and not args.fresh:
        results = json.loads(args.out.read_text()).get("results", {})
    if args.table_only:
        print(latency_table(_ordered(results)) + "\n\n" + training_table(_ordered(results)))
        return
    import torch

    todo = [
        (kind, name, t)
        for kind in ("latency", "train")
        for name in args.rows
        for t in args.threads
        if (kind == "latency" and ROWS[name].latency and not args.no_latency)
        or (kind == "train" and ROWS[name].train and not args.no_training)
    ]
    # A row that pins the policy's threads to the process's own measures nothing new.
    todo = [job for job in todo if ROWS[job[1]].policy_threads not in (job[2],)]
    done = {k for k, r in results.items() if not _note(r)}
    todo = [job for job in todo if "|".join(map(str, job)) not in done]
    meta = {
        "command": " ".join([Path(sys.argv[0]).name, *argv]),
        **machine_info(),
        "torch": torch.__version__,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset)"),
        "task": TASK,
        "config": str(args.config),
        "frames": args.frames,
        "batch": args.batch,
        "latency_target_ms": LATENCY_TARGET_MS,
        "load_average_start": os.getloadavg(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if todo or args.profile:
        with tempfile.TemporaryDirectory(prefix="bench_policy_") as tmp:
            setup = _setup(args, Path(tmp))
            for kind, name, threads in todo:
                torch.set_num_threads(threads)
                row = ROWS[name]
                if kind == "latency":
                    r = _run(
                        functools.partial(measure_latency, setup, row, args.steps, args.warmup)
                    )
                    msg = _note(r) or (
                        f"p50 {r['total_ms']['p50']:.1f} ms, p99 {r['total_ms']['p99']:.1f} ms "
                        f"(transform {r['breakdown_ms']['transform']['p50']:.1f}, policy "
                        f"{r['breakdown_ms']['policy']['p50']:.1f})"
                    )
                else:
                    r = _run(
                        functools.partial(measure_training, setup, row, args.seconds, args.batch)
                    )
                    msg = _note(r) or f"{r['samples_per_s']:.1f} samples/s ({r['steps']} steps)"
                r["threads"] = threads
                r["load_average"] = os.getloadavg()
                results[f"{kind}|{name}|{threads}"] = r
                print(f"{kind:>8} {name:>14} {threads}t: {msg}", flush=True)
                meta["load_average_end"] = os.getloadavg()
                _save(args.out, meta, _ordered(results))
            if args.profile:
                torch.set_num_threads(max(args.threads))
                print(profile_step(setup, max(10, min(args.steps, 30)), 25))
    results = _ordered(results)
    print("\n" + latency_table(results) + "\n\n" + training_table(results))


if __name__ == "__main__":
    main()
