"""How apfjax's modules import each other: each imports alone, only the sweep brings in the
sweep runner, the subpackages' ``__init__`` modules hold only a docstring, and no two
modules import each other, directly or around a circle (imports inside functions included)."""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import apfjax

PACKAGE = Path(apfjax.__file__).resolve().parent
ROOT = PACKAGE.parent
RUNNER = "apfjax.sweep.runner"
SWEEP_RUNNERS = ("apfjax.cli", "apfjax.__main__")  # they run sweeps, so they import the runner


def modules() -> dict[str, Path]:
    """Every module of the package, by dotted name (a package by its own name), walked from the folder."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


def may_import_the_runner(name: str) -> bool:
    return name.startswith("apfjax.sweep.") or name in SWEEP_RUNNERS


# Imports one module (its name in argv) and prints the apfjax modules then loaded, on its last line.
# Importing apfjax.__main__ runs the command line: it is given --version, which prints and exits.
ALONE = """
import importlib, json, sys
name = sys.argv[1]
sys.argv = ["apfjax", "--version"]
try:
    importlib.import_module(name)
except SystemExit as exc:
    if exc.code:
        raise
print()
print(json.dumps(sorted(m for m in sys.modules if m == "apfjax" or m.startswith("apfjax."))))
"""

# One subprocess per batch: each module is imported alone in a fresh interpreter started by it.
CHILD = """
import json, subprocess, sys
out = {}
for name in sys.argv[2:]:
    p = subprocess.run([sys.executable, "-c", sys.argv[1], name], capture_output=True, text=True)
    out[name] = json.loads(p.stdout.splitlines()[-1]) if p.returncode == 0 else {"error": p.stderr[-2000:]}
print(json.dumps(out))
"""


@pytest.mark.slow  # a fresh interpreter for every module
def test_every_module_imports_alone_and_only_the_sweep_imports_its_runner():
    names = sorted(modules())
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    batches = [names[i::4] for i in range(4)]
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, ALONE, *batch], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env, cwd=ROOT) for batch in batches]
    loaded = {}
    for proc in procs:
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        loaded.update(json.loads(out))
    assert sorted(loaded) == names
    failed = {name: got["error"] for name, got in loaded.items() if isinstance(got, dict)}
    assert not failed, "\n\n".join(f"import {name}:\n{error}" for name, error in failed.items())
    wrong = [name for name, got in loaded.items() if RUNNER in got and not may_import_the_runner(name)]
    assert not wrong, f"{RUNNER} is imported by importing: {', '.join(wrong)}"


def test_subpackage_inits_hold_only_a_docstring():
    for name, path in modules().items():
        if path.name != "__init__.py" or name == "apfjax":
            continue
        body = ast.parse(path.read_text(encoding="utf-8")).body
        assert len(body) <= 1 and all(isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
                                      and isinstance(node.value.value, str) for node in body), f"{path} holds more than a docstring"


def _type_checking(node: ast.AST) -> bool:
    test = node.test if isinstance(node, ast.If) else None
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """Every import statement of a module, those inside functions included; those under
    ``if TYPE_CHECKING:`` left out (they never run)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if _type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def import_graph() -> dict[str, set[str]]:
    """Module -> the apfjax modules it imports (``from apfjax.sweep import folder`` is
    apfjax.sweep.folder; ``from apfjax import rollout`` is apfjax itself)."""
    found = modules()
    graph = {}
    for name, path in found.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for node in _imports(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                deps.update(alias.name for alias in node.names)
                continue
            base = node.module or ""
            if node.level:  # relative
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                deps.add(sub if sub in found else base)
        graph[name] = {d for d in deps if d in found and d != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One shortest circle through each group of modules that import each other (Tarjan's
    strongly connected components), as [a, b, ..., a]."""
    index, low, stack, on, groups = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    found = []
    for group in groups:
        members = set(group)
        start = group[0]
        paths, seen = {start: [start]}, {start}
        queue = [start]
        circle = None
        while queue and circle is None:
            v = queue.pop(0)
            for w in sorted(graph[v] & members):
                if w == start:
                    circle = paths[v] + [start]
                    break
                if w not in seen:
                    seen.add(w)
                    paths[w] = paths[v] + [w]
                    queue.append(w)
        found.append(circle)
    return found


def test_the_graph_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    graph = import_graph()
    assert graph["apfjax.sweep.runner"] >= {"apfjax.report.build", "apfjax.sweep.chunks"}  # the walk sees the imports
    found = cycles(graph)
    assert not found, "import circles:\n" + "\n".join(" -> ".join(circle) for circle in found)
