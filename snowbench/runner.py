"""The runner: filters × datasets × scans as independent work units.

A work unit is one filter configuration on one sequence of one dataset (stateful filters such
as D-LIOR carry state across the frames of a sequence, so a sequence is never split). Units
are plain, picklable specs (names and parameters, never live objects): a worker rebuilds the
filter and the dataset from them, runs the scans in order and *returns* its results; only the
coordinating process writes files. Nothing assumes one process or shared memory, so a
distributed executor only has to implement :class:`Executor`.

Timing protocol (see :mod:`snowbench.timing`): per unit, ``warmup`` untimed calls on the first
scan, then every scan's ``predict_snow`` call is timed alone with ``perf_counter``. For timings
that you will publish use ``jobs=1`` (the default): parallel units share the cores.
"""

from __future__ import annotations

import concurrent.futures as cf
import datetime as _dt
import hashlib
import json
import logging
import multiprocessing
import os
import shlex
import shutil
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from snowbench import metrics as M
from snowbench.base import SnowFilter
from snowbench.provenance import git_info, machine_info, package_versions, thread_info
from snowbench.registry import datasets as dataset_registry
from snowbench.registry import filters as filter_registry
from snowbench.results import (
    DEFAULT_RUNS_DIR,
    RANGE_BINS,
    RECORD_COLUMNS,
    atomic_save_npz,
    atomic_write_text,
    summarize,
    write_json,
)
from snowbench.timing import timed_call

__all__ = [
    "FilterSpec", "DatasetSpec", "WorkUnit", "UnitResult", "Executor", "SerialExecutor",
    "ProcessExecutor", "run_benchmark", "run_unit", "RunError", "make_executor",
]

log = logging.getLogger("snowbench.runner")

SCORE_SAMPLE_PER_SCAN = 20000  # points per scan kept (uniformly at random) for PR curves


class RunError(RuntimeError):
    """A run cannot start or resume (bad specs, a run directory that does not match)."""


def _short_hash(obj: Any, n: int = 8) -> str:
    blob = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:n]


@dataclass(frozen=True)
class FilterSpec:
    """A filter configuration by registry name and parameter overrides."""

    name: str
    params: tuple = ()  # sorted (key, value) pairs, so the spec is hashable and picklable

    @classmethod
    def of(cls, name: str, **params) -> FilterSpec:
        return cls(name, tuple(sorted(params.items())))

    def build(self) -> SnowFilter:
        return filter_registry.create(self.name, **dict(self.params))


@dataclass(frozen=True)
class DatasetSpec:
    name: str
    params: tuple = ()

    @classmethod
    def of(cls, name: str, **params) -> DatasetSpec:
        return cls(name, tuple(sorted(params.items())))

    def build(self):
        return dataset_registry.create(self.name, **dict(self.params))

    @property
    def key(self) -> str:
        return self.name if not self.params else f"{self.name}-{_short_hash(dict(self.params), 6)}"


@dataclass(frozen=True)
class WorkUnit:
    filter: FilterSpec
    filter_key: str
    dataset: DatasetSpec
    dataset_key: str
    sequence: str
    scan_indices: tuple[int, ...]
    keep_arrays: tuple[int, ...] = ()   # scan indices whose masks/scores are stored
    warmup: int = 1
    scores: bool = True
    run_id: str = ""

    @property
    def unit_id(self) -> str:
        return f"{self.filter_key}__{self.dataset_key}__{_short_hash([self.sequence, self.scan_indices], 10)}"


@dataclass
class UnitResult:
    unit_id: str
    records: list[dict] = field(default_factory=list)
    range_bins: list[dict] = field(default_factory=list)
    arrays: dict[int, dict] = field(default_factory=dict)     # scan_index -> {mask_packed, n, score?}
    scene: dict[int, dict] = field(default_factory=dict)      # scan_index -> {xyz, label?, range}
    score_sample: dict | None = None                          # {score, label, scan_index, weight}
    error: str | None = None                                  # the unit failed as a whole


