"""The columnar store (issue 23): the bottom-k score sample (uniform, deterministic, mergeable in
any order, PR curves within a stated tolerance of the exact ones), and runs of the store before
it (tests/store_v1, written by the old code) read and reproduced by the new one."""

from __future__ import annotations

import json
import shutil
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from runkit import InterruptAfter

import snowbench.columnar as C
import snowbench.store as S
from snowbench.evaluate import _finish_score_sample, _score_sample
from snowbench.report.plots import pr_curve_from_samples
from snowbench.results import load_run
from snowbench.runner import DatasetSpec, FilterSpec, SerialExecutor, run_benchmark
from snowbench.store import read_invocation

V1 = Path(__file__).parent / "store_v1"
TIMING = ("latency_ms", "ms_median", "ms_p95", "hz", "run_id", "host", "machine_id", "worker", "machine_ids")


def _keys(filter_key: str, scan_id: str, n: int, seed: int = 0) -> np.ndarray:
    """The keys as documented (numpy default_rng([seed, crc32('<filter_key>/<scan_id>')])), derived here."""
    return np.random.default_rng([seed, zlib.crc32(f"{filter_key}/{scan_id}".encode())]).random(n)


def _unit_sample(scans, filter_key="f"):
    """Run the score-sample measure over ``scans`` [(scan_id, index, score, label)] as one unit."""
    state, res = {}, SimpleNamespace(score_sample=None)
    for sid, idx, score, label in scans:
        o = SimpleNamespace(view=SimpleNamespace(score=score, label=label), unit=SimpleNamespace(filter_key=filter_key),
                            scan=SimpleNamespace(source_id=sid), index=idx)
        _score_sample(o, res, state)
    _finish_score_sample(res, state)
    return res.score_sample


def _scans(n_scans, n_points, seed=1):
    g = np.random.default_rng(seed)
    out = []
    for i in range(n_scans):
        label = (g.random(n_points) < 0.1 + 0.02 * i).astype(np.int8)
        label[g.random(n_points) < 0.05] = -1  # ignored points are never sampled
        score = (g.normal(size=n_points) + 1.5 * label).astype(np.float32)
        out.append((f"seq/{i:06d}", i, score, label))
    return out


def test_unit_sample_is_the_k_smallest_keys_of_all_scored_points(monkeypatch):
    monkeypatch.setattr(C, "SCORE_SAMPLE_TOTAL", 700)
    scans = _scans(6, 500)
    got = _unit_sample(scans)
    # brute force: every scored point with its key, then the 700 smallest
    rows = [(k, idx, j) for sid, idx, _, lab in scans
            for j, k in zip(np.flatnonzero(lab >= 0), _keys("f", sid, int((lab >= 0).sum())), strict=True)]
    rows.sort()
    want = sorted((idx, k) for k, idx, _ in rows[:700])
    assert sorted(zip(got["scan_index"].tolist(), got["key"].tolist(), strict=True)) == want
    assert int(got["n_scored"]) == len(rows)
    by_scan = {idx: (score, lab) for _, idx, score, lab in scans}
    for idx, k, s, lab in zip(got["scan_index"], got["key"], got["score"], got["label"], strict=True):
        score, label = by_scan[idx]
        j = np.flatnonzero(label >= 0)[np.flatnonzero(_keys("f", scans[idx][0], int((label >= 0).sum())) == k)[0]]
        assert s == score[j] and lab == label[j] and lab >= 0


def test_merge_of_unit_samples_is_the_same_in_any_order_and_equals_one_unit(monkeypatch):
    monkeypatch.setattr(C, "SCORE_SAMPLE_TOTAL", 900)
    scans = _scans(8, 400, seed=2)
    whole = _unit_sample(scans)
    parts = [_unit_sample(scans[i:i + 2]) for i in range(0, 8, 2)]
    for order in ([0, 1, 2, 3], [3, 1, 0, 2], [2, 3, 1, 0]):
        merged = C.merge_bottom_k([parts[i] for i in order], 900)
        assert sorted(merged["key"].tolist()) == sorted(whole["key"].tolist())


