"""Error types: bad input is a harness error (snowbench.errors.SnowbenchError), everything else
is a bug that the CLI shows as an internal error (exit 70).

The scan below reads the source of every package the harness ships and lists each ``raise``
of a bare builtin ``ValueError``/``ImportError``/``KeyError``/``RuntimeError``; every one must be
in ALLOWED with the reason it is not bad input.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from snowbench import cli
from snowbench.base import FilterCard, FilterParamError, SnowFilter
from snowbench.errors import SnowbenchError
from snowbench.registry import ParameterValueError, filters
from snowbench.scan import Scan

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("snowbench", "datasets", "filters", "liornet", "plugins")
BUILTINS = {"ValueError", "ImportError", "ModuleNotFoundError", "KeyError", "LookupError", "RuntimeError"}
#: (path relative to the repository, exception type) -> why a bare builtin is right there.
ALLOWED: dict[tuple[str, str], str] = {
    ("snowbench/columnar.py", "RuntimeError"): "copy_parquet's check that the merge kept every row: a broken "
                                               "invariant is a bug (internal error, exit 70), not bad input",
}


def _bare_raises(root: Path = ROOT, packages=PACKAGES) -> list[tuple[str, int, str]]:
    found = []
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root)
            if "tests" in rel.parts or ".venv" in rel.parts:
                continue
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(rel))):
                if not isinstance(node, ast.Raise) or node.exc is None:
                    continue
                target = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
                name = target.id if isinstance(target, ast.Name) else getattr(target, "attr", None)
                if name in BUILTINS:
                    found.append((rel.as_posix(), node.lineno, name))
    return found


def test_the_scan_finds_a_bare_raise(tmp_path):
    """The AST scan itself: planted bare raises are found, harness errors and tests are not (so
    an empty result means something)."""
    (tmp_path / "pkg" / "tests").mkdir(parents=True)
    (tmp_path / "pkg" / "m.py").write_text(
        "import builtins\nfrom snowbench.errors import ConfigError\n\n\ndef f(x):\n    if x:\n"
        "        raise ValueError(f'bad {x}')\n    if x is None:\n        raise builtins.KeyError\n"
        "    raise ConfigError('fine')\n")
    (tmp_path / "pkg" / "tests" / "t.py").write_text("raise ValueError('a test may')\n")
    assert _bare_raises(tmp_path, ("pkg",)) == [("pkg/m.py", 7, "ValueError"), ("pkg/m.py", 9, "KeyError")]


def test_no_bare_builtin_raise_outside_the_allow_list():
    bare = [(p, line, name) for p, line, name in _bare_raises() if (p, name) not in ALLOWED]
    assert not bare, "raise a harness error (snowbench.errors) for bad input, or allow-list it with a reason:\n" + \
        "\n".join(f"  {p}:{line}: raise {name}" for p, line, name in bare)


def test_the_allow_list_has_no_stale_entries():
    present = {(p, name) for p, _, name in _bare_raises()}
    assert set(ALLOWED) <= present, sorted(set(ALLOWED) - present)


# ---- plugins that misbehave ---------------------------------------------------------------
class _TypeErrorInPredict(SnowFilter):
    """A plugin with a bug: its predict raises an unexpected TypeError."""

    card = FilterCard(name="test_type_error_plugin", title="TypeError plugin")

    def _predict(self, scan):
        return np.zeros(len(scan), dtype=bool) + None  # TypeError: a bug, not bad input


class _PlainValueErrors(SnowFilter):
    """A plugin that rejects parameters with the builtin ValueError (not the harness's types).

    Parameters
    ----------
    k : int
        Neighbours (count; default 3, arbitrary). Must be >= 1: ``validate_params`` says so.
    mode : str
        ``"a"`` or ``"b"`` (default ``"a"``); the constructor rejects anything else.
    """

    card = FilterCard(name="test_value_error_plugin", title="ValueError plugin")

    def __init__(self, k: int = 3, mode: str = "a"):
        if mode not in ("a", "b"):
            raise ValueError(f"mode must be 'a' or 'b', got {mode!r}")
        self.k = k
        self.mode = mode

    def validate_params(self):
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")

    def _predict(self, scan):
        return np.zeros(len(scan), dtype=bool)


@pytest.fixture
def plugins():
    filters.register("test_type_error_plugin", _TypeErrorInPredict, origin="tests/test_error_types.py")
    filters.register("test_value_error_plugin", _PlainValueErrors, origin="tests/test_error_types.py")
    yield
    filters.unregister("test_type_error_plugin")
    filters.unregister("test_value_error_plugin")


def _scan(n=5):
    return Scan(xyz=np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32), source_id="t")


def test_an_unexpected_type_error_in_a_plugins_predict_is_an_internal_error(plugins, capsys):
    f = filters.create("test_type_error_plugin")
    with pytest.raises(TypeError) as info:
        f.predict_snow(_scan())
    assert not isinstance(info.value, SnowbenchError)
    assert cli._guard(lambda: filters.create("test_type_error_plugin").predict_snow(_scan())) == 70
    err = capsys.readouterr().err
    assert err.startswith("snowbench: internal error: TypeError") and "rerun with -v" in err


def test_a_plugin_rejecting_a_parameter_with_value_error_is_exit_2_with_its_message(plugins, capsys, tmp_path):
    # validate_params (checked in pre-flight, before any work)
    code = cli.main(["run", "--filters", "test_value_error_plugin", "--set", "test_value_error_plugin.k=0",
                     "--dataset", "toy", "--quiet", "--out", str(tmp_path / "never")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.strip().splitlines()[-1] == "snowbench: error: test_value_error_plugin: k must be >= 1, got 0"
    assert not (tmp_path / "never").exists()
    # the constructor (the registry's build)
    code = cli.main(["run", "--filters", "test_value_error_plugin", "--set", "test_value_error_plugin.mode=c",
                     "--dataset", "toy", "--quiet", "--runs-dir", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.strip().splitlines()[-1] == "snowbench: error: filter 'test_value_error_plugin': mode must be 'a' or 'b', got 'c'"


def test_plain_value_errors_of_plugins_become_harness_errors_that_are_still_value_errors(plugins):
    with pytest.raises(ParameterValueError) as info:
        filters.create("test_value_error_plugin", mode="z")
    assert isinstance(info.value, ValueError) and isinstance(info.value.__cause__, ValueError)
    f = filters.create("test_value_error_plugin", k=-1)
    with pytest.raises(FilterParamError, match="k must be >= 1, got -1"):
        f.validate_params()
    with pytest.raises(FilterParamError):
        f.predict_snow(_scan())
    assert filters.create("test_value_error_plugin", k=2).validate_params() is None


def test_builtin_value_error_is_an_internal_error(capsys):
    def bug():
        raise ValueError("not the harness's")

    assert cli._guard(bug) == 70
    assert capsys.readouterr().err.startswith("snowbench: internal error: ValueError: not the harness's")
