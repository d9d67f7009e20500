"""What machine a benchmark ran on, for the ``meta`` of its JSON: the numbers differ
several-fold between the 2-core machine kinds this project runs on (see
``docs/benchmarks.md``), so every result file says which one produced it."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

# CPU features that change which kernels torch uses (vector width, bfloat16 units).
_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def machine_info(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict[str, Any]:
    """CPU model, family/model numbers, clock, the vector and matrix features above, core
    count and architecture; fields that cannot be read are left out."""
    info: dict[str, Any] = {"cpu_count": os.cpu_count(), "arch": platform.machine()}
    try:
        text = cpuinfo.read_text()
    except OSError:
        return info
    first = text.split("\n\n", 1)[0]
    fields: dict[str, str] = {}
    for line in first.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields[key.strip()] = value.strip()
    if "model name" in fields:
        info["cpu_model"] = fields["model name"]
    if "cpu family" in fields and "model" in fields:
        info["cpu_family_model"] = f"{fields['cpu family']}/{fields['model']}"
    if "cpu MHz" in fields:
        info["cpu_mhz"] = float(fields["cpu MHz"])
    flags = set(fields.get("flags", "").split())
    info["cpu_flags"] = [f for f in _FLAGS if f in flags]
    return info
