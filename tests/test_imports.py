"""The package's layers: no import cycle between the parts of ``sir_pyg``, and every part
imports only from the layers below it (``docs/architecture.md``, "Layers").

Every ``import`` statement counts, also those inside functions (a lazy import still ties
two parts together). Entry-point modules (``__main__``) are left out: nothing imports them.
"""

from __future__ import annotations

import ast
import itertools
from collections import defaultdict
from pathlib import Path

import pytest

import sir_pyg

PACKAGE = Path(sir_pyg.__file__).resolve().parent

#: Bottom to top; a part imports only parts of the layers below its own.
LAYERS: list[set[str]] = [
    {"constants", "debug", "safe_load", "processes", "progress", "statistics"},
    {"compile_fallback", "worker_pool"},
    {"nn"},
    {"encoders", "text"},
    {"data"},
    {"envs", "pretrain", "policies", "explain"},
    {"eval"},
    {"training"},
    {"pipeline"},
    {"cli"},
]


def part_of(module: str) -> str:
    """``sir_pyg.data.hdf5`` -> ``data``; ``sir_pyg.cli`` -> ``cli``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(path: Path) -> list[tuple[str, int]]:
    """``(module, line)`` of every ``sir_pyg`` import in the file, relative ones resolved."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((target, node.lineno))
    return [(m, line) for m, line in found if m == "sir_pyg" or m.startswith("sir_pyg.")]


def part_graph() -> dict[str, dict[str, list[str]]]:
    """part -> imported part -> ``file:line`` of the imports."""
    graph: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.stem == "__main__":
            continue
        source = part_of(module_name(path))
        for target, line in imported_modules(path):
            dest = part_of(target)
            if dest not in (source, "__init__"):
                where = f"{path.relative_to(PACKAGE.parent)}:{line}"
                graph[source][dest].append(where)
    return graph


def find_cycle(graph: dict[str, dict[str, list[str]]]) -> list[str] | None:
    """One cycle ``[a, b, ..., a]`` of the graph, or ``None``."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, {})):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)) is not None:
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def test_no_import_cycle_between_parts() -> None:
    graph = part_graph()
    cycle = find_cycle(graph)
    if cycle is not None:
        hops = [f"{a} -> {b} ({graph[a][b][0]})" for a, b in itertools.pairwise(cycle)]
        pytest.fail("import cycle: " + "; ".join(hops))


def test_every_part_imports_only_lower_layers() -> None:
    layer = {part: i for i, parts in enumerate(LAYERS) for part in parts}
    graph = part_graph()
    parts = {part_of(module_name(p)) for p in PACKAGE.rglob("*.py") if p.stem != "__main__"}
    unplaced = sorted(parts - set(layer) - {"__init__"})
    assert not unplaced, f"parts missing from LAYERS (and docs/architecture.md): {unplaced}"
    upward = [
        f"{src} (layer {layer[src]}) imports {dst} (layer {layer[dst]}) at {where[0]}"
        for src, targets in graph.items()
        for dst, where in targets.items()
        if layer[dst] >= layer[src]
    ]
    assert not upward, "\n".join(upward)


def test_the_checks_find_what_they_look_for() -> None:
    """The cycle finder and the import reader on known inputs."""
    assert find_cycle({"a": {"b": ["x"]}, "b": {"c": ["y"]}, "c": {"a": ["z"]}}) == [
        "a",
        "b",
        "c",
        "a",
    ]
    assert find_cycle({"a": {"b": ["x"]}, "b": {"c": ["y"]}}) is None
    reads = dict(imported_modules(PACKAGE / "data" / "datamodule.py"))
    assert "sir_pyg.data.hdf5" in reads  # a module-level import
    cli = [m for m, _ in imported_modules(PACKAGE / "cli.py")]
    assert "sir_pyg.pipeline" in cli  # an import inside a method counts


def test_layers_are_documented() -> None:
    text = (PACKAGE.parent / "docs" / "architecture.md").read_text(encoding="utf-8")
    section = text.split("## Layers", 1)
    assert len(section) == 2, "docs/architecture.md has no '## Layers' section"
    for parts in LAYERS:
        for part in parts:
            if (PACKAGE / part).is_dir() or (PACKAGE / f"{part}.py").is_file():
                assert f"`{part}`" in section[1], f"layer part {part!r} not in docs"
