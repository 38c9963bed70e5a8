"""Records and range bins as Parquet (issue 23): parts written by DuckDB, one COPY at finalize,
the CSV files written in batches with today's bytes, and RunResult reading either file format
into the same DataFrame. The expected tables are computed here the way the store computed them
before (one pandas frame of every record), independently of the batched code."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
from recordkit import fake_run

import snowbench.columnar as C
import snowbench.store as S
from snowbench.results import RECORD_COLUMNS, load_run, records_csv_text, summarize
from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

ROOT = Path(__file__).resolve().parents[1]
STORED = sorted(p.parent for pat in ("results/baselines/*/manifest.json", "results/examples/*/manifest.json",
                                     "tests/store_v1/*/manifest.json") for p in ROOT.glob(pat))
READ_STR = {"scan_id": str, "sequence": str, "error": str}


def _old_tables(manifest, units, records, bins):
    """records.csv, range_bins.csv and summary.csv as the store wrote them before this change."""
    by_id = {u.unit_id: u for u in units}
    rows = []
    for u in sorted(units, key=lambda u: u.unit_id):  # parts in unit-id order, as iter_parts reads them
        mine = [r for r in records if (r["filter_key"], r["dataset_key"]) == (u.filter_key, u.dataset_key)
                and r["scan_index"] in u.scan_indices]
        if not mine:
            rows.extend(S.failed_unit_records(by_id[u.unit_id], manifest, "worker died (a fake failure)"))
        rows.extend(mine)
    rec = pd.DataFrame(rows, columns=RECORD_COLUMNS).sort_values(["filter_key", "dataset_key", "scan_index"])
    # parts of earlier versions: JSON written with sorted keys, so each unit's table has sorted columns
    frames = [pd.DataFrame([dict(sorted(b.items())) for b in bins if (b["filter_key"], b["dataset_key"]) == (u.filter_key, u.dataset_key)
                            and b["scan_index"] in u.scan_indices]) for u in units]
    rb = pd.concat([f for f in frames if len(f)], ignore_index=True, sort=False)
    return records_csv_text(rec), rb.to_csv(index=False), summarize(rec, in_sample={}).to_csv(index=False)


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    path = tmp_path_factory.mktemp("fake") / "run"
    manifest, units, records, bins = fake_run(path, n_units=60, scans_per_unit=50)  # 2,950 records, 14,455 bin rows
    with pytest.MonkeyPatch.context() as mp, S.RunStore(path) as store:
        mp.setattr(C, "CHUNK_ROWS", 2048)  # batches of one DuckDB vector: the tables come in two batches
        store.manifest = json.loads((path / "manifest.json").read_text())
        store.finalize(units)
    return path, manifest, units, records, bins


def test_parts_hold_parquet_files_listed_with_their_sizes(tmp_path):
    path = tmp_path / "run"
    _, units, _, _ = fake_run(path, n_units=4, scans_per_unit=3)
    part = json.loads((path / "parts" / f"{units[0].unit_id}.json").read_text())
    assert "records" not in part and part["n_records"] == 3
    for rel in (f"parts/records/{units[0].unit_id}.parquet", f"parts/range_bins/{units[0].unit_id}.parquet"):
        assert part["files"][rel] == (path / rel).stat().st_size
    assert len(C.read_parquet(path / "parts" / "records" / f"{units[0].unit_id}.parquet")) == 3


def test_finalize_writes_todays_csv_bytes_and_summary_from_batches(fake):
    path, manifest, units, records, bins = fake
    assert len(list(C.iter_chunks(path / "records.parquet", rows=2048))) > 1, "the records must come in more than one batch"
    rec_csv, bins_csv, summary_csv = _old_tables(manifest, units, records, bins)
    assert (path / "records.csv").read_text() == rec_csv
    assert (path / "range_bins.csv").read_text() == bins_csv
    assert (path / "summary.csv").read_text() == summary_csv
    man = json.loads((path / "manifest.json").read_text())
    assert man["n_scan_results"] == rec_csv.count("\n") - 1
    assert man["n_errors"] == pd.read_csv(path / "records.csv")["status"].eq("error").sum() > 0


def test_parquet_and_csv_read_back_as_the_same_frames(fake):
    path = fake[0]
    run = load_run(path)
    pd.testing.assert_frame_equal(run.records, pd.read_csv(path / "records.csv", dtype=READ_STR), check_exact=True)
    pd.testing.assert_frame_equal(run.range_bins, pd.read_csv(path / "range_bins.csv"), check_exact=True)
    legacy = summarize(pd.read_csv(path / "records.csv", dtype=READ_STR), in_sample={})
    assert run.summary().to_csv(index=False) == legacy.to_csv(index=False)


def test_run_parquet_tables_have_the_record_columns_and_sorted_rows(fake):
    path = fake[0]
    schema = C.parquet_schema(path / "records.parquet")
    assert list(schema) == RECORD_COLUMNS
    assert schema["tp"][0] == "BIGINT" and schema["scan_id"][0] == "VARCHAR" and schema["latency_ms"][0] == "DOUBLE"
    keys = C.read_parquet(path / "records.parquet", "SELECT filter_key, dataset_key, scan_index FROM t")
    assert keys.equals(keys.sort_values(["filter_key", "dataset_key", "scan_index"]).reset_index(drop=True))


def test_text_columns_get_the_types_read_csv_infers(tmp_path):
    """A hash of digits only reads as int64 from a CSV; from Parquet it must too (and so on)."""
    import io

    text = "digits,sci,flags,words,empty,kept\n123456789012,12e34,True,a b,,0012\n000000000007,5e6,False,c,,7\n"
    want = pd.read_csv(io.StringIO(text), dtype={"kept": str})
    raw = pd.read_csv(io.StringIO(text), dtype=str).astype(object)
    raw = raw.where(raw.notna(), None)
    C.write_parquet(tmp_path / "t.parquet", C.typed_frame(raw.to_dict("records"), list(raw.columns), (), list(raw.columns)))
    got = C.pandas_like_csv(pd.concat(list(C.iter_chunks(tmp_path / "t.parquet"))), ("kept",))
    assert want["digits"].dtype.kind == "i" and want["sci"].dtype.kind == "f" and want["flags"].dtype == bool
    pd.testing.assert_frame_equal(got.reset_index(drop=True), want, check_exact=True)


@pytest.mark.parametrize("run_dir", STORED, ids=[f"{p.parent.name}/{p.name}" for p in STORED])
def test_a_converted_stored_run_reads_the_same(run_dir, tmp_path):
    t = tmp_path / run_dir.name
    shutil.copytree(run_dir, t)
    before = load_run(t)
    rec, rb, summ = before.records, before.range_bins, before.summary().to_csv(index=False)
    assert {p.name for p in S.tables_to_parquet(t)} == {"records.parquet", "range_bins.parquet"}
    after = load_run(t)
    pd.testing.assert_frame_equal(after.records, rec, check_exact=True)
    pd.testing.assert_frame_equal(after.range_bins, rb, check_exact=True)
    assert after.summary().to_csv(index=False) == summ


def test_a_fresh_run_reads_the_same_from_parquet_and_csv(tmp_path):
    out = tmp_path / "run"
    run_benchmark([FilterSpec.of("none"), FilterSpec.of("random", seed=4)], [DatasetSpec.of("toy")], run_dir=out, max_scans=3)
    run = load_run(out)
    assert (out / "records.parquet").is_file() and not (out / "parts").exists()
    csv = pd.read_csv(out / "records.csv", dtype=READ_STR)
    pd.testing.assert_frame_equal(run.records, csv, check_exact=True)
    pd.testing.assert_frame_equal(run.range_bins, pd.read_csv(out / "range_bins.csv"), check_exact=True)
    assert (out / "summary.csv").read_text() == summarize(csv, in_sample=run.manifest["in_sample"]).to_csv(index=False)


def _rows(parquet: Path) -> list[dict]:
    df = C.read_parquet(parquet).astype(object)
    return [{k: (None if pd.isna(v) else v) for k, v in r.items()} for r in df.to_dict("records")]


def test_a_part_of_an_older_snowbench_is_finalized_like_a_new_one(tmp_path):
    """Resume after an upgrade: a part with its records and range bins inline in its JSON gives
    the same tables as the part this version writes."""
    new = tmp_path / "run"
    _, units, _, _ = fake_run(new, n_units=6, scans_per_unit=2)
    expected = tmp_path / "expected"
    shutil.copytree(new, expected)
    u = units[0]
    part_json = new / "parts" / f"{u.unit_id}.json"
    part = json.loads(part_json.read_text())
    rec_rel, bin_rel = f"parts/records/{u.unit_id}.parquet", f"parts/range_bins/{u.unit_id}.parquet"
    inline = {"unit_id": u.unit_id, "error": None,
              "records": _rows(new / rec_rel), "range_bins": _rows(new / bin_rel),
              "files": {k: v for k, v in part["files"].items() if k not in (rec_rel, bin_rel)}}
    for p in (new / rec_rel, new / bin_rel):
        p.unlink()
    part_json.write_text(json.dumps(inline, sort_keys=True, default=int))
    for d in (new, expected):
        with S.RunStore(d) as store:
            store.manifest = json.loads((d / "manifest.json").read_text())
            store.finalize(units)
    for name in ("records.csv", "range_bins.csv", "summary.csv"):
        assert (new / name).read_text() == (expected / name).read_text(), name
    assert len(pd.read_csv(new / "records.csv")) == 12
