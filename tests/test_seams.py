"""Seams between the library and the CLI: run_benchmark(seed=) seeds filters, cache=False reaches
the scan cache as an argument, progress is a typed interface, and the CLI's guard tells the
harness's own errors from bugs."""

from __future__ import annotations

import os

import pandas as pd
import pytest

from snowbench import cli
from snowbench.errors import ConfigError
from snowbench.progress import RunProgress, ScanProgress, tracker_for
from snowbench.runner import DatasetSpec, FilterSpec, RunError, run_benchmark
from snowbench.sensors import get_profile

COUNTS = ["scan_index", "n_pred_snow", "tp", "fp", "fn", "tn"]


def _counts(run_dir):
    return pd.read_csv(run_dir / "records.csv")[COUNTS]


def test_api_seed_seeds_filters_as_an_explicit_seed_parameter(tmp_path):
    ds = [DatasetSpec.of("toy", n_scans=2)]
    a = run_benchmark([FilterSpec.of("random")], ds, run_dir=tmp_path / "a", seed=5)
    b = run_benchmark([FilterSpec.of("random", seed=5)], ds, run_dir=tmp_path / "b")
    c = run_benchmark([FilterSpec.of("random")], ds, run_dir=tmp_path / "c", seed=6)
    pd.testing.assert_frame_equal(_counts(a), _counts(b))
    assert not _counts(a).equals(_counts(c))
    # a seed the spec sets wins over the run's
    d = run_benchmark([FilterSpec.of("random", seed=5)], ds, run_dir=tmp_path / "d", seed=6)
    pd.testing.assert_frame_equal(_counts(a), _counts(d))


def _files(d):
    return [p for p in d.rglob("*") if p.is_file()]


def test_cache_false_reaches_the_scan_cache_as_an_argument(tmp_path, monkeypatch):
    monkeypatch.setenv("SNOWBENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("SNOWBENCH_NO_CACHE", raising=False)
    ds = [DatasetSpec.of("synthetic", n_scans=1)]
    run_benchmark([FilterSpec.of("none")], ds, run_dir=tmp_path / "off", cache=False)
    assert not _files(tmp_path / "cache") and "SNOWBENCH_NO_CACHE" not in os.environ
    run_benchmark([FilterSpec.of("none")], ds, run_dir=tmp_path / "on")
    assert _files(tmp_path / "cache")


def test_progress_is_a_typed_interface():
    assert isinstance(RunProgress(quiet=True), ScanProgress)
    calls = []

    def wrapper(it, total=None, desc=""):
        calls.append((total, desc))
        return it

    t = tracker_for(wrapper, ["u1", "u2"])
    assert t.on_scan is None and list(t.wrap([1, 2])) == [1, 2] and calls == [(2, "snowbench run")]
    assert list(tracker_for(None, []).wrap(iter([3]))) == [3]


def _raise(exc):
    def fn():
        raise exc
    return fn


@pytest.mark.parametrize("exc, code, line", [
    (RunError("run x is in use"), 2, "snowbench: error: run x is in use"),
    (ConfigError("bad value of p"), 2, "snowbench: error: bad value of p"),
    (ValueError("bad value of p"), 70, "snowbench: internal error: ValueError: bad value of p"),
    (ImportError("cannot import name 'x'"), 70, "snowbench: internal error: ImportError: cannot import name 'x'"),
    (ModuleNotFoundError("No module named 'torch'", name="torch"), 2,
     "snowbench: error: No module named 'torch' (a library this command needs is not installed)"),
    (FileNotFoundError(2, "No such file", "/nope"), 2, "snowbench: error: [Errno 2] No such file: '/nope'"),
    (TypeError("unsupported operand"), 70, "snowbench: internal error: TypeError: unsupported operand"),
    (KeyError("spec"), 70, "snowbench: internal error: KeyError: 'spec'"),
    (RuntimeError("boom"), 70, "snowbench: internal error: RuntimeError: boom"),
])
def test_guard_shows_only_harness_errors_as_bad_input(exc, code, line, capsys):
    assert cli._guard(_raise(exc)) == code
    err = capsys.readouterr().err
    assert err.splitlines()[0].startswith(line) and "Traceback" not in err


def test_guard_prints_the_traceback_under_verbose(capsys):
    assert cli._guard(_raise(TypeError("x")), verbose=True) == 70
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "TypeError: x" in err
    assert cli._guard(_raise(RunError("y")), verbose=True) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and err.splitlines()[-1] == "snowbench: error: y"


def test_user_input_errors_that_were_bare_builtins_are_harness_errors(capsys):
    with pytest.raises(KeyError) as info:
        get_profile("nope")
    assert cli._guard(_raise(info.value)) == 2
    assert capsys.readouterr().err.startswith("snowbench: error: unknown sensor profile 'nope'")
    assert cli.main(["run", "--filters", "random", "--dataset", "toy", "--set", "random.nope=1", "--quiet"]) == 2
    assert "has no parameter(s) 'nope'" in capsys.readouterr().err
