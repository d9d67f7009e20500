"""SparseGATv2's dense (fully connected) path against its sparse path, by graph size.

Forward + backward on batches of complete digraphs of ``N`` nodes (no self loops), with
each path forced on layers of the same parameters: *dense* is ``SparseGATv2(...,
dense_min_elements=0, dense_max_padding=None, dense_max_nodes=None)`` (the rule's limits
off), *sparse* is ``SparseGATv2(..., fast_path=False)``. Two layer configurations:

- ``encoder``: the GNN of :class:`~sir_pyg.nn.SceneGraphEncoder` at the job's width, two
  ``SparseGATv2(128, 128, heads=4, concat=False, edge_dim=1)`` layers with edge features and
  edge weights ``NW(u) NW(v)`` (about half the nodes removed), gradients to the node
  features and the weights;
- ``bare``: one ``SparseGATv2(32, 16, heads=4)``, no edge features or weights.

Each size runs as one graph (``single``: the control step) and, where ``N`` is at most
``--batch-max-n``, as a batch of ``--batch-nodes // N`` graphs (``batch``: a training
batch). The two paths' steps alternate, so load from other processes slows both alike, and
the reported time of a path is its fastest step (the median is kept in the JSON). Every
step starts with an empty layout cache: the dense path pays for detecting the layout, as on
every new batch. Peak memory is the growth of the resident set during one step (the
kernel's high-water mark, reset before the step, minus the resident set before it).
Besides the times: ``padding``, the dense layout's padded pairs per real pair (edges and
self loops; sizes are rounded up to ``bucket_multiple`` 4), ``elements``, the attention
work ``(E + N) * heads * out_channels`` of one layer, and ``auto``, the path a layer with
the default rule (``DENSE_MIN_ELEMENTS``, ``DENSE_MAX_PADDING``, ``DENSE_MAX_NODES``) takes.

    python benchmarks/bench_dense_crossover.py                  # default grid, ~3 min on 2 cores
    python benchmarks/bench_dense_crossover.py --quick          # 4 sizes, ~1 min
    python benchmarks/bench_dense_crossover.py --configs bare --sizes 100 200 400 --threads 2

Writes ``benchmarks/results/dense_crossover.json``: one row per (config, threads, mode, N),
and under ``runs`` the command, commit and machine of every run that wrote rows (rows of
earlier runs with other keys are kept unless ``--fresh``); prints a markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from _machine import machine_info

import sir_pyg.nn.sparse_gatv2 as sparse_gatv2
from sir_pyg.data.scene_graph import fully_connected_edge_index
from sir_pyg.nn import SparseGATv2
from sir_pyg.nn.fully_connected import fully_connected_layout

RESULTS = Path(__file__).resolve().parent / "results" / "dense_crossover.json"
SIZES = [4, 5, 7, 8, 10, 11, 14, 16, 20, 30, 48, 64, 128, 256, 512, 1000]
QUICK = [5, 8, 30, 128]
CONFIGS = {
    "encoder": "2 x SparseGATv2(128, 128, heads=4, concat=False, edge_dim=1) + edge weights",
    "bare": "SparseGATv2(32, 16, heads=4)",
}
MODES = ("single", "batch")


# -- memory ------------------------------------------------------------------------------
def _status_mb(key: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _release_freed_memory() -> None:
    """Hand freed heap pages back to the kernel, so the resident set before a step holds
    live memory only (glibc keeps freed pages otherwise)."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def peak_growth_mb(fn: Callable[[], None]) -> tuple[float, str]:
    """Run ``fn`` once; the growth of the resident set it caused at its peak, in MiB, and
    how it was measured (``"hwm"``: the kernel's high-water mark reset first; else the
    process's lifetime peak, a lower bound of nothing when an earlier step peaked higher)."""
    _release_freed_memory()
    before = _status_mb("VmRSS")
    try:
        Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
        method = "hwm"
    except OSError:
        method = "ru_maxrss"
    if before is None:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        method = "ru_maxrss"
    fn()
    if method == "hwm":
        peak = _status_mb("VmHWM") or before
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return max(0.0, peak - before), method


# -- workloads ---------------------------------------------------------------------------
def complete_edges(sizes: list[int]) -> torch.Tensor:
    """Block-diagonal complete digraphs without self loops, in PyG's batch layout."""
    offsets = torch.tensor([0, *sizes]).cumsum(0).tolist()
    return torch.cat([fully_connected_edge_index(n) + off for n, off in zip(sizes, offsets)], 1)


