"""The runner: filters × datasets × scans as independent work units.

A work unit is one filter configuration on one sequence of one dataset (stateful filters such
as D-LIOR carry state across the frames of a sequence, so a sequence is never split). Units
are plain, picklable specs (names and parameters, never live objects): a worker rebuilds the
filter and the dataset from them, runs the scans in order and *returns* its results; only the
coordinating process writes files. Nothing assumes one process or shared memory, so a
distributed executor only has to implement :class:`~snowbench.executors.Executor`.

Timing protocol (see :mod:`snowbench.timing`): per unit, ``warmup`` untimed calls on the first
scan, then every scan's call is timed alone with ``perf_counter``: ``predict_with_score`` (mask
and score together) for filters that declare ``score_is_free`` when scores are wanted,
``predict_snow`` otherwise (the score then comes from an untimed ``score_snow`` pass). For
timings that you will publish use ``jobs=1`` (the default): parallel units share the cores.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import logging
import os
import shlex
import shutil
import sys
import time
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from snowbench import metrics as M
from snowbench.base import SnowFilter, check_outputs
from snowbench.cache import use_cache
from snowbench.errors import SnowbenchError
from snowbench.executors import (
    DEFAULT_TIMEOUT_S,
    Executor,
    ProcessExecutor,
    SerialExecutor,
    UnitResult,
    make_executor,
)
from snowbench.progress import ScanProgress, tracker_for
from snowbench.provenance import git_info, machine_info, package_versions, thread_info
from snowbench.registry import datasets as dataset_registry
from snowbench.registry import filters as filter_registry
from snowbench.results import (
    DEFAULT_RUNS_DIR,
    RANGE_BINS,
    RECORD_COLUMNS,
    RunLock,
    RunLockedError,
    atomic_save_npz,
    atomic_write_text,
    summarize,
    write_json,
)
from snowbench.seen import SeenData, filter_seen_records, in_sample_from_meta
from snowbench.timing import timed_call

__all__ = [
    "FilterSpec", "DatasetSpec", "WorkUnit", "UnitResult", "Executor", "SerialExecutor",
    "ProcessExecutor", "run_benchmark", "run_unit", "RunError", "RunLockedError", "RunInterrupted",
    "make_executor", "preflight", "read_invocation", "seed_filters", "DEFAULT_TIMEOUT_S",
]

log = logging.getLogger("snowbench.runner")

SCORE_SAMPLE_PER_SCAN = 20000  # points per scan kept (uniformly at random) for PR curves


class RunError(SnowbenchError, RuntimeError):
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
    cache: bool = True                  # False: every scan built from its sources (snowbench.cache.use_cache)

    @property
    def unit_id(self) -> str:
        return f"{self.filter_key}__{self.dataset_key}__{_short_hash([self.sequence, self.scan_indices], 10)}"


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


def _describe_exc(exc: BaseException) -> str:
    if isinstance(exc, SystemExit):
        return f"SystemExit: the filter called sys.exit({exc.code!r})"
    return f"{type(exc).__name__}: {exc}"


_MACHINE: dict | None = None


def _this_machine() -> dict:
    """``host``, ``machine_id`` and ``worker`` of this process, for each record (executors that
    know a better worker name, e.g. a Dask address, overwrite ``worker``)."""
    global _MACHINE
    if _MACHINE is None:
        m = machine_info()
        _MACHINE = {"host": m["node"], "machine_id": m["machine_id"]}
    return {**_MACHINE, "worker": f"pid {os.getpid()}"}


def run_unit(unit: WorkUnit, on_scan: Callable[[int], None] | None = None) -> UnitResult:
    """Run one work unit; never raises for a failing scan (it is recorded as an error).

    ``on_scan(scan_index)`` is called before each scan (supervising executors use it to know
    what a worker is doing). A filter that raises, or calls ``sys.exit``, fails its scan only;
    Ctrl-C still stops the run. What the filter prints to ``sys.stdout`` goes to stderr, so
    that stdout holds the tables alone.
    """
    with use_cache(unit.cache), contextlib.redirect_stdout(sys.stderr):
        return _run_unit(unit, on_scan)


def _run_unit(unit: WorkUnit, on_scan: Callable[[int], None] | None) -> UnitResult:
    res = UnitResult(unit.unit_id)
    try:
        filt = unit.filter.build()
        filt.validate_params()
        ds = unit.dataset.build()
        filt.prepare()
        filt.reset()
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - reported per unit
        res.error = _describe_exc(exc)
        return res
    device = getattr(filt, "device", "cpu") or "cpu"
    where = _this_machine()
    samples = []
    for pos, idx in enumerate(unit.scan_indices):
        rec = {c: None for c in RECORD_COLUMNS}
        rec.update(run_id=unit.run_id, filter_key=unit.filter_key, filter=unit.filter.name,
                   params_hash=filt.params_hash(), dataset_key=unit.dataset_key, dataset=unit.dataset.name,
                   scan_index=int(idx), sequence=unit.sequence, device=device, **where)
        try:
            if on_scan is not None:
                on_scan(int(idx))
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
            mask, score = check_outputs(filt.card.name, mask, score, len(scan))  # shape, dtype, finite scores
            rec["n_pred_snow"] = int(mask.sum())
            # The dataset's protocol says what is scored (every point, or range-image pixels).
            view = ds.scored_view(scan, mask, score)
            label = view.label
            if label is not None:
                rec.update(M.confusion_counts(view.pred, label).as_dict())
                rec["n_label_snow"] = int(np.count_nonzero(label == 1))
            for row in _range_bin_rows(view.pred, label, view.range_m):
                row.update(filter_key=unit.filter_key, dataset_key=unit.dataset_key, scan_index=int(idx))
                res.range_bins.append(row)
            if idx in unit.keep_arrays:
                entry = {"mask_packed": np.packbits(mask), "n": np.int64(len(mask))}
                if score is not None:
                    entry["score"] = score.astype(np.float32)
                res.arrays[int(idx)] = entry
                scene = {"xyz": np.asarray(scan.xyz), "range": scan.range}
                if scan.label is not None:
                    scene["label"] = np.asarray(scan.label)
                res.scene[int(idx)] = scene
            if view.score is not None and label is not None:
                scored = np.flatnonzero(label >= 0)
                take = scored
                if scored.size > SCORE_SAMPLE_PER_SCAN:
                    g = np.random.default_rng(zlib.crc32(f"{unit.filter_key}/{scan.source_id}".encode()))
                    take = np.sort(g.choice(scored, SCORE_SAMPLE_PER_SCAN, replace=False))
                samples.append({"score": view.score[take], "label": label[take],
                                "scan_index": np.full(take.size, idx, np.int32),
                                "weight": np.full(take.size, scored.size / max(take.size, 1), np.float32)})
            rec["status"] = "ok"
            rec["error"] = ""
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - a failing scan is data, not a crash
            rec["status"] = "error"
            rec["error"] = _describe_exc(exc)
            log.warning("%s on %s[%s]: %s", unit.filter_key, unit.dataset_key, idx, rec["error"])
        res.records.append(rec)
    if samples:
        res.score_sample = {k: np.concatenate([s[k] for s in samples]) for k in samples[0]}
    return res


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
               max_scans: int | None, keep_arrays: int, warmup: int, scores: bool, run_id: str,
               cache: bool = True) -> list[WorkUnit]:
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
                                      tuple(i for i in keep if i in idxs), warmup, scores, run_id, cache))
    return units


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C during a run; ``run_dir`` holds the finished units (resume from it)."""

    def __init__(self, run_dir: Path, n_done: int, n_units: int) -> None:
        super().__init__(f"interrupted: {n_done} of {n_units} work units are kept in {run_dir}")
        self.run_dir, self.n_done, self.n_units = run_dir, n_done, n_units


