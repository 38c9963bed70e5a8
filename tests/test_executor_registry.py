"""An executor is one entry of snowbench.executors.EXECUTORS: register_executor() makes
make_executor build it and `snowbench run --executor NAME` offer and use it; make_executor's
refusals speak its own parameters, and the CLI says them in flags."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from snowbench.cli import main
from snowbench.executors import (
    EXECUTORS,
    ExecutorConfigError,
    SerialExecutor,
    make_executor,
    register_executor,
    unregister_executor,
)


class CountingExecutor(SerialExecutor):
    """Serial, and counts the units it ran."""

    kind = "toy"

    def __init__(self) -> None:
        self.units: list[str] = []

    def map_unordered(self, fn, units, on_scan=None):
        for res in super().map_unordered(fn, units, on_scan):
            self.units.append(res.unit_id)
            yield res


@pytest.fixture
def toy():
    made = []

    def factory(jobs, timeout_s):
        made.append(CountingExecutor())
        return made[-1]

    register_executor("toy", factory, "serial, counting its units")
    yield made
    unregister_executor("toy")


def test_registered_executor_is_offered_and_runs(toy, tmp_path, capsys):
    assert isinstance(make_executor(kind="toy"), CountingExecutor)
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "toy: serial, counting its units" in " ".join(capsys.readouterr().out.split())
    out = tmp_path / "run"
    assert main(["run", "--filters", "none,all", "--dataset", "toy", "--executor", "toy", "--quiet", "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["executor"]["kind"] == "toy"
    rec = pd.read_csv(out / "records.csv")
    # every unit of the run went through the registered executor
    assert toy[-1].units and len(set(toy[-1].units)) == len(toy[-1].units)
    assert set(rec["filter"]) == {"none", "all"}
    capsys.readouterr()
    # an option of another kind is refused, in flags
    assert main(["run", "--filters", "none", "--dataset", "toy", "--executor", "toy", "--dask-workers", "2",
                 "--quiet", "--out", str(tmp_path / "r2")]) == 2
    assert "--dask-scheduler, --dask-workers and --dask-retries need --executor dask" in capsys.readouterr().err


def test_unregistered_executor_is_not_offered(capsys):
    assert "toy" not in EXECUTORS
    with pytest.raises(SystemExit):
        main(["run", "--executor", "toy"])
    assert "invalid choice: 'toy'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="already registered"):
        register_executor("serial", lambda jobs, timeout_s: SerialExecutor(), "again")


@pytest.mark.parametrize("kw, code", [
    ({"kind": "serial", "jobs": 2}, "jobs"),
    ({"kind": "process", "dask_workers": 2}, "foreign_options"),
    ({"kind": "dask", "jobs": 2}, "jobs"),
    ({"kind": "dask", "dask_scheduler": "tcp://h:1", "dask_workers": 2}, "scheduler_and_workers"),
    ({"kind": "dask", "dask_scheduler": "tcp://h:1", "dask_retries": 1}, "retries_with_scheduler"),
    ({"kind": "nope"}, "unknown"),
])
def test_make_executor_refusals_name_parameters_not_flags(kw, code):
    with pytest.raises(ExecutorConfigError) as info:
        make_executor(**kw)
    assert info.value.code == code
    assert "--" not in str(info.value)