def make_layers(config: str, **kwargs: Any) -> torch.nn.ModuleList:
    torch.manual_seed(0)  # the same parameters for every path
    if config == "encoder":
        return torch.nn.ModuleList(
            SparseGATv2(128, 128, heads=4, concat=False, edge_dim=1, **kwargs) for _ in range(2)
        )
    return torch.nn.ModuleList([SparseGATv2(32, 16, heads=4, **kwargs)])


def make_inputs(config: str, n: int, num_graphs: int) -> dict[str, Any]:
    gen = torch.Generator().manual_seed(n * 1000 + num_graphs)
    edge_index = complete_edges([n] * num_graphs)
    num_nodes, num_edges = n * num_graphs, edge_index.size(1)
    if config == "encoder":
        node_weight = torch.rand(num_nodes, generator=gen).clamp_min(0.05)
        node_weight[torch.rand(num_nodes, generator=gen) < 0.5] = 0.0
        return {
            "x": torch.randn(num_nodes, 128, generator=gen),
            "edge_index": edge_index,
            "edge_attr": torch.rand(num_edges, 1, generator=gen),
            "node_weight": node_weight,
        }
    return {
        "x": torch.randn(num_nodes, 32, generator=gen),
        "edge_index": edge_index,
        "edge_attr": None,
        "node_weight": None,
    }


def make_step(layers: torch.nn.ModuleList, inputs: dict[str, Any]) -> Callable[[], torch.Tensor]:
    """One forward + backward from a cleared layout cache; returns the output."""
    ei, ea = inputs["edge_index"], inputs["edge_attr"]

    def step() -> torch.Tensor:
        sparse_gatv2._LAST_LAYOUT[0] = None
        x = inputs["x"].detach().requires_grad_(True)
        w = None
        if inputs["node_weight"] is not None:
            nw = inputs["node_weight"].detach().requires_grad_(True)
            w = nw[ei[0]] * nw[ei[1]]
        h = x
        for layer in layers:
            h = torch.relu(layer(h, ei, ea, edge_weight=w))
        h.sum().backward()
        return h.detach()

    return step


def measure(config: str, mode: str, n: int, args: argparse.Namespace) -> dict[str, Any]:
    num_graphs = 1 if mode == "single" else args.batch_nodes // n
    inputs = make_inputs(config, n, num_graphs)
    unlimited = {"dense_min_elements": 0, "dense_max_padding": None, "dense_max_nodes": None}
    paths = {
        "dense": make_layers(config, **unlimited),
        "sparse": make_layers(config, fast_path=False),
    }
    steps = {name: make_step(layers, inputs) for name, layers in paths.items()}
    row: dict[str, Any] = {
        "config": config,
        "mode": mode,
        "n": n,
        "graphs": num_graphs,
        "nodes": n * num_graphs,
        "edges": int(inputs["edge_index"].size(1)),
        "threads": torch.get_num_threads(),
    }
    layer = paths["dense"][0]
    assert isinstance(layer, SparseGATv2)
    pairs = row["edges"] + row["nodes"]
    layout = fully_connected_layout(inputs["edge_index"], row["nodes"], layer.bucket_multiple)
    assert layout is not None
    row["padding"] = layout.num_pairs / pairs
    row["elements"] = pairs * layer.heads * layer.out_channels
    outputs = {}
    for name, step in steps.items():  # the first step of each path also warms it up
        out: list[torch.Tensor] = []
        row[f"{name}_peak_mb"], row["peak_method"] = peak_growth_mb(
            lambda s=step, o=out: o.append(s())  # type: ignore[misc]
        )
        outputs[name] = out[0]
        row[f"{name}_path"] = paths[name][0].last_path
    row["max_abs_diff"] = float((outputs["dense"] - outputs["sparse"]).abs().max())
    times: dict[str, list[float]] = {name: [] for name in steps}
    start = time.perf_counter()
    while (
        min(len(t) for t in times.values()) < args.min_steps
        or time.perf_counter() - start < 2 * args.seconds
    ) and min(len(t) for t in times.values()) < args.max_steps:
        for name, step in steps.items():
            t0 = time.perf_counter()
            step()
            times[name].append(time.perf_counter() - t0)
    for name, ts in times.items():
        row[f"{name}_ms"] = 1e3 * min(ts)
        row[f"{name}_median_ms"] = 1e3 * statistics.median(ts)
        row[f"{name}_steps"] = len(ts)
    row["ratio"] = row["dense_ms"] / row["sparse_ms"]
    row["median_ratio"] = row["dense_median_ms"] / row["sparse_median_ms"]
    auto = make_layers(config)[0]
    with torch.no_grad():
        auto(inputs["x"], inputs["edge_index"], inputs["edge_attr"])
    row["auto_path"] = auto.last_path
    return row


