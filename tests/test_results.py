"""Results store: atomic writes, per-unit parts, interruption and resume."""

import json
import os

import numpy as np
import pandas as pd
import pytest
from runkit import InterruptAfter

from snowbench import results as R
from snowbench.runner import DatasetSpec, FilterSpec, RunError, SerialExecutor, run_benchmark


def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "a.txt"
    R.atomic_write_text(p, "old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        R.atomic_write_text(p, "new content")
    monkeypatch.undo()
    assert p.read_text() == "old"
    assert [x.name for x in tmp_path.iterdir()] == ["a.txt"], "temporary file left behind"


class _Counting(SerialExecutor):
    n = 0

    def map_unordered(self, fn, units, on_scan=None):
        for u in units:
            self.n += 1
            yield fn(u)


FILTERS = [FilterSpec.of("none"), FilterSpec.of("all"), FilterSpec.of("random", seed=4)]


def test_interrupted_run_keeps_finished_units_and_resumes(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(FILTERS, [DatasetSpec.of("toy")], run_dir=out, executor=InterruptAfter(2))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "incomplete"
    assert len(list((out / "parts").glob("*.json"))) == 2
    assert not (out / "records.csv").exists(), "no half-made table after an interruption"
    for p in out.rglob("*"):
        assert not p.name.endswith(".tmp"), f"temporary file left: {p}"
    counting = _Counting()
    run_benchmark(FILTERS, [DatasetSpec.of("toy")], run_dir=out, resume=True, executor=counting)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["resumed_at"]
    assert counting.n == 3 - 2, "finished units must not be run again"
    assert not (out / "parts").exists(), "the resume area is removed once the run is complete"
    with pytest.raises(RunError, match="already complete"):
        run_benchmark(FILTERS, [DatasetSpec.of("toy")], run_dir=out, resume=True)
    resumed = pd.read_csv(out / "records.csv")

    fresh_dir = run_benchmark(FILTERS, [DatasetSpec.of("toy")], run_dir=tmp_path / "fresh")
    fresh = pd.read_csv(fresh_dir / "records.csv")
    cols = ["filter_key", "scan_index", "tp", "fp", "fn", "tn", "n_pred_snow"]
    pd.testing.assert_frame_equal(resumed[cols].reset_index(drop=True), fresh[cols].reset_index(drop=True))


def test_resume_with_other_filters_is_refused(tmp_path):
    out = tmp_path / "r"
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(FILTERS, [DatasetSpec.of("toy")], run_dir=out, executor=InterruptAfter(1))
    with pytest.raises(RunError, match="cannot resume .* differs from the stored run in filters"):
        run_benchmark(FILTERS[1:], [DatasetSpec.of("toy")], run_dir=out, resume=True)


def test_run_directory_contents_and_provenance(tmp_path):
    out = run_benchmark(FILTERS, [DatasetSpec.of("toy", n_scans=2)], run_dir=tmp_path / "r", keep_arrays=1)
    run = R.load_run(out)
    m = run.manifest
    assert m["status"] == "complete"
    assert {"commit", "dirty", "branch"} <= set(m["git"])
    assert "numpy" in m["versions"] and m["machine"]["machine_id"]
    assert m["threads"]["cpu_count"] >= 1 and m["executor"]["kind"] == "serial"
    fkeys = set(m["filters"])
    assert all(m["filters"][k]["params_hash"] for k in fkeys)
    rec = run.records
    assert set(rec.columns) == set(R.RECORD_COLUMNS)
    assert len(rec) == 3 * 2 and (rec["status"] == "ok").all()
    assert ((rec.tp + rec.fp + rec.fn + rec.tn + rec.ignored) == rec.n_points).all()
    # Range bins add up to the scan totals.
    bins = run.range_bins.groupby(["filter_key", "scan_index"])[["tp", "fp", "fn", "tn"]].sum().reset_index()
    merged = bins.merge(rec, on=["filter_key", "scan_index"], suffixes=("_bin", ""))
    for c in ("tp", "fp", "fn", "tn"):
        assert (merged[f"{c}_bin"] == merged[c]).all()
    # Stored mask of scan 0 equals a recomputation.
    import snowbench

    rkey = next(k for k in fkeys if k.startswith("random"))
    dkey = next(iter(m["datasets"]))
    mask, score = run.mask(dkey, rkey, 0)
    scan = snowbench.create_dataset("toy", n_scans=2)[0]
    assert np.array_equal(mask, snowbench.create_filter("random", seed=4).predict_snow(scan))
    assert score is not None and score.shape == mask.shape
    summary = pd.read_csv(out / "summary.csv")
    assert np.allclose(summary.sort_values("filter_key")["recall_pooled"].to_numpy(),
                       run.summary().sort_values("filter_key")["recall_pooled"].to_numpy(), equal_nan=True)


def test_failing_scan_is_recorded_not_fatal(tmp_path, monkeypatch):
    import snowbench.filters.baselines as B

    def broken(self, scan):
        raise RuntimeError("kaboom")

    monkeypatch.setattr(B.AllFilter, "_predict", broken)
    out = run_benchmark([FilterSpec.of("all"), FilterSpec.of("none")], [DatasetSpec.of("toy", n_scans=2)],
                        run_dir=tmp_path / "r")
    rec = pd.read_csv(out / "records.csv")
    assert (rec[rec["filter"] == "all"]["status"] == "error").all()
    assert rec[rec["filter"] == "all"]["error"].str.contains("kaboom").all()
    assert (rec[rec["filter"] == "none"]["status"] == "ok").all()


@pytest.mark.slow
def test_process_pool_gives_the_serial_results(tmp_path):
    """Units rebuilt in spawned workers (no shared memory) give exactly the serial counts."""
    from snowbench.runner import ProcessExecutor

    specs = [FilterSpec.of("random", seed=2), FilterSpec.of("dror"), FilterSpec.of("dlior")]
    ds = [DatasetSpec.of("toy", n_scans=2)]
    serial = run_benchmark(specs, ds, run_dir=tmp_path / "serial")
    pooled = run_benchmark(specs, ds, run_dir=tmp_path / "pool", executor=ProcessExecutor(2))
    cols = ["filter_key", "scan_index", "tp", "fp", "fn", "tn", "n_pred_snow", "status"]
    a = pd.read_csv(serial / "records.csv")[cols]
    b = pd.read_csv(pooled / "records.csv")[cols]
    pd.testing.assert_frame_equal(a, b)
    executor = json.loads((pooled / "manifest.json").read_text())["executor"]
    assert executor == {"kind": "process", "jobs": 2, "isolated": True, "timeout_s": 600.0, "early_worker": False}


def test_a_run_summary_is_computed_once_per_file_and_again_when_the_file_changes(tmp_path, monkeypatch):
    path = run_benchmark(FILTERS, [DatasetSpec.of("toy", n_scans=3)], run_dir=tmp_path / "r",
                         executor=SerialExecutor(), keep_arrays=0)
    run = R.load_run(path)
    pq = path / "records.parquet"
    in_sample = run.manifest.get("in_sample", {})
    fresh = R.summarize_parquet(pq, in_sample=in_sample)
    calls = []
    real = R.summarize_parquet
    monkeypatch.setattr(R, "summarize_parquet", lambda *a, **k: calls.append(1) or real(*a, **k))
    first = run.summary()  # finalize computed it in this process: no new computation
    pd.testing.assert_frame_equal(first, fresh)
    assert calls == []
    first.loc[:, "n_scans"] = -1  # a copy: changing it changes nothing remembered
    pd.testing.assert_frame_equal(run.summary(), fresh)
    pd.testing.assert_frame_equal(R.summarize(run.records, in_sample=in_sample), fresh, check_dtype=False)
    assert calls == []
    tmp = tmp_path / "rewritten.parquet"
    tmp.write_bytes(pq.read_bytes())
    os.replace(tmp, pq)  # the same rows in a new file, as every write of records.parquet makes one
    pd.testing.assert_frame_equal(run.summary(), fresh)
    assert calls == [1]
    run.summary(metrics=("precision", "recall"))  # other arguments: computed for them
    assert calls == [1, 1]
