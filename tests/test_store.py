"""snowbench.store: parts written without an fsync each (issue 24), checked by size on resume;
the kept arrays synced once at finalize; the run's status for a sweep's phases."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from runkit import InterruptAfter

import snowbench.results as R
import snowbench.store as S
from snowbench.runner import DatasetSpec, FilterSpec, SerialExecutor, run_benchmark

FILTERS = [FilterSpec.of("none"), FilterSpec.of("all"), FilterSpec.of("random", seed=4)]
DS = [DatasetSpec.of("toy")]
COUNTS = ["filter_key", "scan_index", "n_points", "n_pred_snow", "n_label_snow", "tp", "fp", "fn", "tn", "ignored"]


class _Counting(SerialExecutor):
    def __init__(self) -> None:
        self.ran: list[str] = []

    def map_unordered(self, fn, units, on_scan=None):
        for u in units:
            self.ran.append(u.unit_id)
            yield fn(u)


def _fsyncs(monkeypatch) -> list[str]:
    synced: list[str] = []
    real = R.fsync_file

    def spy(path):
        synced.append(str(path))
        return real(path)

    monkeypatch.setattr(R, "fsync_file", spy)
    monkeypatch.setattr(S, "fsync_file", spy)
    return synced


def test_parts_are_not_fsynced_and_kept_arrays_are_synced_once_at_finalize(tmp_path, monkeypatch):
    synced = _fsyncs(monkeypatch)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(FILTERS, DS, run_dir=out, executor=InterruptAfter(2))
    assert len(list((out / "parts").glob("*.json"))) == 2
    assert [p for p in synced if "/parts/" in p or "/arrays/" in p] == [], "a part was fsynced in the hot path"
    assert any("manifest.json" in p for p in synced), "the manifest is written durably"
    synced.clear()
    run_benchmark(FILTERS, DS, run_dir=out, resume=True)
    arrays = sorted(str(p) for p in (out / "arrays").rglob("*.npz"))
    assert arrays, "the run keeps arrays of its first scan"
    assert sorted(p for p in synced if "/arrays/" in p) == arrays, "every kept array is synced exactly once"
    assert not [p for p in synced if "/parts/" in p]


def test_a_part_whose_files_did_not_all_reach_the_disk_reads_as_not_done(tmp_path):
    full = run_benchmark(FILTERS, DS, run_dir=tmp_path / "full")
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(FILTERS, DS, run_dir=out, executor=InterruptAfter(2))
    parts = sorted((out / "parts").glob("*.json"))
    cut = json.loads(parts[0].read_text())
    rel = next(iter(cut["files"]))  # as after an OS crash: the part is on disk, one of its files is not whole
    (out / rel).write_bytes((out / rel).read_bytes()[:10])
    parts[1].write_text('{"unit_id": "cut sh')  # and a part record cut short
    assert S.RunStore(out).done_units() == set()
    counting = _Counting()
    run_benchmark(FILTERS, DS, run_dir=out, resume=True, executor=counting)
    assert cut["unit_id"] in counting.ran and parts[1].stem in counting.ran and len(counting.ran) == 3
    got = pd.read_csv(out / "records.csv")[COUNTS]
    want = pd.read_csv(full / "records.csv")[COUNTS]
    pd.testing.assert_frame_equal(got, want)
    assert (out / rel).stat().st_size == cut["files"][rel], "the rerun unit rewrote its file"


def test_run_status_tells_a_sweep_phase_what_to_do(tmp_path):
    out = tmp_path / "run"
    assert S.run_status(out) is None and not S.is_finished(S.run_status(out))
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(FILTERS, DS, run_dir=out, executor=InterruptAfter(1))
    assert S.run_status(out) == "incomplete" and not S.is_finished("incomplete")
    run_benchmark(FILTERS, DS, run_dir=out, resume=True)
    assert S.run_status(out) == "complete" and S.is_finished(S.run_status(out))


def test_failed_unit_records_name_every_scan_of_the_unit(tmp_path):
    out = run_benchmark([FilterSpec.of("none")], [DatasetSpec.of("toy", n_scans=3)], run_dir=tmp_path / "run")
    manifest = json.loads((out / "manifest.json").read_text())
    from snowbench.plan import plan_units, preflight

    plan = preflight([FilterSpec.of("none")], [DatasetSpec.of("toy", n_scans=3)], max_scans=None)
    (unit,) = plan_units(plan.filters, plan.datasets, max_scans=None, keep_arrays=0, warmup=1, scores=True, run_id="r")
    recs = S.failed_unit_records(unit, manifest, "WorkerDied: gone")
    ids = manifest["datasets"][unit.dataset_key]["scan_ids"]
    assert [(r["scan_index"], r["scan_id"], r["status"], r["error"]) for r in recs] == [
        (i, ids[i], "error", "unit failed: WorkerDied: gone") for i in unit.scan_indices]
    assert all(set(r) == set(R.RECORD_COLUMNS) for r in recs)