# What a run's results depend on; stored in the manifest so `--resume RUN_DIR` needs nothing else.
INVOCATION_KEYS = ("max_scans", "keep_arrays", "warmup", "scores", "seed")


def _check_count(name: str, value, lo: int, *, none_ok: bool = False) -> None:
    if value is None and none_ok:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise RunError(f"{name} must be an integer >= {lo}, got {value!r}")


def _data_stamp(ds, n: int) -> str:
    """(name, size, mtime) of the files behind the first ``n`` scans: catches a file rewritten
    with the same size, which the size-based fingerprint cannot."""
    if not hasattr(ds, "paths") or not any(ds.paths(i) for i in range(n)):  # no files (generated in code)
        return ds.fingerprint()
    h = hashlib.sha256()
    for i in range(n):
        for p in ds.paths(i):
            if p is None:
                continue
            try:
                st = os.stat(p)
                h.update(f"{p}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
            except OSError:
                h.update(f"{p}\t-1\n".encode())
    return h.hexdigest()[:16]


def preflight(fspecs: list[FilterSpec], dspecs: list[DatasetSpec], *, max_scans: int | None,
              prepare: bool = True, executor: Executor | None = None) -> tuple[list, dict, list, dict]:
    """Everything that can doom a run, checked before any work or file: build and validate
    every filter, refuse duplicate configurations, build every dataset and check its files
    cheaply (``Dataset.preflight``: sizes, label counts, headers), then ``prepare()`` every
    filter here in the coordinator (checkpoints load and are checked, devices must exist).

    Returns ``(filter_entries, filter_meta, dataset_entries, dataset_meta)``.
    """
    if not fspecs:
        raise RunError("no filters to run")
    if not dspecs:
        raise RunError("no datasets to run")
    fentries, fmeta, built = [], {}, []
    for fs in fspecs:
        f = fs.build()
        f.validate_params()
        try:
            type(f).check_available()
        except ImportError as exc:
            raise RunError(f"filter {fs.name!r} is unavailable: {exc}") from None
        fkey = f"{fs.name}-{f.params_hash()[:8]}"
        if fkey in fmeta:
            raise RunError(f"filter {fs.name!r} is given twice with the same parameters ({fkey}); name it once")
        entry = filter_registry.entry(fs.name)
        fmeta[fkey] = {"name": fs.name, "class": f"{type(f).__module__}.{type(f).__qualname__}",
                       "params": f.get_params(), "overrides": dict(fs.params), "params_hash": f.params_hash(),
                       "card": f.card.to_dict(), "score_is_free": bool(f.has_score and f.score_is_free),
                       "origin": entry.origin, "distribution": entry.distribution}
        fentries.append((fs, fkey))
        built.append((fkey, f))
    if executor is not None:  # workers start (and import the filters) while the rest is checked
        executor.start(run_unit, preload=sorted({type(f).__module__ for _, f in built}))
    dentries, dmeta = [], {}
    for ds_spec in dspecs:
        ds = ds_spec.build()
        dkey = ds_spec.key
        if dkey in dmeta:
            raise RunError(f"dataset {ds_spec.name!r} is given twice with the same parameters; name it once")
        ids = ds.scan_ids()
        if len(ids) == 0:
            raise RunError(f"dataset {ds_spec.name!r} has no scans")
        n = len(ids) if max_scans is None else min(len(ids), int(max_scans))
        ds.preflight(range(n))
        dmeta[dkey] = {"name": ds_spec.name, "params": ds.get_params(), "protocol": ds.protocol(),
                       "card": ds.card.to_dict(), "n_scans": n, "scan_ids": list(ids[:n]),
                       "fingerprint": ds.fingerprint(), "data_stamp": _data_stamp(ds, n),
                       "has_labels": ds.has_labels}
        dentries.append((ds_spec, dkey, ds))
    if prepare:
        for fkey, f in built:
            try:
                f.prepare()
            except (Exception, SystemExit) as exc:  # noqa: BLE001 - one line naming the filter
                msg = _describe_exc(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise RunError(f"filter {f.card.name!r} ({fkey}) cannot be prepared: {msg}") from exc
    for fkey, f in built:  # after prepare(): learned filters know their checkpoint's training data
        fmeta[fkey]["seen_data"], note = filter_seen_records(f)
        if note:
            fmeta[fkey]["seen_data_note"] = note
    return fentries, fmeta, dentries, dmeta


def read_invocation(run_dir: str | os.PathLike) -> dict:
    """The stored invocation of a run: ``{"filters": [FilterSpec], "datasets": [DatasetSpec],
    "max_scans", "keep_arrays", "warmup", "scores", "seed"}`` — what ``--resume RUN_DIR`` reruns."""
    manifest = _read_manifest(Path(run_dir))
    inv = manifest.get("invocation")
    if not inv:
        raise RunError(f"{run_dir} was written by an older snowbench that did not store its invocation; "
                       "resume it by repeating its original flags with --resume")
    out = {k: inv.get(k) for k in INVOCATION_KEYS}
    out["filters"] = [FilterSpec.of(f["name"], **f["params"]) for f in inv["filters"]]
    out["datasets"] = [DatasetSpec.of(d["name"], **d["params"]) for d in inv["datasets"]]
    return out


def _read_manifest(run_dir: Path) -> dict:
    p = run_dir / "manifest.json"
    if run_dir.exists() and not run_dir.is_dir():
        raise RunError(f"{run_dir} is a file, not a run directory; --resume takes the directory of an earlier run")
    if not run_dir.is_dir():
        raise RunError(f"{run_dir} does not exist; --resume takes the directory of an earlier run")
    if not p.is_file():
        raise RunError(f"{run_dir} is not a snowbench run (it has no manifest.json)")
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunError(f"{p} is unreadable ({exc}); this run cannot be resumed") from None


def _check_resume(run_dir: Path, manifest: dict, invocation: dict, fmeta: dict, dmeta: dict) -> None:
    stored = manifest.get("invocation") or {}
    diffs = []
    if sorted(manifest.get("filters", {})) != sorted(fmeta):
        diffs.append(f"filters (stored {', '.join(sorted(manifest.get('filters', {})))}; given {', '.join(sorted(fmeta))})")
    if sorted(manifest.get("datasets", {})) != sorted(dmeta):
        diffs.append(f"datasets (stored {', '.join(sorted(manifest.get('datasets', {})))}; given {', '.join(sorted(dmeta))})")
    for k in INVOCATION_KEYS:
        if k in stored and stored[k] != invocation[k]:
            diffs.append(f"{k} (stored {stored[k]!r}, given {invocation[k]!r})")
    if diffs:
        raise RunError(f"cannot resume {run_dir}: this invocation differs from the stored run in "
                       f"{'; '.join(diffs)}. Run `snowbench run --resume {run_dir}` with no other flags "
                       "to continue it as stored")
    for dkey, meta in dmeta.items():
        old = manifest["datasets"][dkey]
        for field_ in ("fingerprint", "data_stamp", "scan_ids"):
            if field_ in old and old[field_] != meta[field_]:
                raise RunError(f"cannot resume {run_dir}: the data of dataset {meta['name']!r} changed since the "
                               f"run started ({field_} differs); start a new run")


def run_benchmark(
    filters: Iterable[FilterSpec],
    datasets: Iterable[DatasetSpec],
    *,
    runs_dir: str | os.PathLike = DEFAULT_RUNS_DIR,
    run_dir: str | os.PathLike | None = None,
    resume: bool = False,
    executor: Executor | None = None,
    max_scans: int | None = None,
    keep_arrays: int = 1,
    warmup: int = 1,
    scores: bool = True,
    seed: int | None = None,
    command: str | None = None,
    progress: ScanProgress | Callable | None = None,
    seen_data: dict | None = None,
    cache: bool = True,
) -> Path:
    """Run every filter on every dataset; return the run directory.

    A new run goes to ``run_dir`` (which must not hold a run already) or to
    ``runs_dir/<run-id>``. ``resume=True`` continues the interrupted run in ``run_dir``: the
    invocation must match the stored one (see :func:`read_invocation`) and the data must be
    unchanged; finished units are kept and skipped. One process at a time writes a run
    directory (:class:`~snowbench.results.RunLock`); a second gets :class:`RunLockedError`.

    Everything that can doom the run is checked first (:func:`preflight`); a failing scan or
    unit is recorded and the run goes on. The manifest's ``status`` is ``complete`` (every scan
    ok), ``complete_with_errors`` or ``incomplete``. Ctrl-C raises :class:`RunInterrupted`.

    ``seen_data`` maps filter specs (or filter keys) to :class:`~snowbench.seen.SeenData`
    records added to those the filters declare, e.g. the scans a sweep tuned a configuration
    on; they count in the manifest's in-sample table and are stored in the invocation.

    ``progress``: a :class:`~snowbench.progress.ScanProgress` (per-scan progress, e.g.
    :class:`~snowbench.progress.RunProgress`), a wrapper ``f(iterable, total=, desc=)`` of the
    finished units, or None.

    ``seed``: every filter whose class takes a ``seed`` parameter and whose spec sets none is
    built with this seed (:func:`seed_filters`); ``None`` leaves the filters' own default seeds
    (the manifest then records 0). ``cache=False`` builds every scan from its sources, in this
    process and in every unit (:func:`snowbench.cache.use_cache`).
    """
    executor = executor or SerialExecutor()
    _check_count("max_scans", max_scans, 1, none_ok=True)
    _check_count("keep_arrays", keep_arrays, 0)
    _check_count("warmup", warmup, 0)
    _check_count("seed", seed, 0, none_ok=True)
    fspecs = seed_filters(filters, seed)
    dspecs = list(datasets)
    try:
        with use_cache(cache):
            return _run(fspecs, dspecs, runs_dir=runs_dir, run_dir=run_dir, resume=resume, executor=executor,
                        max_scans=max_scans, keep_arrays=keep_arrays, warmup=warmup, scores=scores,
                        seed=0 if seed is None else seed, command=command, progress=progress, seen_data=seen_data,
                        cache=cache)
    finally:
        executor.shutdown()


def seed_filters(filters: Iterable[FilterSpec], seed: int | None) -> list[FilterSpec]:
    """``filters`` with ``seed`` added to the parameters of each one whose class takes a
    ``seed`` and whose spec sets none (all unchanged for ``seed=None``)."""
    out = []
    for fs in filters:
        params = dict(fs.params)
        if seed is not None and "seed" not in params:
            try:
                takes_seed = "seed" in filter_registry.get(fs.name)._param_names()
            except Exception:  # noqa: BLE001 - an unknown or broken filter: preflight names it
                takes_seed = False
            if takes_seed:
                fs = FilterSpec.of(fs.name, **params, seed=seed)
        out.append(fs)
    return out


def _run(fspecs, dspecs, *, runs_dir, run_dir, resume, executor, max_scans, keep_arrays, warmup, scores, seed,
         command, progress, seen_data=None, cache=True) -> Path:
    fentries, fmeta, dentries, dmeta = preflight(fspecs, dspecs, max_scans=max_scans, executor=executor)
    executor.check_specs(fspecs, dspecs)  # e.g. a relative data root that remote workers cannot read
    invocation = {"filters": [{"name": fs.name, "params": dict(fs.params)} for fs in fspecs],
                  "datasets": [{"name": d.name, "params": dict(d.params)} for d in dspecs],
                  "max_scans": max_scans, "keep_arrays": keep_arrays, "warmup": warmup,
                  "scores": bool(scores), "seed": seed}
    if seen_data:
        extra = _extra_seen(seen_data, fentries)
        for fkey, recs in extra.items():  # counted in the in-sample table like the filter's own
            fmeta[fkey]["seen_data"] = list(fmeta[fkey].get("seen_data") or []) + [r.to_dict() for r in recs]
        invocation["seen_data"] = {k: [r.to_dict() for r in v] for k, v in extra.items()}
    if resume:
        if run_dir is None:
            raise RunError("resume needs the run directory")
        run_dir = Path(run_dir)
        _read_manifest(run_dir)  # a clear error for a path that is not a run
    else:
        run_id = _new_run_id([sorted(fmeta), sorted(dmeta)])
        run_dir = Path(run_dir) if run_dir is not None else Path(runs_dir) / run_id
        if not (run_dir / "manifest.json").exists():
            _refuse_existing(run_dir)  # a folder that is not a run: refused without touching it
    # An existing run that another process is writing is reported as such (with its pid).
    lock = RunLock(run_dir).acquire()
    try:
        if resume:
            manifest = _read_manifest(run_dir)
            if manifest.get("status") in ("complete", "complete_with_errors"):
                raise RunError(f"run {run_dir} is already {manifest['status']}; nothing to resume (start a new run instead)")
            _check_resume(run_dir, manifest, invocation, fmeta, dmeta)
            run_id = manifest["run_id"]
            manifest.setdefault("resumed_at", []).append(
                {"at": _now(), "executor": executor.describe(), "command": command or _argv_command()})
        else:
            _refuse_existing(run_dir)  # again, now that we hold the lock
            manifest = {
                "run_id": run_id, "status": "incomplete", "started_at": _now(), "finished_at": None,
                "snowbench_version": package_versions().get("snowbench"),
                "command": command or _argv_command(), "invocation": invocation,
                "git": git_info(), "versions": package_versions(), "machine": machine_info(),
                "threads": thread_info(executor.jobs), "executor": executor.describe(), "seed": seed,
                "timing": {"warmup_scans": warmup, "clock": "time.perf_counter", "cuda_sync": True,
                           "timed": "predict_snow only, one scan at a time; for filters whose score is free "
                                    "(score_is_free) predict_with_score, mask and score together",
                           "timed_call": {k: ("predict_with_score" if scores and v["score_is_free"] else "predict_snow")
                                          for k, v in fmeta.items()}},
                "max_scans": max_scans, "keep_arrays": keep_arrays,
                "filters": fmeta, "datasets": dmeta,
                # Which filters saw the evaluated scans (trained, tuned, calibrated): snowbench.seen.
                "in_sample": in_sample_from_meta(fmeta, dmeta),
            }
        write_json(run_dir / "manifest.json", manifest)

        units = plan_units(fentries, dentries, max_scans=max_scans, keep_arrays=keep_arrays,
                           warmup=warmup, scores=scores, run_id=run_id, cache=cache)
        done = _load_parts(run_dir)
        todo = [u for u in units if u.unit_id not in done]
        log.info("run %s: %d units (%d already done)", run_id, len(units), len(units) - len(todo))
        n_done = len(units) - len(todo)
        try:
            # Per-scan progress when the caller gave a ScanProgress (snowbench.progress), else per unit.
            tracker = tracker_for(progress, todo)
            for res in tracker.wrap(executor.map_unordered(run_unit, todo, on_scan=tracker.on_scan)):
                _write_part(run_dir, res)
                n_done += 1
                if res.error:
                    log.warning("unit %s failed: %s", res.unit_id, res.error)
        except KeyboardInterrupt:
            raise RunInterrupted(run_dir, n_done, len(units)) from None
        _finalize(run_dir, manifest, units)
    finally:
        lock.release()
    return run_dir


def _extra_seen(seen_data: dict, fentries: list) -> dict[str, list[SeenData]]:
    by_spec = {fs: fkey for fs, fkey in fentries}
    keys = set(by_spec.values())
    out: dict[str, list[SeenData]] = {}
    for k, recs in seen_data.items():
        fkey = by_spec.get(k) if isinstance(k, FilterSpec) else k
        if fkey not in keys:
            raise RunError(f"seen_data names a filter that is not in this run: {k}")
        out.setdefault(fkey, []).extend(r if isinstance(r, SeenData) else SeenData.from_dict(r) for r in recs)
    return out


def _argv_command() -> str:
    return " ".join(shlex.quote(a) for a in sys.argv)


def _refuse_existing(run_dir: Path) -> None:
    if (run_dir / "manifest.json").exists():
        raise RunError(f"{run_dir} already holds a run; continue it with `snowbench run --resume {run_dir}`, "
                       "or choose another --out")
    if run_dir.exists() and (not run_dir.is_dir() or any(p.name != ".lock" for p in run_dir.iterdir())):
        raise RunError(f"output directory {run_dir} exists and is not a snowbench run; choose another --out")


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
            scan_ids = manifest["datasets"].get(u.dataset_key, {}).get("scan_ids", [])
            for idx in u.scan_indices:
                rec = {c: None for c in RECORD_COLUMNS}
                rec.update(run_id=manifest["run_id"], filter_key=u.filter_key, filter=u.filter.name,
                           params_hash=manifest["filters"].get(u.filter_key, {}).get("params_hash"),
                           dataset_key=u.dataset_key, dataset=u.dataset.name, scan_index=idx,
                           scan_id=scan_ids[idx] if idx < len(scan_ids) else None,
                           sequence=u.sequence, status="error", error=f"unit failed: {part['error']}")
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
    summary = summarize(rec_df, in_sample=manifest.get("in_sample", {})) if len(rec_df) else pd.DataFrame()
    atomic_write_text(run_dir / "summary.csv", summary.to_csv(index=False))
    complete = all(u.unit_id in parts for u in units)
    n_errors = int((rec_df["status"] == "error").sum()) if len(rec_df) else 0
    if not complete:
        manifest["status"] = "incomplete"
    else:
        manifest["status"] = "complete_with_errors" if n_errors else "complete"
    manifest["finished_at"] = _now() if complete else None
    manifest["failed_units"] = failed
    # Thread settings again at the end: learned filters load torch (and set its threads) lazily.
    manifest["threads_at_end"] = thread_info(manifest.get("executor", {}).get("jobs"))
    manifest["n_errors"] = n_errors
    manifest["n_scan_results"] = int(len(rec_df))
    write_json(run_dir / "manifest.json", manifest)
    if complete:
        # Every part is now in records.csv / range_bins.csv / scores/: the resume area is
        # redundant (and the largest folder of a run). Removed only after the manifest says so.
        shutil.rmtree(run_dir / "parts", ignore_errors=True)

