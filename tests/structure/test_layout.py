"""The layout's rules, checked on the module graph (every import, at module level or inside a function):
a change that breaks one fails here, naming the import that does.

- no import cycles between modules;
- ``planning/`` imports only numpy and its own modules (the kinematics and the planner need no twin);
- ``twin/`` never imports capture, learn or replay;
- no library module imports the CLI (``twincell.cli``, ``twincell.verbs``);
- ``twincell.spec`` and ``twin.obstacle``, where the CLI's names come from, never load SAPIEN.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("twincell", "twin", "planning", "learn", "capture", "replay")
CLI = ("twincell.cli", "twincell.verbs")


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported name, line) for every import in the module, relative ones resolved."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parent, *([node.module] if node.module else [])])
            out += [(f"{base}.{a.name}", node.lineno) for a in node.names] + [(base, node.lineno)]
    return out


def _project_module(name: str) -> str | None:
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _graph() -> dict[str, dict[str, int]]:
    """module -> {project module it imports: line}."""
    graph: dict[str, dict[str, int]] = {}
    for name, path in MODULES.items():
        edges = graph.setdefault(name, {})
        for target, line in _imports(name, path):
            found = _project_module(target)
            if found and found != name and not name.startswith(found + "."):  # a package's own submodules
                edges.setdefault(found, line)
    return graph


GRAPH = _graph()


def _cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _top(name: str) -> str:
    return name.split(".")[0]


def test_the_graph_sees_the_project():
    assert len(MODULES) > 100 and "planning.planner" in MODULES and "twincell.verbs.verify" in MODULES
    assert "planning.adaptive" in GRAPH["planning.planner"]  # a function-local import counts too:
    assert "learn.policy" in GRAPH["capture.cores.planner"]


def test_no_import_cycles():
    assert _cycles(GRAPH) == []


def test_the_cycle_finder_finds_one():
    assert _cycles({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}) == [["a", "b", "c"]]


def test_planning_imports_only_numpy_and_itself():
    bad = []
    for name, path in MODULES.items():
        if _top(name) != "planning":
            continue
        for target, line in _imports(name, path):
            top = _top(target)
            if top not in ("planning", "numpy", "__future__") and top not in sys.stdlib_module_names:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    assert bad == []


def test_the_twin_never_imports_the_live_or_offline_side_or_learning():
    bad = [f"{MODULES[m].relative_to(ROOT)}:{line} imports {t}" for m, edges in GRAPH.items() if _top(m) == "twin"
           for t, line in edges.items() if _top(t) in ("capture", "learn", "replay")]
    assert bad == []


def test_no_library_module_imports_the_cli():
    bad = [f"{MODULES[m].relative_to(ROOT)}:{line} imports {t}" for m, edges in GRAPH.items()
           if not m.startswith(CLI) for t, line in edges.items() if t.startswith(CLI)]
    assert bad == []


@pytest.mark.parametrize("module", ["twincell.spec", "twin.obstacle", "twin.foreign", "planning.planner"])
def test_the_names_and_the_planner_load_without_sapien(module):
    code = f"import sys, {module}; print('sapien' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