def test_bottom_k_is_a_uniform_sample_chi_square():
    from scipy.stats import chi2

    n, k, reps = 60, 12, 3000
    hits = np.zeros(n)
    for r in range(reps):
        keys = C.point_keys("f", "s", n, seed=r)
        half = {"score": np.arange(n, dtype=np.float32), "label": np.zeros(n, np.int8),
                "scan_index": np.zeros(n, np.int32), "key": keys}
        # two halves merged: the merged sample must be uniform too
        a = C.bottom_k([{c: v[: n // 2] for c, v in half.items()}], k)
        b = C.bottom_k([{c: v[n // 2:] for c, v in half.items()}], k)
        got = C.merge_bottom_k([a, b], k)
        assert len(got["score"]) == k and len(set(got["score"].tolist())) == k  # without replacement
        hits[got["score"].astype(int)] += 1
    expected = reps * k / n
    stat = float(((hits - expected) ** 2 / expected).sum())
    assert chi2.sf(stat, n - 1) > 1e-4, stat


def test_pr_curve_and_ap_of_the_default_sample_are_within_tolerance_of_the_exact_ones(tmp_path):
    """The documented tolerance (docs/runs-and-store.md): AP within 0.01 and precision within 0.02
    at recall 0.1 ... 0.9, against sklearn on every scored point, at the default total."""
    from sklearn.metrics import average_precision_score, precision_recall_curve

    scans = _scans(24, 40_000, seed=3)  # 960,000 points: the 200,000-point sample is a real subsample
    paths = []
    for i in range(0, 24, 6):  # four units, merged by the store
        part = _unit_sample(scans[i:i + 6])
        paths.append(tmp_path / f"u{i}.npz")
        np.savez(paths[-1], **part)
    frame, method = S._merged_sample(paths)
    assert method == "bottom-k" and len(frame) == C.SCORE_SAMPLE_TOTAL
    score = np.concatenate([s for _, _, s, _ in scans])
    label = np.concatenate([lab for _, _, _, lab in scans])
    keep = label >= 0
    assert frame["weight"].sum() == pytest.approx(keep.sum(), rel=1e-6)
    exact_ap = average_precision_score(label[keep], score[keep])
    sample_ap = average_precision_score(frame["label"], frame["score"], sample_weight=frame["weight"])
    assert abs(sample_ap - exact_ap) < 0.01
    p_exact, r_exact, _ = precision_recall_curve(label[keep], score[keep])
    p_s, r_s = pr_curve_from_samples(frame["score"], frame["label"], frame["weight"])
    grid = np.linspace(0.1, 0.9, 9)
    at = lambda p, r: np.array([p[r >= g].max() for g in grid])  # noqa: E731 - interpolated precision
    assert np.abs(at(p_exact, r_exact) - at(np.asarray(p_s), np.asarray(r_s))).max() < 0.02


# ---- runs ---------------------------------------------------------------------------------
def _rerun(old: Path, out: Path, **kw) -> Path:
    inv = read_invocation(old)
    return run_benchmark(inv["filters"], inv["datasets"], run_dir=out, max_scans=inv["max_scans"],
                         keep_arrays=inv["keep_arrays"], warmup=inv["warmup"], scores=inv["scores"], seed=inv["seed"], **kw)


def _no_timing(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=[c for c in df.columns if c in TIMING]).reset_index(drop=True)


def _same_run_tables(old: Path, new: Path) -> None:
    for name in ("records.csv", "summary.csv", "range_bins.csv"):
        a, b = pd.read_csv(old / name), pd.read_csv(new / name)
        pd.testing.assert_frame_equal(_no_timing(a), _no_timing(b), check_exact=True, obj=name)
    pd.testing.assert_frame_equal(_no_timing(load_run(old).summary()), _no_timing(load_run(new).summary()))


def test_old_toy_run_reads_and_a_new_run_reproduces_it_including_the_sample(tmp_path):
    old = tmp_path / "old"
    shutil.copytree(V1 / "toy", old)
    new = _rerun(old, tmp_path / "new")
    _same_run_tables(old, new)
    a, b = load_run(old), load_run(new)
    man = json.loads((new / "manifest.json").read_text())
    assert man["score_sample"]["total_per_filter_dataset"] == C.SCORE_SAMPLE_TOTAL and man["score_sample"]["seed"] == 0
    for fk in man["filters"]:
        sa, sb = a.score_sample("toy", fk), b.score_sample("toy", fk)
        assert (sa is None) == (sb is None), fk
        if sa is None:
            continue
        assert (new / "scores" / "toy" / f"{fk}.parquet").is_file() and (old / "scores" / "toy" / f"{fk}.npz").is_file()
        # fewer scored points than either sample size: both keep every one, in point order
        for col in ("score", "label", "scan_index", "weight"):
            assert sa[col].dtype == sb[col].dtype and np.array_equal(sa[col], sb[col]), (fk, col)


@pytest.mark.slow
def test_old_synthetic_run_and_a_new_one_give_the_same_report_tables(tmp_path):
    from snowbench.report.build import build_report

    old = tmp_path / "old"
    shutil.copytree(V1 / "synthetic", old)
    new = _rerun(old, tmp_path / "new")
    _same_run_tables(old, new)
    ra = build_report([old], tmp_path / "ra", n_resamples=200, quiet=True, html=False)
    rb = build_report([new], tmp_path / "rb", n_resamples=200, quiet=True, html=False)
    ids = (json.loads((old / "manifest.json").read_text())["run_id"], json.loads((new / "manifest.json").read_text())["run_id"])
    names = sorted(p.name for p in (ra["dir"] / "tables").glob("*.csv"))
    assert names and names == sorted(p.name for p in (rb["dir"] / "tables").glob("*.csv"))
    for name in names:
        a = pd.read_csv(ra["dir"] / "tables" / name).replace(ids[0], "RUN", regex=True)
        b = pd.read_csv(rb["dir"] / "tables" / name).replace(ids[1], "RUN", regex=True)
        keep = [c for c in a.columns if c not in TIMING and not any(t in c.lower() for t in ("ms", "hz", "latency"))]
        pd.testing.assert_frame_equal(a[keep], b[keep], obj=name)


FS = [FilterSpec.of("random", seed=3), FilterSpec.of("dror")]
SYN = [DatasetSpec.of("synthetic", n_scans=2, sensor="vlp32c", snowfall_mmh=[0.5, 2.0])]


class _Reversed(SerialExecutor):
    def map_unordered(self, fn, units, on_scan=None):
        for u in reversed(list(units)):
            yield fn(u)


def _samples(run: Path) -> dict:
    out = {}
    for p in sorted((run / "scores").rglob("*.parquet")):
        out[p.relative_to(run)] = C.read_parquet(p)
    return out


@pytest.mark.slow
def test_sample_of_a_run_does_not_depend_on_unit_order_and_survives_an_interrupted_finalize(tmp_path, monkeypatch):
    monkeypatch.setattr(C, "SCORE_SAMPLE_TOTAL", 5000)  # smaller than one scan: units really subsample
    a = run_benchmark(FS, SYN, run_dir=tmp_path / "a", keep_arrays=0)
    b = run_benchmark(FS, SYN, run_dir=tmp_path / "b", keep_arrays=0, executor=_Reversed())
    sa, sb = _samples(a), _samples(b)
    assert len(sa) == 2 and sa.keys() == sb.keys()
    for k in sa:
        assert len(sa[k]) == 5000
        pd.testing.assert_frame_equal(sa[k], sb[k])  # same points, same order
    # finalize stopped while writing the second sample: parts kept, the run incomplete; a resume finishes it
    real, calls = S.write_parquet, []

    def failing(path, frame):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(path, frame)

    monkeypatch.setattr(S, "write_parquet", failing)
    with pytest.raises(OSError):
        run_benchmark(FS, SYN, run_dir=tmp_path / "c", keep_arrays=0)
    c = tmp_path / "c"
    assert json.loads((c / "manifest.json").read_text())["status"] == "incomplete" and (c / "parts").is_dir()
    assert not list((c / "scores").rglob("*.tmp"))  # no half-written file left
    monkeypatch.setattr(S, "write_parquet", real)
    run_benchmark(FS, SYN, run_dir=c, resume=True, keep_arrays=0)
    assert json.loads((c / "manifest.json").read_text())["status"] == "complete"
    sc = _samples(c)
    for k in sa:
        pd.testing.assert_frame_equal(sa[k], sc[k])


@pytest.mark.slow
def test_resume_with_a_part_of_the_old_format_keeps_its_per_scan_sample(tmp_path, monkeypatch):
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(FS, SYN, run_dir=out, keep_arrays=0, executor=InterruptAfter(1))
    (pj,) = (out / "parts").glob("*.json")
    part = json.loads(pj.read_text())
    rel = f"parts/scores/{part['unit_id']}.npz"
    with np.load(out / rel) as z:
        new = {k: z[k] for k in z.files}
    n = len(new["key"])
    # what an older snowbench wrote for that unit: a sample with weights, no keys
    old = {"score": new["score"], "label": new["label"], "scan_index": new["scan_index"],
           "weight": np.full(n, int(new["n_scored"]) / n, np.float32)}
    np.savez(out / rel, **old)
    part["files"][rel] = (out / rel).stat().st_size
    pj.write_text(json.dumps(part))
    run_benchmark(FS, SYN, run_dir=out, resume=True, keep_arrays=0)
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete" and "older snowbench" in man["score_sample"]["method"]
    fk = part["unit_id"].split("__")[0]
    dk = part["unit_id"].split("__")[1]
    s = load_run(out).score_sample(dk, fk)
    rec = load_run(out).records
    n_scored = rec[(rec.filter_key == fk)]["n_points"].sum()  # synthetic: every point is labelled 0 or 1
    assert s["weight"].sum() == pytest.approx(n_scored, rel=1e-5)


RESULT_RUNS = sorted(p.parent for p in (V1.parent.parent / "results").glob("*/*/manifest.json"))


@pytest.mark.parametrize("run_dir", RESULT_RUNS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_stored_runs_of_the_repository_read_back_to_their_own_summary_bytes(run_dir):
    """results/baselines/* and results/examples/* are real run directories of older versions."""
    assert load_run(run_dir).summary().to_csv(index=False) == (run_dir / "summary.csv").read_text()


def test_the_repository_holds_stored_runs_to_check():
    assert len(RESULT_RUNS) >= 4


def test_parquet_helpers_share_one_database_but_not_their_views(tmp_path):
    """Every helper opens a cursor on one in-memory database per process: a file read while
    another file is being streamed, and files written from several threads at once, are each
    their own (temp views and registered frames belong to one cursor)."""
    import threading

    import snowbench.columnar as C

    frames = {i: pd.DataFrame({"a": np.arange(5000) + 10_000 * i, "b": [f"s{i}"] * 5000}) for i in range(6)}
    errors = []

    def write(i):
        try:
            C.write_parquet(tmp_path / f"{i}.parquet", frames[i])
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(i,)) for i in frames]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for i, want in frames.items():
        got = C.read_parquet(tmp_path / f"{i}.parquet")
        assert got["a"].tolist() == want["a"].tolist() and set(got["b"]) == {f"s{i}"}
    outer = C.iter_chunks(tmp_path / "0.parquet", rows=2048)
    first = next(outer)
    inner = pd.concat(list(C.iter_chunks(tmp_path / "1.parquet", rows=2048)))  # while 0.parquet streams
    rest = pd.concat([first, *outer])
    assert rest["a"].tolist() == frames[0]["a"].tolist() and inner["a"].tolist() == frames[1]["a"].tolist()


def test_duckdb_out_of_memory_is_a_memory_error(monkeypatch):
    """DuckDB's OutOfMemoryException, and its library failing to load under `ulimit -v`, reach
    the CLI as MemoryError ("out of memory", exit 1); other errors pass unchanged."""
    import duckdb

    import snowbench.columnar as C
    import snowbench.executors.local as L

    with pytest.raises(MemoryError, match="DuckDB: Out of Memory Error"):
        with C.duckdb_memory():
            raise duckdb.OutOfMemoryException("Out of Memory Error: Allocation failure\nmore")
    with pytest.raises(duckdb.IOException):
        with C.duckdb_memory():
            raise duckdb.IOException("disk")
    monkeypatch.setattr(L, "address_space_limit", lambda: 300_000 * 1024)
    with pytest.raises(MemoryError, match="300000 KiB"):
        with C.duckdb_memory(loading=True):
            raise ImportError("libduckdb.so: cannot map")
    with pytest.raises(OSError):  # not while loading: a disk error stays a disk error
        with C.duckdb_memory():
            raise OSError(28, "No space left on device")
    monkeypatch.setattr(L, "address_space_limit", lambda: None)
    with pytest.raises(ImportError):
        with C.duckdb_memory(loading=True):
            raise ImportError("no duckdb")


@pytest.mark.parametrize("total", [700, 1500, 10_000])
@pytest.mark.parametrize("tied_keys", [False, True])
def test_numba_candidates_keep_the_same_rows_in_the_same_order_as_the_chunks(monkeypatch, total, tied_keys):
    """The score sample's two paths (numba kernels in a process that has numba, per-scan chunks
    otherwise) give the same columns, row for row: with cuts (700, 1500: the units hold several
    times the total), without (10,000), and with keys rounded to 1/256 so that many tie at the
    k-th value (bottom_k's rule for ties)."""
    import snowbench.evaluate as E

    pytest.importorskip("numba")
    monkeypatch.setattr(C, "SCORE_SAMPLE_TOTAL", total)
    if tied_keys:
        real = C.point_keys

        def coarse(*a, **k):
            out = real(*a, **k)
            out[:] = np.floor(out * 256) / 256
            return out

        monkeypatch.setattr(E, "point_keys", coarse)
    scans = _scans(7, 800, seed=4)
    scans[2] = (scans[2][0], 2, scans[2][2].astype(np.float64), scans[2][3].astype(np.int32))  # other dtypes
    monkeypatch.setattr(E, "_kernels_loaded", lambda: False)
    want = _unit_sample(scans)
    monkeypatch.setattr(E, "_kernels_loaded", lambda: True)
    got = _unit_sample(scans)
    assert set(got) == set(want)
    for name in want:
        assert got[name].dtype == want[name].dtype, name
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    assert len(want["key"]) == min(total, int(want["n_scored"]))
