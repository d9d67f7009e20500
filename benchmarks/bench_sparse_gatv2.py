"""SparseGATv2 (sparse path and fully connected fast path) vs PyG GATv2Conv.

Forward + backward of a 2-layer stack (hidden 128, 4 heads, concat=False, edge_dim 1) on
batches of fully connected graphs, the shape of SIR's scene graphs. Every (implementation,
graph config) pair runs in its own subprocess so its peak RSS is its own. Results are
ratios against PyG GATv2Conv measured in the same run.

    python benchmarks/bench_sparse_gatv2.py                 # full grid, ~10 min on 2 cores
    python benchmarks/bench_sparse_gatv2.py --quick         # a small grid, ~2 min
    python benchmarks/bench_sparse_gatv2.py --configs 32x256 --impls pyg dense

Writes ``benchmarks/results/sparse_gatv2.json`` (resumable: finished pairs are kept and
skipped on re-run unless ``--fresh``) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results" / "sparse_gatv2.json"

# name -> (sizes per graph: fixed n, or (lo, hi) for mixed uniform sizes; graphs per batch)
CONFIGS: dict[str, tuple[int | tuple[int, int], int]] = {
    "8x64": (8, 64),
    "8x256": (8, 256),
    "16x64": (16, 64),
    "16x256": (16, 256),
    "32x64": (32, 64),
    "32x256": (32, 256),
    "64x64": (64, 64),
    "64x256": (64, 256),
    "mixed10-60x64": ((10, 60), 64),
}
QUICK = ["16x64", "32x64", "mixed10-60x64"]
IMPLS = {
    "pyg": "PyG GATv2Conv",
    "sparse": "SparseGATv2 sparse path",
    "sparse_w": "SparseGATv2 sparse path + edge weights",
    "dense": "SparseGATv2 FC fast path",
    "dense_w": "SparseGATv2 FC fast path + edge weights",
}
HIDDEN, HEADS, LAYERS = 128, 4, 2


def _worker(impl: str, config: str, seconds: float, memory_cap_gb: float) -> dict:
    """Time forward+backward steps of one implementation on one batch (in this process)."""
    cap = int(memory_cap_gb * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    import torch
    from torch_geometric.data import Batch, Data
    from torch_geometric.nn import GATv2Conv

    from sir_pyg.nn import SparseGATv2

    torch.manual_seed(0)
    sizes, num_graphs = CONFIGS[config]
    gen = torch.Generator().manual_seed(0)
    graphs = []
    for _ in range(num_graphs):
        n = (
            sizes
            if isinstance(sizes, int)
            else int(torch.randint(sizes[0], sizes[1] + 1, (1,), generator=gen))
        )
        idx = torch.arange(n)
        ei = torch.cartesian_prod(idx, idx).t()
        ei = ei[:, ei[0] != ei[1]]
        graphs.append(
            Data(x=torch.randn(n, HIDDEN), edge_index=ei, edge_attr=torch.rand(ei.size(1), 1))
        )
    batch = Batch.from_data_list(graphs)
    weighted = impl.endswith("_w")
    node_weight = torch.rand(batch.num_nodes).clamp_min(0.05)
    node_weight[torch.rand(batch.num_nodes) < 0.5] = 0.0  # about half the nodes removed
    edge_weight = node_weight[batch.edge_index[0]] * node_weight[batch.edge_index[1]]

    def make(i: int) -> torch.nn.Module:
        kw: dict[str, Any] = {"heads": HEADS, "concat": False, "edge_dim": 1}
        if impl == "pyg":
            return GATv2Conv(HIDDEN, HIDDEN, **kw)
        return SparseGATv2(HIDDEN, HIDDEN, fast_path=impl.startswith("dense"), **kw)

    layers = torch.nn.ModuleList(make(i) for i in range(LAYERS))
    x = batch.x.requires_grad_(True)

    def step() -> None:
        h = x
        for layer in layers:
            if weighted:
                h = layer(h, batch.edge_index, batch.edge_attr, edge_weight=edge_weight)
            else:
                h = layer(h, batch.edge_index, batch.edge_attr)
            h = torch.relu(h)
        h.sum().backward()

    try:
        step()  # warm-up (allocator, PyG templates)
        steps, start = 0, time.perf_counter()
        while steps < 2 or time.perf_counter() - start < seconds:
            step()
            steps += 1
        elapsed = time.perf_counter() - start
    except (RuntimeError, MemoryError) as err:  # allocation past the cap
        return {"impl": impl, "config": config, "error": f"out of memory ({type(err).__name__})"}
    path = getattr(layers[0], "last_path", "pyg")
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return {
        "impl": impl,
        "config": config,
        "path": path,
        "steps": steps,
        "seconds_per_step": elapsed / steps,
        "graphs_per_s": num_graphs * steps / elapsed,
        "peak_rss_gb": rss_gb,
        "num_nodes": int(batch.num_nodes),
        "num_edges": int(batch.num_edges),
        "torch_threads": torch.get_num_threads(),
    }


def _run_pair(impl: str, config: str, seconds: float, cap: float, timeout: float) -> dict:
    cmd = [sys.executable, __file__, "--worker", impl, config, str(seconds), str(cap)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"impl": impl, "config": config, "error": f"timed out after {timeout:.0f} s"}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["?"]
        return {"impl": impl, "config": config, "error": f"exit {proc.returncode}: {tail[0][:200]}"}
    return json.loads(lines[-1])


def _table(results: dict[str, dict]) -> str:
    configs = [c for c in CONFIGS if any(k.endswith("|" + c) for k in results)]
    impls = [i for i in IMPLS if any(k.startswith(i + "|") for k in results)]
    head = "| graphs N × B | " + " | ".join(IMPLS[i] for i in impls) + " |"
    lines = [head, "|" + "---|" * (len(impls) + 1)]
    for c in configs:
        base = results.get(f"pyg|{c}", {}).get("graphs_per_s")
        cells = []
        for i in impls:
            r = results.get(f"{i}|{c}")
            if r is None:
                cells.append("–")
            elif "error" in r:
                cells.append(r["error"])
            else:
                ratio = f", ×{r['graphs_per_s'] / base:.2f}" if base and i != "pyg" else ""
                cells.append(f"{r['graphs_per_s']:.1f}/s{ratio} ({r['peak_rss_gb']:.2f} GB)")
        sizes, batch = c.rsplit("x", 1)
        lines.append(f"| {sizes} × {batch} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        impl, config, seconds, cap = (
            sys.argv[2],
            sys.argv[3],
            float(sys.argv[4]),
            float(sys.argv[5]),
        )
        print(json.dumps(_worker(impl, config, seconds, cap)))
        return
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--configs", nargs="+", choices=list(CONFIGS), default=None)
    parser.add_argument("--impls", nargs="+", choices=list(IMPLS), default=list(IMPLS))
    parser.add_argument("--quick", action="store_true", help=f"only {QUICK}")
    parser.add_argument("--seconds", type=float, default=6.0, help="timed seconds per pair")
    parser.add_argument(
        "--memory-cap-gb", type=float, default=18.0, help="address-space cap per worker"
    )
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds per pair")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--fresh", action="store_true", help="ignore earlier results in --out")
    parser.add_argument("--table-only", action="store_true", help="print the table of --out")
    args = parser.parse_args()
    configs = args.configs or (QUICK if args.quick else list(CONFIGS))

    results: dict[str, dict] = {}
    if args.out.exists() and not args.fresh:
        results = json.loads(args.out.read_text()).get("results", {})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.table_only:
        configs = []
    for config in configs:
        for impl in args.impls:
            key = f"{impl}|{config}"
            if key in results and "error" not in results[key]:
                continue
            r = _run_pair(impl, config, args.seconds, args.memory_cap_gb, args.timeout)
            results[key] = r
            msg = (
                r.get("error")
                or f"{r['graphs_per_s']:.1f} graphs/s, {r['peak_rss_gb']:.2f} GB, path {r['path']}"
            )
            print(f"{impl:>9} {config:>14}: {msg}", flush=True)
            meta = {
                "cpu_count": os.cpu_count(),
                "hidden": HIDDEN,
                "heads": HEADS,
                "layers": LAYERS,
                "command": " ".join(sys.argv),
            }
            tmp = args.out.with_suffix(".json.tmp")
            tmp.write_text(json.dumps({"meta": meta, "results": results}, indent=1, sort_keys=True))
            tmp.replace(args.out)  # atomic: a killed run keeps every finished pair
    print()
    print(_table(results))


if __name__ == "__main__":
    main()