# ---- work ---------------------------------------------------------------------------------
def _range_bin_rows(mask: np.ndarray, label, rng_m: np.ndarray) -> list[dict]:
    rows = []
    for lo, hi, name in RANGE_BINS:
        sel = (rng_m >= lo) & (rng_m < hi)
        row = {"bin": name, "n_points": int(sel.sum()), "n_pred_snow": int(mask[sel].sum())}
        if label is not None:
            row.update(M.confusion_counts(mask[sel], label[sel]).as_dict())
        rows.append(row)
    return rows


def run_unit(unit: WorkUnit) -> UnitResult:
    """Run one work unit; never raises for a failing scan (it is recorded as an error)."""
    res = UnitResult(unit.unit_id)
    try:
        filt = unit.filter.build()
        filt.validate_params()
        ds = unit.dataset.build()
        filt.prepare()
        filt.reset()
    except Exception as exc:  # noqa: BLE001 - reported per unit
        res.error = f"{type(exc).__name__}: {exc}"
        return res
    device = getattr(filt, "device", "cpu") or "cpu"
    samples = []
    for pos, idx in enumerate(unit.scan_indices):
        rec = {c: None for c in RECORD_COLUMNS}
        rec.update(run_id=unit.run_id, filter_key=unit.filter_key, filter=unit.filter.name,
                   params_hash=filt.params_hash(), dataset_key=unit.dataset_key, dataset=unit.dataset.name,
                   scan_index=int(idx), sequence=unit.sequence, device=device)
        try:
            scan = ds.load(int(idx))
            rec["scan_id"] = scan.source_id
            rec["n_points"] = len(scan)
            want_score = unit.scores and filt.has_score
            one_call = want_score and filt.score_is_free
            call = filt.predict_with_score if one_call else filt.predict_snow
            if pos == 0:
                for _ in range(max(int(unit.warmup), 0)):
                    call(scan)
                # Warm-up must not leak state into the timed pass of a stateful filter.
                filt.reset()
            if one_call:
                (mask, score), ms = timed_call(call, scan, device=device)
            else:
                mask, ms = timed_call(call, scan, device=device)
                score = filt.score_snow(scan) if want_score else None
            rec["latency_ms"] = ms
            rec["n_pred_snow"] = int(mask.sum())
            label = scan.label
            if label is not None:
                rec.update(M.confusion_counts(mask, label).as_dict())
                rec["n_label_snow"] = int(np.count_nonzero(label == 1))
            rng_m = scan.range
            for row in _range_bin_rows(mask, label, rng_m):
                row.update(filter_key=unit.filter_key, dataset_key=unit.dataset_key, scan_index=int(idx))
                res.range_bins.append(row)
            if idx in unit.keep_arrays:
                entry = {"mask_packed": np.packbits(mask), "n": np.int64(len(mask))}
                if score is not None:
                    entry["score"] = score.astype(np.float32)
                res.arrays[int(idx)] = entry
                scene = {"xyz": np.asarray(scan.xyz), "range": rng_m}
                if label is not None:
                    scene["label"] = np.asarray(label)
                res.scene[int(idx)] = scene
            if score is not None and label is not None:
                scored = np.flatnonzero(label >= 0)
                take = scored
                if scored.size > SCORE_SAMPLE_PER_SCAN:
                    g = np.random.default_rng(zlib.crc32(f"{unit.filter_key}/{scan.source_id}".encode()))
                    take = np.sort(g.choice(scored, SCORE_SAMPLE_PER_SCAN, replace=False))
                samples.append({"score": score[take], "label": label[take],
                                "scan_index": np.full(take.size, idx, np.int32),
                                "weight": np.full(take.size, scored.size / max(take.size, 1), np.float32)})
            rec["status"] = "ok"
            rec["error"] = ""
        except Exception as exc:  # noqa: BLE001 - a failing scan is data, not a crash
            rec["status"] = "error"
            rec["error"] = f"{type(exc).__name__}: {exc}"
            log.warning("%s on %s[%s]: %s", unit.filter_key, unit.dataset_key, idx, rec["error"])
        res.records.append(rec)
    if samples:
        res.score_sample = {k: np.concatenate([s[k] for s in samples]) for k in samples[0]}
    return res


