"""Issue 12: the package's imports point one way (no cycle, nothing imports the CLI), and the
public ``keydance.synthesize`` stays a function however often it is called."""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import REPO, needs_data

PACKAGE = REPO / "keydance"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the keydance modules it imports, at module level or inside functions (each
    ``from X import name`` counts as importing X.name where that is a module, else X)."""
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                    pkg = pkg[: len(pkg) - node.level + 1]
                    base = ".".join(pkg + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in files:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    edges.add(t)
        graph[name] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_sees_imports():
    g = import_graph()
    assert "keydance.synthesis.pipeline" in g["keydance.cli.synth"]
    assert "keydance.model.network" in g["keydance.model"]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle():
    assert cycles(import_graph()) == []


#: The package from the bottom up, as docs/layout.md lists it: a module may import
#: its own layer and the ones below, never one above (imports inside functions count too).
LAYERS = [
    ["keydance.errors"],
    ["keydance.settings", "keydance.outputs"],  # setting ranges; every output checked before any is written
    ["keydance.rotations", "keydance.skeleton"],
    ["keydance.motion", "keydance.kinematics"],
    ["keydance.features", "keydance.metrics"],
    ["keydance.io"],
    ["keydance.data"],
    ["keydance.model"],
    ["keydance.checkpoint"],  # inference loads checkpoints through it: no training code below here
    ["keydance.synthesis"],
    ["keydance.baselines"],
    ["keydance.evaluate"],
    ["keydance.training"],  # the CLI's train command imports it when it runs
    ["keydance.render"],
    ["keydance.demo"],
    ["keydance.studio"],  # the web page: a server over synthesis, started by the CLI's studio command
    ["keydance.cli"],
    ["keydance", "keydance.__main__"],
]

#: Imports that point up the layers on purpose, each inside a function only (checked): the
#: "keydance" and "transformer" model families' losses are training code, imported when training first
#: calls them.
LAZY_UP = {("keydance.model.family", "keydance.training.losses"),
           ("keydance.model.transformer", "keydance.training.losses")}


def _layer(module: str) -> int:
    found = [i for i, names in enumerate(LAYERS) for n in names
             if module == n or (n != "keydance" and module.startswith(n + "."))]
    assert found, f"{module} is in no layer of LAYERS"
    return max(found)


def test_imports_point_down_the_pipeline():
    up = [f"{m} -> {e}" for m, edges in import_graph().items() for e in edges
          if _layer(e) > _layer(m) and (m, e) not in LAZY_UP]
    assert up == []


def test_the_lazy_upward_imports_are_inside_functions():
    for module, target in LAZY_UP:
        assert target in import_graph()[module], (module, target)
        tree = ast.parse((REPO / (module.replace(".", "/") + ".py")).read_text())
        top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
        named = [getattr(n, "module", None) or n.names[0].name for n in top]
        assert not [n for n in named if n == target or target.startswith(n + ".")], (module, target)


def test_training_imports_no_synthesis():
    """A teacher (which runs inference and the following step) is passed in to training."""
    for name, edges in import_graph().items():
        if name == "keydance.training" or name.startswith("keydance.training."):
            assert not [e for e in edges if e.startswith("keydance.synthesis")], name


def test_the_cli_imports_training_only_when_a_command_runs():
    """``keydance train`` imports keydance.training inside the command (the other commands, and
    ``keydance --help``, never load it)."""
    for path in sorted((PACKAGE / "cli").glob("*.py")):
        top = [n for n in ast.parse(path.read_text()).body if isinstance(n, (ast.Import, ast.ImportFrom))]
        names = [getattr(n, "module", None) or n.names[0].name for n in top]
        assert not [n for n in names if n == "keydance.training" or n.startswith("keydance.training.")], path.name


def test_nothing_imports_the_cli():
    for name, edges in import_graph().items():
        if name.startswith("keydance.cli") or name == "keydance.__main__":
            continue
        assert not [e for e in edges if e.startswith("keydance.cli")], name


@needs_data
def test_synthesize_can_be_called_again(tiny_cyprus):
    import keydance

    clip = REPO.parent / "shared" / "data" / "cyprus" / "authors-23joint"
    first = next(p for p in sorted(clip.rglob("*.bvh")))
    for _ in range(3):
        r = keydance.synthesize(tiny_cyprus, [f"{first}@0", f"{first}@20"], [20], follow=False)
        assert r.positions.shape[0] == 21
    assert callable(keydance.synthesize)


#: Size limits of the package's code: lines of a module, lines of a function (its decorators,
#: signature, docstring and body).
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 400, 60


def test_no_module_or_function_is_too_long():
    long_modules, long_functions = [], []
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_text()
        name = path.relative_to(REPO)
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long_modules.append(f"{name}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text, str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                if node.end_lineno - first + 1 > MAX_FUNCTION_LINES:
                    long_functions.append(f"{name}:{node.lineno} {node.name}: {node.end_lineno - first + 1} lines")
    assert long_modules == [] and long_functions == []
