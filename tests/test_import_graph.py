"""The module-level import graph of ``wamlab``: no cycles among the simulator's modules, and no
simulator module over 800 lines.

Edges come from top-level ``import`` / ``from`` statements (also inside top-level ``try`` /
``if`` blocks), read with ``ast`` without importing anything. Imports inside functions and
under ``if TYPE_CHECKING`` are not edges: they do not run when the module is imported. The
simulator is also checked with its ``TYPE_CHECKING`` imports counted, so a type annotation
cannot hide a dependency loop there either.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1] / "wamlab"
SIM_MAX_LINES = 800


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE_ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_type_checking_guard(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def top_level_imports(tree: ast.Module, type_checking: bool = False):
    """Import nodes that run at import time: module body and nested if/try/with blocks, no functions
    (``type_checking``: also those under ``if TYPE_CHECKING``)."""
    todo = list(tree.body)
    while todo:
        node = todo.pop(0)
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If):
            if type_checking or not is_type_checking_guard(node):
                todo.extend(node.body)
            todo.extend(node.orelse)
        elif isinstance(node, ast.Try):
            todo.extend(node.body + node.orelse + node.finalbody)
            for handler in node.handlers:
                todo.extend(handler.body)
        elif isinstance(node, ast.With):
            todo.extend(node.body)


def resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(type_checking: bool = False) -> dict[str, set[str]]:
    """``module -> modules of wamlab it imports at module level``."""
    files = {module_name(p): p for p in PACKAGE_ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in files}

    def target(name: str) -> str | None:
        while name and name not in files:  # ``from wamlab.sim.scene import X``: X is a name
            name = name.rpartition(".")[0]
        return name or None

    for mod, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in top_level_imports(tree, type_checking):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                base = resolve(mod, path.name == "__init__.py", node)
                # ``from pkg import sub`` imports the submodule ``pkg.sub`` when there is one
                names = [f"{base}.{alias.name}" for alias in node.names] or [base]
                names = [n if n in files else base for n in names]
            for name in names:
                dep = target(name)
                if dep is not None and dep != mod:
                    graph[mod].add(dep)
    return graph


def find_cycles(graph: dict[str, set[str]], within: str = "") -> list[list[str]]:
    """One cycle per strongly connected component (of more than one module) of the subgraph
    of modules whose names start with ``within`` (Tarjan's algorithm)."""
    nodes = sorted(m for m in graph if m.startswith(within))
    allowed = set(nodes)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v] & allowed):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(sorted(comp))

    for v in nodes:
        if v not in index:
            visit(v)
    return [cycle_in(graph, comp) for comp in components]


def cycle_in(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """A concrete cycle through the first module of a strongly connected component."""
    members, start = set(component), component[0]
    paths = {start: [start]}
    frontier = [start]
    while frontier:  # breadth-first: the shortest path back to ``start``
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    return paths[v] + [start]
                if w not in paths:
                    paths[w] = paths[v] + [w]
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{component} is not strongly connected")


def test_graph_reads_known_edges():
    graph = import_graph()
    assert "wamlab.sim.scene" in graph["wamlab.sim.world"]
    assert "wamlab.sim.transforms" in graph["wamlab.sim.ik"]


def test_cycle_finder_finds_a_cycle():
    graph = {"a.x": {"a.y"}, "a.y": {"a.z"}, "a.z": {"a.x"}, "a.w": {"a.x"}}
    assert find_cycles(graph, "a.") == [["a.x", "a.y", "a.z", "a.x"]]


def test_no_import_cycle_in_sim():
    cycles = find_cycles(import_graph(), "wamlab.sim.")
    assert not cycles, "import cycles in wamlab.sim: " + "; ".join(" -> ".join(c) for c in cycles)


def test_no_import_cycle_in_sim_counting_type_checking_imports():
    cycles = find_cycles(import_graph(type_checking=True), "wamlab.sim.")
    assert not cycles, "import cycles in wamlab.sim: " + "; ".join(" -> ".join(c) for c in cycles)


def test_no_import_cycle_in_wamlab():
    cycles = find_cycles(import_graph(), "wamlab")
    assert not cycles, "import cycles in wamlab: " + "; ".join(" -> ".join(c) for c in cycles)


def test_no_sim_module_over_800_lines():
    long = {}
    for path in (PACKAGE_ROOT / "sim").rglob("*.py"):
        n = len(path.read_text().splitlines())
        if n > SIM_MAX_LINES:
            long[str(path.relative_to(PACKAGE_ROOT.parent))] = n
    assert not long, f"modules over {SIM_MAX_LINES} lines: {long}"


if __name__ == "__main__":  # print the cycles of the whole package
    for cycle in find_cycles(import_graph(), "wamlab"):
        print(" -> ".join(cycle))