# ---- executors ----------------------------------------------------------------------------
class Executor:
    """Runs work units and yields their results as they finish (any order)."""

    kind = "abstract"
    jobs = 1

    def map_unordered(self, fn: Callable[[WorkUnit], UnitResult], units: list[WorkUnit]) -> Iterator[UnitResult]:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"kind": self.kind, "jobs": self.jobs}


class SerialExecutor(Executor):
    kind = "serial"

    def map_unordered(self, fn, units):
        for u in units:
            yield fn(u)


class ProcessExecutor(Executor):
    """A local process pool (spawned workers: safe with torch and OpenMP thread pools)."""

    kind = "process"

    def __init__(self, jobs: int = 2) -> None:
        self.jobs = max(1, int(jobs))

    def map_unordered(self, fn, units):
        ctx = multiprocessing.get_context("spawn")
        # Workers learn how many of them share the cores (learned filters' thread policy).
        with cf.ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx, initializer=_set_workers_env,
                                    initargs=(self.jobs,)) as pool:
            futures = [pool.submit(fn, u) for u in units]
            try:
                for fut in cf.as_completed(futures):
                    yield fut.result()
            except BaseException:
                for f in futures:
                    f.cancel()
                raise


def _set_workers_env(jobs: int) -> None:
    from snowbench.threads import WORKERS_ENV

    os.environ[WORKERS_ENV] = str(int(jobs))


def make_executor(jobs: int = 1) -> Executor:
    return SerialExecutor() if jobs <= 1 else ProcessExecutor(jobs)


# ---- coordination --------------------------------------------------------------------------
def _new_run_id(payload: Any) -> str:
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}-{_short_hash([payload, time.time_ns()], 6)}"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _write_part(run_dir: Path, res: UnitResult) -> None:
    """Persist one finished unit (arrays first, then the part record that marks it done)."""
    for idx, entry in res.arrays.items():
        rec = res.records[0] if res.records else {}
        atomic_save_npz(run_dir / "arrays" / rec.get("dataset_key", "_") / rec.get("filter_key", "_") / f"{idx}.npz", **entry)
    for idx, scene in res.scene.items():
        dkey = res.records[0]["dataset_key"]
        p = run_dir / "arrays" / dkey / f"{idx}.npz"
        if not p.exists():
            atomic_save_npz(p, **scene)
    if res.score_sample is not None:
        rec = res.records[0]
        atomic_save_npz(run_dir / "parts" / "scores" / f"{res.unit_id}.npz", **res.score_sample)
    part = {"unit_id": res.unit_id, "records": res.records, "range_bins": res.range_bins, "error": res.error}
    write_json(run_dir / "parts" / f"{res.unit_id}.json", part)


def _load_parts(run_dir: Path) -> dict[str, dict]:
    parts = {}
    d = run_dir / "parts"
    if d.exists():
        for p in sorted(d.glob("*.json")):
            try:
                parts[p.stem] = json.loads(p.read_text())
            except json.JSONDecodeError:
                continue  # cannot happen with atomic writes, but never trust a stray file
    return parts


def plan_units(filters: list[tuple[FilterSpec, str]], dsets: list[tuple[DatasetSpec, str, Any]], *,
               max_scans: int | None, keep_arrays: int, warmup: int, scores: bool, run_id: str) -> list[WorkUnit]:
    units = []
    for dspec, dkey, ds in dsets:
        n = len(ds) if max_scans is None else min(len(ds), int(max_scans))
        by_seq: dict[str, list[int]] = {}
        for i in range(n):
            by_seq.setdefault(str(ds.sequence_of(i)), []).append(i)
        keep = tuple(range(min(keep_arrays, n)))
        for fspec, fkey in filters:
            for seq, idxs in by_seq.items():
                units.append(WorkUnit(fspec, fkey, dspec, dkey, seq, tuple(idxs),
                                      tuple(i for i in keep if i in idxs), warmup, scores, run_id))
    return units


