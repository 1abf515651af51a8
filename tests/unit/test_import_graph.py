"""The package graph is a DAG with arrows down only, counting imports inside functions.

Layers, bottom up (docs/architecture.md):

    fleetlib      the foundation: imports nothing of ours
    merger        map merging: fleetlib
    robot_agent   the agent: fleetlib, merger
    datasets      real data and offline filters: fleetlib, merger, robot_agent
    sim_server    the simulator: fleetlib only
    ros2_bridge   the ROS 2 bridge: fleetlib only
    fleet         the application: may import everything; nothing else imports it

Every module of our packages is parsed with ``ast`` (no import is executed), so lazy imports
in functions count like top-level ones.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

from testkit import ROOT

PACKAGES = ("fleetlib", "merger", "robot_agent", "datasets", "sim_server", "ros2_bridge", "fleet")

# package -> the packages of ours it may import (besides itself)
ALLOWED: dict[str, set[str]] = {
    "fleetlib": set(),
    "merger": {"fleetlib"},
    "robot_agent": {"fleetlib", "merger"},
    "datasets": {"fleetlib", "merger", "robot_agent"},
    "sim_server": {"fleetlib"},
    "ros2_bridge": {"fleetlib"},
    "fleet": {"fleetlib", "merger", "datasets", "robot_agent", "sim_server", "ros2_bridge"},
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports, at any depth of the file."""
    mod = _module_name(path)
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".")
                base = base if is_pkg else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            out.add(prefix)
            out.update(f"{prefix}.{a.name}" for a in node.names)   # `from pkg import module`
    return out


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            mods[_module_name(path)] = path
    return mods


def _package_edges() -> dict[str, dict[str, list[str]]]:
    """package -> imported package -> the modules that import it."""
    edges: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for name, path in _modules().items():
        pkg = name.split(".")[0]
        for imp in _imports(path):
            top = imp.split(".")[0]
            if top in PACKAGES and top != pkg:
                edges[pkg][top].append(name)
    return edges


def test_every_package_is_parsed():
    mods = _modules()
    for pkg in PACKAGES:
        assert pkg in mods, f"{pkg}/__init__.py missing"
    assert len(mods) > 60


def test_arrows_point_down_only():
    bad = [f"{pkg} -> {dep} (in {', '.join(sorted(set(where)))})"
           for pkg, deps in _package_edges().items() for dep, where in deps.items() if dep not in ALLOWED[pkg]]
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_the_package_graph_is_acyclic():
    edges = {pkg: set(deps) for pkg, deps in _package_edges().items()}
    state: dict[str, int] = {}

    def visit(p: str, stack: list[str]) -> None:
        state[p] = 1
        for q in edges.get(p, ()):
            if state.get(q) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack + [p, q]))
            if q not in state:
                visit(q, stack + [p])
        state[p] = 2

    for p in PACKAGES:
        if p not in state:
            visit(p, [])


def test_nothing_imports_the_application():
    users = {pkg: where for pkg, deps in _package_edges().items() for dep, where in deps.items() if dep == "fleet"}
    assert not users, f"only fleet/ may import fleet: {users}"


def test_module_graph_inside_each_package_is_acyclic():
    """No two modules import each other, directly or around a loop (lazy imports included)."""
    mods = _modules()
    graph = {m: {i for i in _imports(p) if i in mods and i != m and not m.startswith(i + ".")} for m, p in mods.items()}
    # a package's __init__ re-exporting its submodules is not a cycle with them
    for m in graph:
        graph[m] = {i for i in graph[m] if not (mods[i].name == "__init__.py" and m.startswith(i + "."))}
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for q in sorted(graph[m]):
            if state.get(q) == 1:
                raise AssertionError("module import cycle: " + " -> ".join(stack + [m, q]))
            if q not in state:
                visit(q, stack + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


def test_no_private_names_across_modules():
    """No module imports another module's private (``_name``) names."""
    mods = _modules()
    bad = []
    for name, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                for a in node.names:
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        bad.append(f"{name}: from {'.' * node.level}{node.module or ''} import {a.name}")
    assert not bad, "\n".join(bad)
