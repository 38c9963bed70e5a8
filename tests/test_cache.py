"""The on-disk scan cache: hits, misses on changed files, corrupt entries, concurrent writers,
the size bound and ``--no-cache``. Every test points SNOWBENCH_CACHE at its own folder."""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from snowbench.datasets.wads import WADSDataset

from snowbench import cache
from snowbench.dataset import DatasetError


@pytest.fixture()
def cache_dir(tmp_path, monkeypatch) -> Path:
    d = tmp_path / "cache"
    monkeypatch.setenv("SNOWBENCH_CACHE", str(d))
    monkeypatch.delenv("SNOWBENCH_NO_CACHE", raising=False)
    monkeypatch.delenv("SNOWBENCH_CACHE_SIZE", raising=False)
    return d / cache.CACHE_FORMAT


@pytest.fixture()
def wads_copy(tmp_path, wads_root) -> Path:
    """Two real frames copied to a writable folder (tmp only; never into the repository)."""
    root = tmp_path / "wads"
    for sub in ("velodyne", "labels"):
        (root / "sequences" / "36" / sub).mkdir(parents=True)
    for stem in ("042223", "042224"):
        shutil.copy(wads_root / "sequences/36/velodyne" / f"{stem}.bin", root / "sequences/36/velodyne")
        shutil.copy(wads_root / "sequences/36/labels" / f"{stem}.label", root / "sequences/36/labels")
    return root


def _entries(d: Path) -> list[Path]:
    return sorted(p for p in d.glob("??/*") if not p.name.startswith(".")) if d.exists() else []


def _assert_same_scan(a, b):
    assert a.source_id == b.source_id and a.intensity_scale == b.intensity_scale and a.profile == b.profile
    for f in ("xyz", "intensity", "reflectivity", "ring", "label"):
        x, y = getattr(a, f), getattr(b, f)
        assert (x is None) == (y is None), f
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), f
    assert a.meta.keys() == b.meta.keys()
    for k in a.meta:
        assert np.array_equal(a.meta[k], b.meta[k]), k


def _uncached(ds, i):
    return ds._load_uncached(i)


def test_hit_is_memory_mapped_and_equal_to_a_fresh_load(cache_dir, wads_root, monkeypatch):
    ds = WADSDataset(root=wads_root, frames="042223")
    first = ds.load(0)  # miss: built and written
    assert len(_entries(cache_dir)) == 1
    monkeypatch.setattr(WADSDataset, "_load_uncached", lambda self, i: pytest.fail("a hit must not rebuild"))
    hit = ds.load(0)
    monkeypatch.undo()
    _assert_same_scan(hit, first)
    _assert_same_scan(hit, _uncached(WADSDataset(root=wads_root, frames="042223"), 0))
    assert isinstance(hit.meta["raw_inverse"], np.memmap) and not hit.xyz.flags.writeable


def test_protocol_changes_the_key(cache_dir, wads_root):
    WADSDataset(root=wads_root, frames="042223").load(0)
    raw = WADSDataset(root=wads_root, frames="042223", dedup=False).load(0)
    relab = WADSDataset(root=wads_root, frames="042223", lisnownet_relabel=True).load(0)
    assert len(_entries(cache_dir)) == 3
    assert len(raw) == raw.meta["n_raw_points"] > len(relab)
    assert (relab.label == -1).any()


