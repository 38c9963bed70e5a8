"""snowbench.plan: what pre-flight decides once per run (the executor's refusals, the timed
call, the data identity), and that later steps use its decisions instead of recomputing them."""

from __future__ import annotations

import json

import pytest

from snowbench.executors import DaskExecutor, SerialExecutor
from snowbench.plan import DatasetSpec, FilterSpec, plan_units, preflight
from snowbench.runner import run_benchmark


class _CountingChecks(SerialExecutor):
    def __init__(self) -> None:
        self.checks = 0
        self.started = 0

    def check_specs(self, filters, datasets) -> None:
        self.checks += 1

    def start(self, fn, preload=()) -> None:
        self.started += 1


def test_a_run_asks_its_executor_once_and_the_manifest_and_units_share_the_timed_call(tmp_path):
    ex = _CountingChecks()
    fs = [FilterSpec.of("none"), FilterSpec.of("random", seed=1)]
    out = run_benchmark(fs, [DatasetSpec.of("toy", n_scans=2)], run_dir=tmp_path / "run", executor=ex)
    assert (ex.checks, ex.started) == (1, 1)
    manifest = json.loads((out / "manifest.json").read_text())
    timed = manifest["timing"]["timed_call"]
    assert timed == {k: v["timed_call"] for k, v in manifest["filters"].items()}
    assert set(timed.values()) == {"predict_snow", "predict_with_score"}  # none has no score; random's is free
    for k, v in manifest["filters"].items():  # the rule: one call when the score is free and wanted
        assert timed[k] == ("predict_with_score" if v["score_is_free"] else "predict_snow")
    unscored = json.loads((run_benchmark(fs, [DatasetSpec.of("toy", n_scans=2)], run_dir=tmp_path / "ns",
                                         scores=False) / "manifest.json").read_text())
    assert set(unscored["timing"]["timed_call"].values()) == {"predict_snow"}


def test_dask_workers_are_checked_against_preflights_fingerprint_without_rebuilding_datasets(monkeypatch):
    plan = preflight([FilterSpec.of("none")], [DatasetSpec.of("toy", n_scans=2)], max_scans=None)
    units = plan_units(plan.filters, plan.datasets, max_scans=None, keep_arrays=0, warmup=1, scores=True,
                       run_id="r", filter_meta=plan.filter_meta, dataset_meta=plan.dataset_meta)

    def no_build(self):
        raise AssertionError("the coordinator rebuilt a dataset to fingerprint it again")

    monkeypatch.setattr(DatasetSpec, "build", no_build)
    expected = DaskExecutor("tcp://127.0.0.1:9")._expected(units)
    dkey = plan.datasets[0][1]
    assert expected["datasets"][dkey][1] == plan.dataset_meta[dkey]["fingerprint"]


def test_check_specs_comes_first_and_names_the_relative_path():
    ex = DaskExecutor("tcp://127.0.0.1:9")
    with pytest.raises(ValueError, match="root='rel/wads' is a relative path"):
        # the dataset does not exist: the executor's refusal is reported before anything is built
        preflight([FilterSpec.of("none")], [DatasetSpec.of("wads", root="rel/wads")], max_scans=None, executor=ex)
    assert ex.client_ is None, "nothing was started"
