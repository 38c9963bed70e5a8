"""The ``snowbench`` command starts the process executor's worker before its own imports
(:mod:`snowbench._launch`), and ``import snowbench`` imports nothing heavy for that to help."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from snowbench import _launch


@pytest.mark.parametrize("argv,want", [
    (["run"], True),
    (["-v", "run", "--filters", "dror"], True),
    (["run", "--jobs", "1", "--executor", "process"], True),
    (["run", "--jobs=1", "--executor=process"], True),
    (["run", "--jobs", "2"], False),
    (["run", "--jobs=2"], False),
    (["run", "--executor", "serial"], False),
    (["run", "--executor=dask"], False),
    (["run", "--exec", "dask"], False),  # argparse would expand it: not guessed
    (["run", "--job", "1"], False),
    (["run", "--help"], False),
    (["run", "-h"], False),
    (["list"], False),
    ([], False),
    (["report", "run"], False),
])
def test_wants_worker_only_for_a_plain_run_with_one_process_job(argv, want, monkeypatch):
    monkeypatch.delenv("SNOWBENCH_EARLY_WORKER", raising=False)
    monkeypatch.setattr(_launch, "_address_space_limited", lambda: False)
    assert _launch.wants_worker(argv) is want
    monkeypatch.setenv("SNOWBENCH_EARLY_WORKER", "0")
    assert _launch.wants_worker(argv) is False
    monkeypatch.delenv("SNOWBENCH_EARLY_WORKER")
    monkeypatch.setattr(_launch, "_address_space_limited", lambda: True)
    assert _launch.wants_worker(argv) is False


def test_import_snowbench_imports_none_of_its_modules_nor_numpy():
    code = ("import sys, snowbench; mods = [m for m in sys.modules if m.startswith('snowbench.') or m == 'numpy'];"
            "from snowbench import SnowFilter, create_filter; import snowbench as sb;"
            "print(mods, SnowFilter.__module__, type(create_filter('dror')).__name__, sb.metrics.__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["[]", "snowbench.base", "DROR", "snowbench.metrics"]
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        import snowbench

        snowbench.no_such_name  # noqa: B018


def _console_script() -> list[str]:
    exe = Path(sys.executable).parent / "snowbench"
    if not exe.exists():
        pytest.skip("the snowbench console script is not installed beside this interpreter")
    return [str(exe)]


@pytest.mark.slow
def test_the_command_runs_its_units_on_the_worker_it_started_first(tmp_path):
    """Same counts with and without the early worker; the manifest says which ran the units."""
    env = {**os.environ, "SNOWBENCH_CACHE": str(tmp_path / "cache")}
    env.pop("SNOWBENCH_EARLY_WORKER", None)
    args = ["run", "--filters", "dror,dsor", "--dataset", "toy", "--keep-arrays", "0", "--quiet", "--no-history"]
    runs = {}
    for name, early in (("early", None), ("plain", "0")):
        e = dict(env, **({"SNOWBENCH_EARLY_WORKER": early} if early else {}))
        subprocess.run(_console_script() + args + ["--out", str(tmp_path / name)], env=e, check=True,
                       capture_output=True, timeout=300)
        runs[name] = tmp_path / name
    man = {n: json.loads((p / "manifest.json").read_text()) for n, p in runs.items()}
    assert man["early"]["executor"]["early_worker"] is True
    assert man["plain"]["executor"]["early_worker"] is False
    import pandas as pd

    cols = ["filter_key", "scan_index", "n_points", "tp", "fp", "fn", "tn", "status"]
    recs = {n: pd.read_csv(p / "records.csv") for n, p in runs.items()}
    pd.testing.assert_frame_equal(recs["early"][cols], recs["plain"][cols])
    assert recs["early"]["worker"].nunique() == 1  # one worker process ran every unit


@pytest.mark.slow
def test_a_run_refused_by_its_arguments_ends_with_its_unused_worker(tmp_path):
    """The worker started for a run that the CLI then refuses ends with the command: the command
    exits with the usage error at once and leaves no process behind."""
    env = {**os.environ, "SNOWBENCH_CACHE": str(tmp_path / "cache")}
    env.pop("SNOWBENCH_EARLY_WORKER", None)
    for bad in (["run", "--filters", "no_such_filter", "--dataset", "toy"], ["run", "--bogus-option"]):
        p = subprocess.Popen(_console_script() + bad + ["--out", str(tmp_path / "x")], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        _, err = p.communicate(timeout=120)
        assert p.returncode != 0 and "error" in err.lower()
        left = subprocess.run(["pgrep", "-a", "-s", str(p.pid)], capture_output=True, text=True).stdout.splitlines()
        # an exited child not yet reaped by init (multiprocessing's resource tracker) holds nothing
        left = [line for line in left if "<defunct>" not in line]
        assert left == [], f"processes left in the command's session: {left}"
    assert not (tmp_path / "x").exists()