def run_benchmark(
    filters: Iterable[FilterSpec],
    datasets: Iterable[DatasetSpec],
    *,
    runs_dir: str | os.PathLike = DEFAULT_RUNS_DIR,
    run_dir: str | os.PathLike | None = None,
    executor: Executor | None = None,
    max_scans: int | None = None,
    keep_arrays: int = 1,
    warmup: int = 1,
    scores: bool = True,
    seed: int = 0,
    command: str | None = None,
    progress: Callable | None = None,
) -> Path:
    """Run every filter on every dataset; return the run directory.

    ``run_dir`` of an existing (interrupted) run resumes it: finished units are kept and
    skipped. The specs must match the stored manifest.
    """
    executor = executor or SerialExecutor()
    fspecs = list(filters)
    dspecs = list(datasets)
    if not fspecs:
        raise RunError("no filters to run")
    if not dspecs:
        raise RunError("no datasets to run")
    # Build every filter and dataset once here, so bad names/parameters fail before any work.
    fentries, fmeta = [], {}
    for fs in fspecs:
        f = fs.build()
        f.validate_params()
        fkey = f"{fs.name}-{f.params_hash()[:8]}"
        entry = filter_registry.entry(fs.name)
        fmeta[fkey] = {"name": fs.name, "class": f"{type(f).__module__}.{type(f).__qualname__}",
                       "params": f.get_params(), "overrides": dict(fs.params), "params_hash": f.params_hash(),
                       "card": f.card.to_dict(), "score_is_free": bool(f.has_score and f.score_is_free),
                       "origin": entry.origin, "distribution": entry.distribution}
        fentries.append((fs, fkey))
    dentries, dmeta = [], {}
    for ds_spec in dspecs:
        ds = ds_spec.build()
        dkey = ds_spec.key
        ids = ds.scan_ids()
        if len(ids) == 0:
            raise RunError(f"dataset {ds_spec.name!r} has no scans")
        dmeta[dkey] = {"name": ds_spec.name, "params": ds.get_params(), "protocol": ds.protocol(),
                       "card": ds.card.to_dict(), "n_scans": len(ids) if max_scans is None else min(len(ids), max_scans),
                       "scan_ids": ids[: max_scans] if max_scans else ids, "fingerprint": ds.fingerprint(),
                       "has_labels": ds.has_labels}
        dentries.append((ds_spec, dkey, ds))

    if run_dir is not None and (Path(run_dir) / "manifest.json").exists():
        run_dir = Path(run_dir)
        manifest = json.loads((run_dir / "manifest.json").read_text())
        if set(manifest.get("filters", {})) != set(fmeta) or set(manifest.get("datasets", {})) != set(dmeta):
            raise RunError(f"cannot resume {run_dir}: its filters/datasets differ from this invocation "
                           f"(stored {sorted(manifest.get('filters', {}))} on {sorted(manifest.get('datasets', {}))})")
        if manifest.get("status") == "complete":
            raise RunError(f"run {run_dir} is already complete; nothing to resume (start a new run instead)")
        run_id = manifest["run_id"]
        manifest.setdefault("resumed_at", []).append(_now())
    else:
        run_id = _new_run_id([sorted(fmeta), sorted(dmeta)])
        run_dir = Path(run_dir) if run_dir is not None else Path(runs_dir) / run_id
        if run_dir.exists() and any(run_dir.iterdir()):
            raise RunError(f"output directory {run_dir} exists and is not a snowbench run; choose another --out")
        manifest = {
            "run_id": run_id, "status": "incomplete", "started_at": _now(), "finished_at": None,
            "snowbench_version": package_versions().get("snowbench"),
            "command": command or " ".join(shlex.quote(a) for a in sys.argv),
            "git": git_info(), "versions": package_versions(), "machine": machine_info(),
            "threads": thread_info(executor.jobs), "executor": executor.describe(), "seed": seed,
            "timing": {"warmup_scans": warmup, "clock": "time.perf_counter", "cuda_sync": True,
                       "timed": "predict_snow only, one scan at a time; for filters whose score is free "
                                "(score_is_free) predict_with_score, mask and score together",
                       "timed_call": {k: ("predict_with_score" if scores and v["score_is_free"] else "predict_snow")
                                      for k, v in fmeta.items()}},
            "max_scans": max_scans, "keep_arrays": keep_arrays,
            "filters": fmeta, "datasets": dmeta,
        }
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run_dir / "manifest.json", manifest)

    units = plan_units(fentries, dentries, max_scans=max_scans, keep_arrays=keep_arrays,
                       warmup=warmup, scores=scores, run_id=run_id)
    done = _load_parts(run_dir)
    todo = [u for u in units if u.unit_id not in done]
    log.info("run %s: %d units (%d already done)", run_id, len(units), len(units) - len(todo))
    it = executor.map_unordered(run_unit, todo)
    if progress is not None:
        it = progress(it, total=len(todo), desc="snowbench run")
    for res in it:
        _write_part(run_dir, res)
        if res.error:
            log.warning("unit %s failed: %s", res.unit_id, res.error)
    _finalize(run_dir, manifest, units)
    return run_dir


