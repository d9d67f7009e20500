"""benchmarks/bench_dense_crossover.py runs end to end on a tiny grid and writes its rows."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_dense_crossover.py"


def test_tiny_run_writes_both_paths_per_point(tmp_path: Path) -> None:
    out = tmp_path / "dense_crossover.json"
    args = ["--sizes", "5", "8", "--seconds", "0", "--min-steps", "1", "--batch-nodes", "32"]
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *args, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(out.read_text())
    rows = payload["results"]
    assert set(rows) == {
        f"{config}|{mode}|{n}|1t"
        for config in ("encoder", "bare")
        for mode in ("single", "batch")
        for n in (5, 8)
    }
    for key, r in rows.items():
        assert r["dense_path"] == "dense" and r["sparse_path"] == "sparse", key
        assert r["dense_ms"] > 0 and r["sparse_ms"] > 0, key
        assert r["ratio"] == r["dense_ms"] / r["sparse_ms"], key
        assert r["max_abs_diff"] < 1e-4, key  # the two paths compute the same thing
        assert r["graphs"] == (1 if r["mode"] == "single" else 32 // r["n"]), key
        assert r["padding"] == (64 / 25 if r["n"] == 5 else 1.0), key
        assert r["auto_path"] == "sparse", key  # far below the default minimum of work
    (run,) = payload["runs"]
    assert run["threads"] == 1 and run["rule"]["dense_max_padding"] == 1.25
    assert "| encoder | 1 | single | 5 |" in proc.stdout