def test_changed_source_file_is_a_miss(cache_dir, wads_copy):
    ds = WADSDataset(root=wads_copy, frames="042223")
    before = ds.load(0)
    b, lab = ds.paths(0)
    # Drop the last raw point from both files: a new size, so a new key.
    pts = np.fromfile(b, np.float32).reshape(-1, 4)[:-1]
    pts.tofile(b)
    np.fromfile(lab, np.uint32)[:-1].tofile(lab)
    after = WADSDataset(root=wads_copy, frames="042223").load(0)
    assert after.meta["n_raw_points"] == before.meta["n_raw_points"] - 1
    _assert_same_scan(after, _uncached(ds, 0))
    # Same size, new content and mtime: also a miss (mtime_ns is in the key).
    pts[0, 3] += 1.0
    pts.tofile(b)
    st = os.stat(b)
    os.utime(b, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    again = ds.load(0)
    _assert_same_scan(again, _uncached(ds, 0))
    assert len(_entries(cache_dir)) == 3


@pytest.mark.parametrize("damage", ["flip_byte", "truncate_array", "garbage_json", "missing_json", "other_key"])
def test_corrupt_entry_is_rebuilt_not_trusted(cache_dir, wads_root, damage):
    ds = WADSDataset(root=wads_root, frames="042223")
    good = ds.load(0)
    (entry,) = _entries(cache_dir)
    meta = json.loads((entry / "entry.json").read_text())
    xyz_file = entry / meta["arrays"]["xyz"]["file"]
    if damage == "flip_byte":
        data = bytearray(xyz_file.read_bytes())
        data[-5] ^= 0xFF
        xyz_file.write_bytes(bytes(data))
    elif damage == "truncate_array":
        xyz_file.write_bytes(xyz_file.read_bytes()[:-16])
    elif damage == "garbage_json":
        (entry / "entry.json").write_text("{not json")
    elif damage == "missing_json":
        (entry / "entry.json").unlink()
    else:
        meta["key"] = "0" * 64
        (entry / "entry.json").write_text(json.dumps(meta))
    again = WADSDataset(root=wads_root, frames="042223").load(0)
    _assert_same_scan(again, good)
    # The entry was replaced by a good one: the next load is a verified hit.
    (entry2,) = _entries(cache_dir)
    assert entry2 == entry and cache._read_entry(entry, meta["key"] if damage != "other_key" else
                                                 json.loads((entry / "entry.json").read_text())["key"],
                                                 meta["sources"]) is not None


def _load_in_child(args):
    cache_env, root, barrier = args
    os.environ["SNOWBENCH_CACHE"] = cache_env
    barrier.wait()
    s = WADSDataset(root=root, frames="042223").load(0)
    return len(s), int(s.label.sum()), float(s.xyz.astype(np.float64).sum())


@pytest.mark.slow
def test_concurrent_writers_of_one_key(cache_dir, wads_root):
    ctx = multiprocessing.get_context("spawn")
    n = 3
    with ctx.Manager() as mgr:
        barrier = mgr.Barrier(n)
        with ctx.Pool(n) as pool:
            got = pool.map(_load_in_child, [(str(cache_dir.parent), str(wads_root), barrier)] * n)
    want = _uncached(WADSDataset(root=wads_root, frames="042223"), 0)
    assert set(got) == {(len(want), int(want.label.sum()), float(want.xyz.astype(np.float64).sum()))}
    (entry,) = _entries(cache_dir)
    assert not [p for p in entry.parent.iterdir() if p.name.startswith(".")]  # no temporary left over
    _assert_same_scan(WADSDataset(root=wads_root, frames="042223").load(0), want)


def test_lost_race_keeps_the_winner(cache_dir, wads_root, monkeypatch):
    ds = WADSDataset(root=wads_root, frames="042223")
    ds.load(0)
    (entry,) = _entries(cache_dir)
    before = (entry / "entry.json").stat().st_ino
    # A writer that finds the folder taken (the other process renamed first) discards its copy.
    assert cache._write_entry(entry, "k", [], {"a": np.arange(3)}, {}) is False
    assert (entry / "entry.json").stat().st_ino == before
    assert not [p for p in entry.parent.iterdir() if p.name.startswith(".")]


def test_size_bound_evicts_least_recently_used(cache_dir, wads_root, monkeypatch):
    ds = WADSDataset(root=wads_root, frames="042223-042225")
    ds.load(0)
    one = cache._entry_size(_entries(cache_dir)[0])
    monkeypatch.setenv("SNOWBENCH_CACHE_SIZE", str(int(2.5 * one)))
    ds.load(1)
    ds.load(0)  # a hit: scan 0 is now more recently used than scan 1
    # scan 0 is the most recent use, also on coarse clocks (entries sort by key hash, not scan order)
    (first,) = [e for e in _entries(cache_dir)
                if json.loads((e / "entry.json").read_text())["source_id"] == "wads/36/042223"]
    os.utime(first / "entry.json")
    ds.load(2)  # three entries exceed the bound: the least recently used (scan 1) goes
    kept = {json.loads((e / "entry.json").read_text())["source_id"] for e in _entries(cache_dir)}
    assert len(kept) == 2 and "wads/36/042224" not in kept
    assert cache.cache_max_bytes() == int(2.5 * one)
    monkeypatch.setenv("SNOWBENCH_CACHE_SIZE", "1.5G")
    assert cache.cache_max_bytes() == int(1.5 * (1 << 30))
    monkeypatch.setenv("SNOWBENCH_CACHE_SIZE", "lots")
    with pytest.raises(ValueError, match="SNOWBENCH_CACHE_SIZE"):
        cache.cache_max_bytes()


def test_eviction_removes_a_killed_writers_old_temporary(cache_dir, wads_root):
    WADSDataset(root=wads_root, frames="042223").load(0)
    (entry,) = _entries(cache_dir)
    old = entry.parent / ".abandoned.tmp"
    fresh = entry.parent / ".inflight.tmp"
    old.mkdir()
    fresh.mkdir()
    os.utime(old, (0, 0))
    cache.evict(cache_dir)
    assert not old.exists() and fresh.exists() and entry.exists()


def test_missing_source_still_raises_the_readers_error(cache_dir, wads_copy):
    ds = WADSDataset(root=wads_copy, frames="042223")
    ds.paths(0)[1].unlink()
    with pytest.raises(DatasetError, match="label file not found"):
        ds.load(0)


def test_unwritable_cache_only_warns(tmp_path, monkeypatch, wads_root, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("SNOWBENCH_CACHE", str(blocker))  # a file, so no folder can be made below it
    monkeypatch.delenv("SNOWBENCH_NO_CACHE", raising=False)
    s = WADSDataset(root=wads_root, frames="042223").load(0)
    _assert_same_scan(s, _uncached(WADSDataset(root=wads_root, frames="042223"), 0))
    assert "cannot write" in caplog.text


def test_synthetic_scans_are_cached_too(cache_dir):
    from snowbench.datasets.synthetic import SyntheticDataset

    ds = SyntheticDataset(n_scans=1, seed=3)
    a = ds.load(0)
    b = SyntheticDataset(n_scans=1, seed=3).load(0)
    assert len(_entries(cache_dir)) == 1
    _assert_same_scan(a, b)
    SyntheticDataset(n_scans=1, seed=4).load(0)
    assert len(_entries(cache_dir)) == 2


def _run(args, out):
    from snowbench.cli import main

    assert main(["run", "--filters", "dror,lior", "--dataset", "wads", "--max-scans", "2", "--quiet",
                 "--out", str(out), *args]) == 0
    return pd.read_csv(out / "records.csv")


@pytest.mark.slow
def test_no_cache_flag_reads_sources_and_counts_are_identical(cache_dir, wads_root, tmp_path, monkeypatch):
    cols = ["filter_key", "scan_index", "n_points", "n_pred_snow", "n_label_snow", "tp", "fp", "fn", "tn", "ignored"]
    off = _run(["--data-root", str(wads_root), "--no-cache"], tmp_path / "off")
    # the flag reached the worker processes as an argument of their units, not through the
    # environment, and ends with the run
    assert "SNOWBENCH_NO_CACHE" not in os.environ and not _entries(cache_dir)
    assert cache.cache_enabled()
    on = _run(["--data-root", str(wads_root)], tmp_path / "on")
    assert len(_entries(cache_dir)) == 2
    hit = _run(["--data-root", str(wads_root)], tmp_path / "hit")
    for df in (on, hit):
        pd.testing.assert_frame_equal(off[cols], df[cols])
    s_off = pd.read_csv(tmp_path / "off" / "summary.csv").drop(columns=["ms_median", "ms_p95", "hz"])
    s_hit = pd.read_csv(tmp_path / "hit" / "summary.csv").drop(columns=["ms_median", "ms_p95", "hz"])
    pd.testing.assert_frame_equal(s_off, s_hit)


def _assert_bit_identical(a, b):
    """Every array of two scans has the same dtype, shape and bytes; the scalars are equal."""
    assert (a.source_id, a.intensity_scale, a.profile) == (b.source_id, b.intensity_scale, b.profile)
    arrays_a = {f: getattr(a, f) for f in cache._SCAN_FIELDS} | {f"meta.{k}": v for k, v in a.meta.items() if isinstance(v, np.ndarray)}
    arrays_b = {f: getattr(b, f) for f in cache._SCAN_FIELDS} | {f"meta.{k}": v for k, v in b.meta.items() if isinstance(v, np.ndarray)}
    assert arrays_a.keys() == arrays_b.keys()
    for name, x in arrays_a.items():
        y = arrays_b[name]
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.ascontiguousarray(x).tobytes() == np.ascontiguousarray(y).tobytes(), name
    assert {k: v for k, v in a.meta.items() if not isinstance(v, np.ndarray)} == \
        {k: v for k, v in b.meta.items() if not isinstance(v, np.ndarray)}


@pytest.mark.data
@pytest.mark.slow
def test_every_wads_mini_hit_is_bit_identical_to_the_uncached_read_with_int32_maps(cache_dir, wads_root):
    ds = WADSDataset(root=wads_root)
    assert len(ds) == 12
    for i in range(len(ds)):
        ds.load(i)                      # miss: built and written
        hit = ds.load(i)
        fresh = ds._load_uncached(i)    # the reader without the cache
        _assert_bit_identical(hit, fresh)
        inv, idx = hit.meta["raw_inverse"], hit.meta["raw_index"]
        assert inv.dtype == idx.dtype == np.int32 and isinstance(inv, np.memmap)
        # the maps index as np.unique's int64 ones do: raw rows from kept points and back
        raw = np.fromfile(Path(ds.paths(i)[0]), dtype=np.float32).reshape(-1, 4)
        u, ridx, rinv = np.unique(raw, axis=0, return_index=True, return_inverse=True)
        assert np.array_equal(idx, ridx) and np.array_equal(inv, rinv.reshape(-1))
        assert np.array_equal(hit.xyz, raw[idx, :3]) and np.array_equal(hit.xyz[inv], raw[:, :3])
    sizes = [sum(f.stat().st_size for f in e.iterdir()) for e in _entries(cache_dir)]
    assert len(sizes) == 12 and max(sizes) <= 3_600_000  # was 5.8 MB with int64 maps, unnarrowed


def test_entries_store_narrow_dtypes_and_restore_their_own(cache_dir, wads_root):
    ds = WADSDataset(root=wads_root, frames="042223")
    first = ds.load(0)
    (entry,) = _entries(cache_dir)
    listing = json.loads((entry / "entry.json").read_text())["arrays"]
    stored = {name: np.load(entry / spec["file"]) for name, spec in listing.items()}
    assert stored["meta.raw_index"].dtype == stored["meta.raw_inverse"].dtype == np.int32
    assert stored["xyz"].dtype == np.float32
    # WADS intensities are whole numbers 0..255: one byte each, cast back to float32 on read
    assert stored["intensity"].dtype == np.uint8 and listing["intensity"]["as"] == "<f4"
    assert np.array_equal(stored["intensity"].astype(np.float32), first.intensity)
    hit = ds.load(0)
    assert hit.intensity.dtype == np.float32 and not hit.meta["raw_label"].flags.writeable
    _assert_bit_identical(hit, first)


@pytest.mark.parametrize("values, dtype, narrow", [
    ([0, 255], np.int64, np.uint8), ([-1, 127], np.int32, np.int8), ([0, 256], np.uint32, np.uint16),
    ([-40000, 5], np.int64, np.int32), ([0, 2**40], np.int64, None), ([1, 2], np.uint8, None),
    ([0.0, 17.0, 255.0], np.float32, np.uint8), ([-3.0, 300.0], np.float64, np.int16),
    ([0.5, 1.0], np.float32, None), ([-0.0, 1.0], np.float32, None), ([np.nan, 1.0], np.float32, None),
    ([np.inf, 1.0], np.float32, None), ([0.0, 70000.0], np.float32, None)])
def test_narrowed_is_exact_or_none(values, dtype, narrow):
    a = np.array(values, dtype=dtype)
    got = cache._narrowed(a)
    if narrow is None:
        assert got is None
    else:
        assert got.dtype == narrow and got.astype(dtype).tobytes() == a.tobytes()


def test_an_older_entry_version_is_not_hit(cache_dir, wads_root, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(cache, "_ENTRY_VERSION", 1)
        WADSDataset(root=wads_root, frames="042223").load(0)
    scan = WADSDataset(root=wads_root, frames="042223").load(0)
    assert len(_entries(cache_dir)) == 2 and scan.meta["raw_inverse"].dtype == np.int32


# ---- the in-memory layer of one run (remember_scans) -------------------------------------
def test_remembered_scans_skip_the_entry_and_share_sealed_arrays(cache_dir, wads_root, monkeypatch):
    monkeypatch.delenv("SNOWBENCH_SCAN_MEMORY", raising=False)
    ds = WADSDataset(root=wads_root, frames=["042223", "042224"])
    with cache.remember_scans("run-a"):
        first = [ds.load(i) for i in range(2)]  # misses: built, written and kept
    first[0].meta["note"] = "changed by a filter"
    reads = []
    real_read = cache._read_entry
    monkeypatch.setattr(cache, "_read_entry", lambda *a: reads.append(a) or real_read(*a))
    with cache.remember_scans("run-a"):  # a later unit of the same run
        again = [ds.load(i) for i in range(2)]
    assert reads == []  # no entry.json, no CRC: served from memory
    for a, b in zip(first, again, strict=True):
        assert a is not b and np.shares_memory(a.xyz, b.xyz)
        _assert_bit_identical(b, _uncached(WADSDataset(root=wads_root, frames=a.source_id.split("/")[-1]), 0))
    assert "note" not in again[0].meta  # each load has its own meta dict
    view = again[0].xyz.view()
    with pytest.raises(ValueError):
        view.flags.writeable = True  # the owning array is read-only too
    with cache.remember_scans("run-b"):  # another run forgets run-a's scans
        ds.load(0)
    assert len(reads) == 1
    with cache.remember_scans(""):  # no scope (units built by hand): nothing kept, nothing served
        ds.load(0)
        ds.load(0)
    assert len(reads) == 3
    ds.load(1)  # outside any block: the disk entry, as before
    assert len(reads) == 4
    cache.forget_scans()


def test_scan_memory_budget_keeps_the_first_scans_and_is_off_under_a_limit(cache_dir, wads_root, monkeypatch):
    ds = WADSDataset(root=wads_root, frames=["042223", "042224"])
    one = ds.load(0)
    size = sum(a.nbytes for a in [one.xyz, one.intensity, one.ring, one.label, *one.meta.values()]
               if isinstance(a, np.ndarray))
    monkeypatch.setenv("SNOWBENCH_SCAN_MEMORY", str(int(1.5 * size)))  # room for one of the two
    with cache.remember_scans("run-c"):
        ds.load(0), ds.load(1)
        assert list(cache._MEMORY["scans"]) and len(cache._MEMORY["scans"]) == 1
        assert cache._MEMORY["bytes"] == size
    monkeypatch.setenv("SNOWBENCH_SCAN_MEMORY", "0")
    with cache.remember_scans("run-d"):
        ds.load(0)
        assert not cache._MEMORY["scans"]
    monkeypatch.delenv("SNOWBENCH_SCAN_MEMORY")
    assert cache.scan_memory_bytes() == cache.DEFAULT_SCAN_MEMORY
    import resource

    monkeypatch.setattr(resource, "getrlimit", lambda what: (1 << 32, resource.RLIM_INFINITY))
    assert cache.scan_memory_bytes() == 0  # unset under ulimit -v: off
    monkeypatch.setenv("SNOWBENCH_SCAN_MEMORY", "64M")
    assert cache.scan_memory_bytes() == 64 << 20
    for bad in ("lots", "-1"):
        monkeypatch.setenv("SNOWBENCH_SCAN_MEMORY", bad)
        with pytest.raises(ValueError, match="SNOWBENCH_SCAN_MEMORY"):
            cache.scan_memory_bytes()
    cache.forget_scans()


def test_a_run_reads_each_entry_once_per_process_and_counts_are_unchanged(cache_dir, wads_root, tmp_path, monkeypatch):
    from snowbench.executors import SerialExecutor
    from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

    monkeypatch.delenv("SNOWBENCH_SCAN_MEMORY", raising=False)
    specs = [FilterSpec.of("dror"), FilterSpec.of("dsor"), FilterSpec.of("zero_intensity")]
    data = [DatasetSpec.of("wads", root=str(wads_root), frames=["042223", "042224"])]
    ref = run_benchmark(specs, data, run_dir=tmp_path / "ref", executor=SerialExecutor(), keep_arrays=0, cache=False)
    reads, builds = [], []
    real_read, real_build = cache._read_entry, WADSDataset._load_uncached
    monkeypatch.setattr(cache, "_read_entry", lambda *a: reads.append(a) or real_read(*a))
    monkeypatch.setattr(WADSDataset, "_load_uncached", lambda self, i: builds.append(i) or real_build(self, i))
    run = run_benchmark(specs, data, run_dir=tmp_path / "mem", executor=SerialExecutor(), keep_arrays=0)
    assert sorted(builds) == [0, 1] and len(reads) == 2  # each scan once: a miss (entry looked up), then memory
    assert not cache._MEMORY["scans"]  # forgotten when the run ended
    cols = ["filter_key", "scan_index", "n_points", "tp", "fp", "fn", "tn", "status"]
    pd.testing.assert_frame_equal(pd.read_csv(ref / "records.csv")[cols], pd.read_csv(run / "records.csv")[cols])
    monkeypatch.setenv("SNOWBENCH_SCAN_MEMORY", "lots")
    with pytest.raises(ValueError, match="SNOWBENCH_SCAN_MEMORY"):
        run_benchmark(specs, data, run_dir=tmp_path / "bad", executor=SerialExecutor())
    assert not (tmp_path / "bad").exists()


def _first_unit(root, frames, **kw):
    from snowbench.plan import plan_units, preflight
    from snowbench.runner import DatasetSpec, FilterSpec

    plan = preflight([FilterSpec.of("none")], [DatasetSpec.of("wads", root=str(root), frames=frames)], max_scans=None)
    return plan_units(plan.filters, plan.datasets, max_scans=None, keep_arrays=0, warmup=0, scores=False, run_id="t",
                      filter_meta=plan.filter_meta, dataset_meta=plan.dataset_meta, **kw)[0]


def test_cache_fill_steps_load_the_first_scan_then_the_others_last_first(cache_dir, wads_root, monkeypatch):
    from snowbench.runner import _cache_fill_steps

    frames = ["042223", "042224", "042225", "042226"]
    built = []
    real = WADSDataset._load_uncached
    monkeypatch.setattr(WADSDataset, "_load_uncached", lambda self, i: built.append(i) or real(self, i))
    steps = _cache_fill_steps(_first_unit(wads_root, frames))
    next(steps)  # the dataset is built: nothing loaded yet
    assert built == [] and not _entries(cache_dir)
    next(steps)
    next(steps)
    next(steps)
    assert built == [0, 3, 2] and len(_entries(cache_dir)) == 3  # one scan per step
    steps.close()  # the executor drops the rest once its worker is about to time
    assert built == [0, 3, 2]
    ds = WADSDataset(root=wads_root, frames=frames)
    [ds.load(i) for i in range(4)]
    assert built == [0, 3, 2, 1]  # the unit finds the other three in the cache
    assert list(_cache_fill_steps(_first_unit(wads_root, frames))) == [None] * 5  # build, then 4 hits
    assert built == [0, 3, 2, 1]
    assert list(_cache_fill_steps(_first_unit(wads_root, ["042227"], cache=False))) == []  # --no-cache: nothing
    monkeypatch.setenv("SNOWBENCH_NO_CACHE", "1")
    assert list(_cache_fill_steps(_first_unit(wads_root, ["042228"]))) == []
    assert len(_entries(cache_dir)) == 4 and built == [0, 3, 2, 1]


def test_a_unit_loads_its_scans_ahead_of_its_first_timed_call_within_the_budget(cache_dir, wads_root, monkeypatch):
    """Every scan of the unit is loaded (and kept in memory) before the first timed call when
    the scan memory budget has room for them, only the first ones when it has room for fewer,
    and none ahead with the cache off; the counts are the same each time."""
    import snowbench.runner as runner
    from snowbench.runner import DatasetSpec, FilterSpec, SerialExecutor, run_benchmark

    frames = ["042223", "042224", "042225", "042226"]
    events = []
    real_load, real_timed = WADSDataset.load, runner.timed_call
    monkeypatch.setattr(WADSDataset, "load", lambda self, i: events.append(("load", i)) or real_load(self, i))

    def timed(fn, *a, **k):
        events.append(("timed", None))
        return real_timed(fn, *a, **k)

    monkeypatch.setattr(runner, "timed_call", timed)
    specs, data = [FilterSpec.of("dror")], [DatasetSpec.of("wads", root=str(wads_root), frames=frames)]

    def loads_before_first_timed(run_dir):
        events.clear()
        run = run_benchmark(specs, data, run_dir=run_dir, executor=SerialExecutor(), keep_arrays=0, warmup=1)
        first = events.index(("timed", None))
        return [i for kind, i in events[:first] if kind == "load"], pd.read_csv(run / "records.csv")

    ahead, ref = loads_before_first_timed(cache_dir.parent / "r1")
    assert ahead == [0, 0, 1, 2, 3]  # the warm-up's scan, then every scan first to last
    one = scan_bytes = cache.scan_nbytes(WADSDataset(root=wads_root, frames=["042223"]).load(0))
    monkeypatch.setenv("SNOWBENCH_SCAN_MEMORY", str(int(2.5 * one)))  # room for two of them
    ahead, got = loads_before_first_timed(cache_dir.parent / "r2")
    assert ahead == [0, 0, 1]  # scans 0 and 1 fill the budget: no room for a third
    monkeypatch.setenv("SNOWBENCH_NO_CACHE", "1")
    ahead, off = loads_before_first_timed(cache_dir.parent / "r3")
    assert ahead == [0] and scan_bytes > 0
    cols = ["scan_index", "n_points", "tp", "fp", "fn", "tn", "status"]
    pd.testing.assert_frame_equal(ref[cols], got[cols])
    pd.testing.assert_frame_equal(ref[cols], off[cols])


@pytest.mark.slow
def test_process_executor_is_starting_until_its_worker_is_ready():
    import time

    from snowbench.executors.local import ProcessExecutor
    from snowbench.runner import run_unit

    ex = ProcessExecutor(jobs=1)
    assert not ex.starting()  # no worker started
    ex.start(run_unit)
    assert ex.starting()  # the interpreter and imports take far longer than this line
    deadline = time.monotonic() + 120
    while ex.starting() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not ex.starting() and ex._ready[0].conn.recv()[0] == "ready"
    ex.shutdown()


def _jsonable_by_asdict(obj):
    """The cache key's JSON form as ``dataclasses.asdict`` and ``json`` give it (the reference):
    a dataclass met outside any dataclass carries its class name; arrays, numpy scalars and
    paths become lists, Python numbers and strings."""
    from dataclasses import asdict, is_dataclass

    def walk(o):
        if is_dataclass(o) and not isinstance(o, type):
            return {"__class__": type(o).__qualname__, **asdict(o)}
        if isinstance(o, dict):
            return {str(k): walk(v) for k, v in o.items()}
        return [walk(v) for v in o] if isinstance(o, (list, tuple)) else o

    def plain(o):
        return o.tolist() if isinstance(o, np.ndarray | np.generic) else str(o)

    return json.loads(json.dumps(walk(obj), default=plain))


def test_key_json_equals_the_asdict_form_on_real_and_nested_protocols(wads_root):
    """The key's JSON form reads dataclass fields instead of deep-copying them (asdict) and
    gives the same value: on every wads-mini scan's protocol (its sensor profile a dataclass of
    arrays), and on dataclasses nested in fields, lists, tuples and dicts."""
    from dataclasses import dataclass, field

    ds = WADSDataset(root=wads_root)
    protocols = [ds.cache_protocol(i) for i in range(len(ds))]
    assert any(hasattr(p.get("profile"), "__dataclass_fields__") for p in protocols)

    @dataclass(frozen=True)
    class Inner:
        a: np.ndarray
        b: tuple = (1, 2.5)

    @dataclass
    class Outer:
        inner: Inner
        many: list = field(default_factory=list)
        by_key: dict = field(default_factory=dict)
        where: Path = Path("/x")
        n: np.int64 = np.int64(3)

    nested = {"o": Outer(Inner(np.arange(3.0)), [Inner(np.zeros(2), (np.float32(1.5),))], {7: Inner(np.ones(1))}),
              "t": (Inner(np.arange(2)), [np.bool_(True)]), 3: Path("/y")}
    for p in protocols + [nested]:
        got = cache._jsonable(p)
        assert got == _jsonable_by_asdict(p)
        assert json.dumps(got, sort_keys=True) == json.dumps(_jsonable_by_asdict(p), sort_keys=True)