def _finalize(run_dir: Path, manifest: dict, units: list[WorkUnit]) -> None:
    import pandas as pd

    parts = _load_parts(run_dir)
    records, bins, failed = [], [], {}
    for u in units:
        part = parts.get(u.unit_id)
        if part is None:
            continue
        if part.get("error"):
            failed[u.unit_id] = part["error"]
            for idx in u.scan_indices:
                rec = {c: None for c in RECORD_COLUMNS}
                rec.update(run_id=manifest["run_id"], filter_key=u.filter_key, filter=u.filter.name,
                           dataset_key=u.dataset_key, dataset=u.dataset.name, scan_index=idx,
                           sequence=u.sequence, status="error", error=part["error"])
                records.append(rec)
        records.extend(part["records"])
        bins.extend(part["range_bins"])
    rec_df = pd.DataFrame(records, columns=RECORD_COLUMNS).sort_values(["filter_key", "dataset_key", "scan_index"])
    atomic_write_text(run_dir / "records.csv", rec_df.to_csv(index=False))
    if bins:
        atomic_write_text(run_dir / "range_bins.csv", pd.DataFrame(bins).to_csv(index=False))
    # Score samples per (dataset, filter) for PR curves.
    groups: dict[tuple[str, str], list[Path]] = {}
    for u in units:
        p = run_dir / "parts" / "scores" / f"{u.unit_id}.npz"
        if p.exists():
            groups.setdefault((u.dataset_key, u.filter_key), []).append(p)
    for (dkey, fkey), paths in groups.items():
        chunks = []
        for p in paths:
            with np.load(p) as z:
                chunks.append({k: z[k] for k in z.files})
        atomic_save_npz(run_dir / "scores" / dkey / f"{fkey}.npz",
                        **{k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]})
    summary = summarize(rec_df) if len(rec_df) else pd.DataFrame()
    atomic_write_text(run_dir / "summary.csv", summary.to_csv(index=False))
    complete = all(u.unit_id in parts for u in units)
    manifest["status"] = "complete" if complete else "incomplete"
    manifest["finished_at"] = _now() if complete else None
    manifest["failed_units"] = failed
    # Thread settings again at the end: learned filters load torch (and set its threads) lazily.
    manifest["threads_at_end"] = thread_info(manifest.get("executor", {}).get("jobs"))
    manifest["n_errors"] = int((rec_df["status"] == "error").sum()) if len(rec_df) else 0
    write_json(run_dir / "manifest.json", manifest)
    if complete:
        # Every part is now in records.csv / range_bins.csv / scores/: the resume area is
        # redundant (and the largest folder of a run). Removed only after the manifest says so.
        shutil.rmtree(run_dir / "parts", ignore_errors=True)

