"""The project's import graph, parsed with ast: no import cycle, and the core (snowbench/)
imports nothing from filters/, datasets/ or liornet/ when it is imported."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# folder -> import name (pyproject's package-dir)
PACKAGES = {"snowbench": "snowbench", "filters": "snowbench.filters", "datasets": "snowbench.datasets",
            "liornet": "liornet"}
ABOVE_CORE = ("snowbench.filters", "snowbench.datasets", "liornet")
def _modules() -> dict[str, Path]:
    mods = {}
    for folder, name in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = [p for p in path.relative_to(ROOT / folder).with_suffix("").parts if p != "__init__"]
            mods[".".join([name, *parts])] = path
    return mods


MODULES = _modules()


def _targets(module: str, node, is_package: bool) -> list[str]:
    """Project modules an import statement loads (``from a import b``: a.b when b is a module)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            pkg = module.split(".") if is_package else module.split(".")[:-1]
            pkg = pkg[: len(pkg) - (node.level - 1)]
            base = ".".join(pkg + ([base] if base else []))
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
    return [n for n in names if n in MODULES and n != module]


def _import_nodes(tree, top_level_only: bool):
    if not top_level_only:
        yield from (n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)))
        return

    def walk(body):
        for n in body:
            if isinstance(n, (ast.Import, ast.ImportFrom)):
                yield n
            elif isinstance(n, ast.If) and "TYPE_CHECKING" not in ast.unparse(n.test):
                yield from walk(n.body)
                yield from walk(n.orelse)
            elif isinstance(n, ast.Try):
                for part in (n.body, *(h.body for h in n.handlers), n.orelse, n.finalbody):
                    yield from walk(part)

    yield from walk(tree.body)


def _graph(top_level_only: bool) -> dict[str, set[str]]:
    graph = {}
    for mod, path in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        graph[mod] = {t for n in _import_nodes(tree, top_level_only)
                      for t in _targets(mod, n, path.name == "__init__.py")}
    return graph


def _cycles(graph) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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
    return sorted(out)


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_the_projects_imports():
    graph = _graph(top_level_only=True)
    assert "snowbench.base" in graph["snowbench.filters.dror"]
    assert "snowbench.metrics" in graph["snowbench.results"]
    assert len(MODULES) > 60


def test_no_import_cycle_at_module_level():
    assert _cycles(_graph(top_level_only=True)) == []


def test_no_import_cycle_through_lazy_imports_either():
    """Imports inside functions count too: the learned methods' filter and trainer modules
    share a model module (liornet/model.py, filters/lisnownet/model.py) instead of importing
    each other."""
    assert _cycles(_graph(top_level_only=False)) == []


def test_core_imports_no_filter_dataset_or_liornet_module_at_import_time():
    graph = _graph(top_level_only=True)
    core = [m for m in graph if m.startswith("snowbench") and not m.startswith(ABOVE_CORE)]
    assert "snowbench.runner" in core and "snowbench.cli" in core
    bad = {m: sorted(t for t in graph[m] if t.startswith(ABOVE_CORE)) for m in core}
    assert {m: t for m, t in bad.items() if t} == {}


def test_importing_the_core_loads_no_filter_dataset_or_liornet_module():
    """The same rule, observed: import every core module in a fresh interpreter."""
    import subprocess
    import sys

    core = sorted(m for m in MODULES if m.startswith("snowbench") and not m.startswith(ABOVE_CORE)
                  and not m.startswith("snowbench.nn"))  # snowbench.nn needs torch, tested in test_nn
    code = ("import importlib, sys\n"
            f"for m in {core!r}: importlib.import_module(m)\n"
            f"print(sorted(m for m in sys.modules if m.startswith({ABOVE_CORE!r})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