# -- output ------------------------------------------------------------------------------
def _key(config: str, mode: str, n: int, threads: int) -> str:
    return f"{config}|{mode}|{n}|{threads}t"


def table(results: dict[str, dict[str, Any]]) -> str:
    head = (
        "| config | threads | mode | N | graphs | edges | padding | elements | dense ms "
        "| sparse ms | dense/sparse | dense MB | sparse MB | auto |"
    )
    lines = [head, "|" + "---|" * 14]
    order = {c: i for i, c in enumerate(CONFIGS)}
    rows = sorted(
        results.values(),
        key=lambda r: (order.get(r["config"], 9), r["threads"], r["mode"] != "single", r["n"]),
    )
    for r in rows:
        lines.append(
            f"| {r['config']} | {r['threads']} | {r['mode']} | {r['n']} | {r['graphs']} "
            f"| {r['edges']} "
            f"| {r['padding']:.2f} | {r['elements']:.2g} | {r['dense_ms']:.2f} "
            f"| {r['sparse_ms']:.2f} | {r['ratio']:.2f} "
            f"| {r['dense_peak_mb']:.0f} | {r['sparse_peak_mb']:.0f} | {r['auto_path']} |"
        )
    return "\n".join(lines)


def _commit() -> str | None:
    try:
        proc = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return proc.stdout.strip() or None


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--configs", nargs="+", choices=list(CONFIGS), default=list(CONFIGS))
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--sizes", nargs="+", type=int, default=None, help="graph sizes N")
    parser.add_argument("--quick", action="store_true", help=f"sizes {QUICK} only")
    parser.add_argument(
        "--batch-nodes", type=int, default=1024, help="nodes per batch in the batch mode"
    )
    parser.add_argument(
        "--batch-max-n", type=int, default=64, help="largest N run in the batch mode"
    )
    parser.add_argument(
        "--seconds", type=float, default=0.5, help="timed seconds per path and point"
    )
    parser.add_argument("--min-steps", type=int, default=3, help="timed steps per path, at least")
    parser.add_argument("--max-steps", type=int, default=200, help="timed steps per path, at most")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (1: least disturbed by other load)"
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--fresh", action="store_true", help="drop earlier rows of --out")
    parser.add_argument("--table-only", action="store_true", help="print the table of --out")
    args = parser.parse_args()

    results: dict[str, dict[str, Any]] = {}
    runs: list[dict[str, Any]] = []
    if args.out.exists() and not args.fresh:
        earlier = json.loads(args.out.read_text())
        results, runs = earlier.get("results", {}), earlier.get("runs", [])
    if args.table_only:
        print(table(results))
        return
    torch.set_num_threads(args.threads)
    sizes = args.sizes or (QUICK if args.quick else SIZES)
    # Every run that contributed rows, with what it ran on (rows carry their thread count).
    run: dict[str, Any] = {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "commit": _commit(),
        **machine_info(),
        "torch": torch.__version__,
        "threads": args.threads,
        "configs": {c: CONFIGS[c] for c in args.configs},
        "rule": {
            "dense_min_elements": sparse_gatv2.DENSE_MIN_ELEMENTS,
            "dense_max_padding": sparse_gatv2.DENSE_MAX_PADDING,
            "dense_max_nodes": sparse_gatv2.DENSE_MAX_NODES,
        },
        "load_average_start": os.getloadavg(),
    }
    runs.append(run)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # One-time costs (allocator, thread pool, first kernels) before any measurement.
    for config in args.configs:
        measure(
            config, "single", 4, argparse.Namespace(**{**vars(args), "min_steps": 1, "seconds": 0})
        )
    for config in args.configs:
        for mode in args.modes:
            for n in sizes:
                if mode == "batch" and (n > args.batch_max_n or n > args.batch_nodes // 2):
                    continue
                r = measure(config, mode, n, args)
                results[_key(config, mode, n, args.threads)] = r
                print(
                    f"{config:>7} {mode:>6} N={n:<4} x{r['graphs']:<3}: dense {r['dense_ms']:8.2f} "
                    f"ms, sparse {r['sparse_ms']:8.2f} ms, ratio {r['ratio']:.2f}, peak "
                    f"{r['dense_peak_mb']:.0f}/{r['sparse_peak_mb']:.0f} MB, auto {r['auto_path']}",
                    flush=True,
                )
                run["load_average_end"] = os.getloadavg()
                tmp = args.out.with_suffix(".json.tmp")
                tmp.write_text(
                    json.dumps({"runs": runs, "results": results}, indent=1, sort_keys=True)
                )
                tmp.replace(args.out)  # atomic: a killed run keeps every finished point
    print()
    print(table(results))


if __name__ == "__main__":
    main()
