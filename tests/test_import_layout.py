"""The package's folders import one way.

Every module of ``stars_gs_ns`` is parsed (not imported) and each import of another part of the
package, at module level or inside a function, becomes an arrow between top-level parts: a
sub-package (``model/``, ``neighbourhood/``, ...) or a top-level module (``cli.py``). A pair of
parts that import each other, or a longer loop, fails the test by name, so a new tie is caught
where it is written rather than when it first bites as a circular import at run time. The layers
drawn in docs/layout.md are checked too: every arrow points to a lower layer.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import stars_gs_ns

PACKAGE = "stars_gs_ns"
ROOT = Path(stars_gs_ns.__file__).resolve().parent


LAYERS = [
    ["utils", "geometry", "regularization", "synthetic"],
    ["partition", "render", "neighbourhood"],
    ["data"],
    ["export"],
    ["evaluation"],
    ["model"],
    ["training"],
    ["refine"],
    ["merge"],
    ["pipeline"],
    ["site"],
    ["benchmark"],
    ["cli"],
]
"""docs/layout.md's import rule, lowest layer first: a part imports only parts of lower layers."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([PACKAGE, *parts])


def _part(module: str) -> str | None:
    """The top-level part of the package a dotted module name belongs to (None: outside it)."""
    names = module.split(".")
    if names[0] != PACKAGE or len(names) < 2:
        return None
    return names[1]


def _imported_modules(path: Path) -> list[str]:
    """Absolute names of everything ``path`` imports, relative imports resolved."""
    module = _module_name(path)
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    found: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append(target)
            # `from stars_gs_ns import model` names a part as an attribute.
            if target == PACKAGE:
                found.extend(f"{PACKAGE}.{alias.name}" for alias in node.names)
    return found


def part_graph() -> dict[str, set[str]]:
    """Arrows between the package's top-level parts, ``{importer: {imported, ...}}``."""
    graph: dict[str, set[str]] = defaultdict(set)
    for path in sorted(ROOT.rglob("*.py")):
        source = _part(_module_name(path))
        if source is None:  # stars_gs_ns/__init__.py itself
            continue
        graph.setdefault(source, set())
        for target in map(_part, _imported_modules(path)):
            if target is not None and target != source:
                graph[source].add(target)
    return dict(graph)


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's components with more than one part: every import loop between parts."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    loops: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                loops.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return loops


def test_the_graph_sees_the_package():
    graph = part_graph()
    for part in ("model", "neighbourhood", "render", "training", "data", "partition", "cli"):
        assert part in graph
    assert "render" in graph["model"]


def test_no_two_parts_import_each_other():
    graph = part_graph()
    pairs = sorted(
        f"{a} <-> {b}" for a, targets in graph.items() for b in targets if a < b and a in graph.get(b, ())
    )
    assert not pairs, "parts that import each other: " + ", ".join(pairs)


def test_no_import_loops_between_parts():
    loops = strongly_connected(part_graph())
    assert not loops, "import loops between parts: " + "; ".join(" -> ".join(c) for c in loops)


def test_imports_point_down_the_layers():
    graph = part_graph()
    layer = {part: i for i, row in enumerate(LAYERS) for part in row}
    unplaced = sorted(set(graph) - set(layer))
    assert not unplaced, f"parts missing from LAYERS (and docs/layout.md's drawing): {unplaced}"
    upward = sorted(f"{a} -> {b}" for a, targets in graph.items() for b in targets if layer[b] >= layer[a])
    assert not upward, "imports of a part that is not in a lower layer: " + ", ".join(upward)


def test_a_planted_loop_is_found():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert strongly_connected(graph) == [["a", "b", "c"]]
