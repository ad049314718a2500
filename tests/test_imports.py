"""limode's floors point down: no two packages import each other, directly or around a loop, and
the MoE layers import nothing of limode's but themselves and the leaf modules `limode.typed` and
`limode.registry`. Every import counts, module-level and inside functions (a function-level
import hides a loop; it does not remove it)."""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import limode

ROOT = Path(limode.__file__).parent


def _unit(module: str) -> str:
    """The package (or top-level module) a module belongs to: limode.x.y -> x."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "limode"


def import_graph() -> dict[str, dict[str, list[str]]]:
    """unit -> {imported unit: [the files importing it]} over every import statement."""
    graph: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for f in sorted(ROOT.rglob("*.py")):
        rel = f.relative_to(ROOT.parent).with_suffix("")
        module = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        src = _unit(module)
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.ImportFrom) and node.level:
                raise AssertionError(f"{f}: relative import (limode imports by absolute name)")
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.module
                     else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            for name in names:
                if name.startswith("limode.") and _unit(name) != src:
                    graph[src][_unit(name)].append(str(f.relative_to(ROOT.parent)))
    return graph


def loops(graph) -> list[list[str]]:
    """The strongly connected components with more than one unit (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in list(graph):
        if v not in index:
            visit(v)
    return out


def test_no_two_packages_import_each_other():
    graph = import_graph()
    found = loops(graph)
    detail = [f"{a} -> {b} ({graph[a][b][0]})" for comp in found for a in comp for b in comp if b in graph[a]]
    assert not found, f"import loops between packages {found}: " + "; ".join(detail)


def test_moe_imports_only_itself_and_typed():
    graph = import_graph()
    assert set(graph.get("moe", {})) <= {"typed", "registry"}, dict(graph["moe"])
    assert not graph.get("registry") and not graph.get("typed")  # both leaf modules


def test_the_check_sees_a_loop_and_a_hidden_function_level_import():
    """The checker itself: a loop through a function-level import is found."""
    tree = {"a": {"b": ["a.py"]}, "b": {"c": ["b.py"]}, "c": {"a": ["c.py (inside a function)"]}, "d": {"a": ["d.py"]}}
    assert loops(tree) == [["a", "b", "c"]]
    src = "def f():\n    from limode.policy import model\n"
    node = next(n for n in ast.walk(ast.parse(src)) if isinstance(n, ast.ImportFrom))
    assert node.module == "limode.policy" and _unit(node.module) == "policy"
