"""The plugin uses snowbench's public API only, and the core never imports the plugin."""

import ast
import importlib
from pathlib import Path

PLUGIN = Path(__file__).resolve().parents[1] / "snowbench_outdet"
REPO = Path(__file__).resolve().parents[3]


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []


def test_plugin_imports_only_public_snowbench_names():
    seen = set()
    for path in PLUGIN.rglob("*.py"):
        for module, names in _imports(path):
            if module.split(".")[0] != "snowbench":
                continue
            parts = module.split(".")
            assert not any(p.startswith("_") for p in parts), f"{path.name}: private module {module}"
            assert parts[:2] not in (["snowbench", "filters"], ["snowbench", "datasets"]), f"{path.name}: {module}"
            public = set(getattr(importlib.import_module(module), "__all__", ()))
            for n in names:
                assert n in public, f"{path.name}: {module}.{n} is not in {module}.__all__"
                seen.add(f"{module}.{n}")
    assert "snowbench.neighbors.knn_self" in seen and "snowbench.SnowFilter" in seen


def test_core_never_imports_the_plugin():
    for folder in ("snowbench", "filters", "datasets", "liornet"):
        for path in (REPO / folder).rglob("*.py"):
            for module, _ in _imports(path):
                assert not module.startswith("snowbench_outdet"), f"{path} imports {module}"
