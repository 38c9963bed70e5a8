"""The runner: filters × datasets × scans as independent work units.

A work unit is one filter configuration on one sequence of one dataset (stateful filters such
as D-LIOR carry state across the frames of a sequence, so a sequence is never split). Units
are plain, picklable specs (names and parameters, never live objects): a worker rebuilds the
filter and the dataset from them, runs the scans in order and *returns* its results; only the
coordinating process writes files. Nothing assumes one process or shared memory, so a
distributed executor only has to implement :class:`~snowbench.executors.Executor`.

The run path is plan -> execute -> evaluate -> store: :mod:`snowbench.plan` (specs, pre-flight,
units), :mod:`snowbench.executors` (where units run), :mod:`snowbench.evaluate` (the per-scan
measures) and :mod:`snowbench.store` (the run directory). This module ties them together
(:func:`run_benchmark`) and holds the unit function every executor runs (:func:`run_unit`).

Timing protocol (see :mod:`snowbench.timing`): per unit, ``warmup`` untimed calls on the first
scan, then the unit's scans are loaded into memory as far as the scan memory budget allows
(:func:`_load_ahead`), then every scan's call is timed alone with ``perf_counter``: ``predict_with_score`` (mask
and score together) for filters that declare ``score_is_free`` when scores are wanted,
``predict_snow`` otherwise (the score then comes from an untimed ``score_snow`` pass), decided
once by pre-flight (:func:`snowbench.plan.timed_call_of`) and carried by each unit. For
timings that you will publish use ``jobs=1`` (the default): parallel units share the cores.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import sys
from collections.abc import Callable, Generator, Iterable, Iterator
from pathlib import Path

from snowbench.base import check_outputs
from snowbench.cache import cache_enabled, forget_scans, remember_room, remember_scans, scan_memory_bytes, scan_nbytes, use_cache
from snowbench.evaluate import SCORE_SAMPLE_TOTAL, ScanOutcome, finish_unit, measure_scan
from snowbench.executors import (
    DEFAULT_TIMEOUT_S,
    Executor,
    ExecutorLostError,
    ProcessExecutor,
    SerialExecutor,
    UnitResult,
    make_executor,
)
from snowbench.plan import (
    INVOCATION_KEYS,
    DatasetSpec,
    FilterSpec,
    RunError,
    WorkUnit,
    _describe_exc,
    check_settings,
    extra_seen,
    invocation_of,
    plan_units,
    preflight,
    seed_filters,
)
from snowbench.progress import ScanProgress, tracker_for
from snowbench.provenance import machine_info
from snowbench.results import DEFAULT_RUNS_DIR, RECORD_COLUMNS, RunLockedError
from snowbench.store import RunStore, new_manifest, new_run_id, read_invocation, read_manifest
from snowbench.timing import before_timed_calls, timed_call, warmup_done

__all__ = [
    "FilterSpec", "DatasetSpec", "WorkUnit", "UnitResult", "Executor", "SerialExecutor",
    "ProcessExecutor", "run_benchmark", "run_unit", "RunError", "RunLockedError", "RunInterrupted",
    "make_executor", "preflight", "read_invocation", "seed_filters", "DEFAULT_TIMEOUT_S",
    "plan_units", "INVOCATION_KEYS", "SCORE_SAMPLE_TOTAL",
]

log = logging.getLogger("snowbench.runner")

_MACHINE: dict | None = None


def _this_machine() -> dict:
    """``host``, ``machine_id`` and ``worker`` of this process, for each record (executors that
    know a better worker name, e.g. a Dask address, overwrite ``worker``)."""
    global _MACHINE
    if _MACHINE is None:
        m = machine_info()
        _MACHINE = {"host": m["node"], "machine_id": m["machine_id"]}
    return {**_MACHINE, "worker": f"pid {os.getpid()}"}


# ---- the unit function: execute, then evaluate ---------------------------------------------
def run_unit(unit: WorkUnit, on_scan: Callable[[int], None] | None = None) -> UnitResult:
    """Run one work unit; never raises for a failing scan (it is recorded as an error).

    ``on_scan(scan_index)`` is called before each scan (supervising executors use it to know
    what a worker is doing). A filter that raises, or calls ``sys.exit``, fails its scan only;
    Ctrl-C still stops the run. What the filter prints to ``sys.stdout`` goes to stderr, so
    that stdout holds the tables alone. Each scan's outcome goes through the measures of
    :mod:`snowbench.evaluate`.
    """
    with use_cache(unit.cache), remember_scans(unit.run_id), contextlib.redirect_stdout(sys.stderr):
        return _run_unit(unit, on_scan)


def _setup(unit: WorkUnit):
    filt = unit.filter.build()
    filt.validate_params()
    ds = unit.dataset.build()
    filt.prepare()
    filt.reset()
    return filt, ds


def _run_unit(unit: WorkUnit, on_scan: Callable[[int], None] | None) -> UnitResult:
    res = UnitResult(unit.unit_id)
    try:
        filt, ds = _setup(unit)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - reported per unit
        res.error = _describe_exc(exc)
        return res
    base = {"run_id": unit.run_id, "filter_key": unit.filter_key, "filter": unit.filter.name,
            "params_hash": filt.params_hash(), "dataset_key": unit.dataset_key, "dataset": unit.dataset.name,
            "sequence": unit.sequence, "device": getattr(filt, "device", "cpu") or "cpu", **_this_machine()}
    state: dict = {}
    for pos, idx in enumerate(unit.scan_indices):
        rec = dict.fromkeys(RECORD_COLUMNS)
        rec.update(base, scan_index=int(idx))
        try:
            if on_scan is not None:
                on_scan(int(idx))
            _run_scan(unit, filt, ds, int(idx), pos == 0, rec, res, state)
            rec["status"], rec["error"] = "ok", ""
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - a failing scan is data, not a crash
            rec["status"], rec["error"] = "error", _describe_exc(exc)
            log.warning("%s on %s[%s]: %s", unit.filter_key, unit.dataset_key, idx, rec["error"])
        res.records.append(rec)
    finish_unit(res, state)
    return res


def _run_scan(unit: WorkUnit, filt, ds, idx: int, first: bool, rec: dict, res: UnitResult, state: dict) -> None:
    """Load scan ``idx``, time the call pre-flight chose (``unit.timed_call``), then measure."""
    scan = ds.load(idx)
    rec["scan_id"] = scan.source_id
    rec["n_points"] = len(scan)
    one_call = unit.timed_call == "predict_with_score"
    want_score = unit.scores and filt.has_score
    call = filt.predict_with_score if one_call else filt.predict_snow
    device = rec["device"]
    if first:
        for _ in range(max(int(unit.warmup), 0)):
            call(scan)
        # Warm-up must not leak state into the timed pass of a stateful filter.
        filt.reset()
        warmup_done()
    if not state.get("timed_calls_began"):  # once a unit, also when its first scan failed to load
        state["timed_calls_began"] = True
        _load_ahead(unit, ds, scan_nbytes(scan))
        before_timed_calls(unit.unit_id)
    if one_call:
        (mask, score), ms = timed_call(call, scan, device=device)
    else:
        mask, ms = timed_call(call, scan, device=device)
        score = filt.score_snow(scan) if want_score else None
    rec["latency_ms"] = ms
    mask, score = check_outputs(filt.card.name, mask, score, len(scan))  # shape, dtype, finite scores
    # The dataset's protocol says what is scored (every point, or range-image pixels).
    view = ds.scored_view(scan, mask, score)
    measure_scan(ScanOutcome(unit, idx, scan, mask, score, view, rec), res, state)


def _load_ahead(unit: WorkUnit, ds, nbytes: int) -> None:
    """Before a unit's first timed call, load its scans first to last into this process's memory
    (:func:`snowbench.cache.remember_scans`) while the budget has room for one more of
    ``nbytes``: the timed loop then finds them there (a scan's cache miss or disk hit no longer
    falls between two timed calls), and in the first unit a process executor's coordinator
    decodes scans from the last one meanwhile (:func:`_cache_fill_steps`). Nothing happens with
    the cache off. A scan that fails to load here is left to the loop, which records the error."""
    if not cache_enabled():
        return
    for idx in unit.scan_indices:
        if remember_room() < max(nbytes, 1):
            return
        try:
            ds.load(int(idx))
        except Exception:  # noqa: BLE001 - the loop loads it again and records why it fails
            continue


# ---- coordination --------------------------------------------------------------------------
class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C during a run, or (``lost`` set) the executor's machinery failed
    (:class:`~snowbench.executors.ExecutorLostError`: a Dask scheduler gone, no worker left);
    ``run_dir`` holds the finished units (resume from it), units in flight are not recorded."""

    def __init__(self, run_dir: Path, n_done: int, n_units: int, lost: str | None = None) -> None:
        super().__init__(f"interrupted: {n_done} of {n_units} work units are kept in {run_dir}"
                         + (f" ({lost})" if lost else ""))
        self.run_dir, self.n_done, self.n_units, self.lost = run_dir, n_done, n_units, lost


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
    retry_failed: bool = False,
) -> Path:
    """Run every filter on every dataset; return the run directory.

    A new run goes to ``run_dir`` (which must not hold a run already) or to
    ``runs_dir/<run-id>``. ``resume=True`` continues the interrupted run in ``run_dir``: the
    invocation must match the stored one (see :func:`snowbench.store.read_invocation`) and the data must be
    unchanged; finished units are kept and skipped. One process at a time writes a run
    directory (:class:`~snowbench.results.RunLock`); a second gets :class:`RunLockedError`.

    Everything that can doom the run is checked first (:func:`snowbench.plan.preflight`); a failing scan or
    unit is recorded and the run goes on. The manifest's ``status`` is ``complete`` (every scan
    ok), ``complete_with_errors`` or ``incomplete``. Ctrl-C, and SIGTERM while this runs in the
    main thread, raise :class:`RunInterrupted`, and so does an executor whose cluster fails
    (:class:`~snowbench.executors.ExecutorLostError`, kept as ``__cause__``; ``lost`` says why):
    finished units stay stored, units in flight are not. ``retry_failed=True`` (with ``resume``) also
    reruns the units stored with a failed scan, a ``complete_with_errors`` run's included
    (:meth:`snowbench.store.RunStore.resume`). A new run whose executor raises before any unit
    started a scan or was stored (a refusal of its workers, say) leaves no run directory behind.

    ``seen_data`` maps filter specs (or filter keys) to :class:`~snowbench.seen.SeenData`
    records added to those the filters declare, e.g. the scans a sweep tuned a configuration
    on; they count in the manifest's in-sample table and are stored in the invocation.

    ``progress``: a :class:`~snowbench.progress.ScanProgress` (per-scan progress, e.g.
    :class:`~snowbench.progress.RunProgress`), a wrapper ``f(iterable, total=, desc=)`` of the
    finished units, or None.

    ``seed``: every filter whose class takes a ``seed`` parameter and whose spec sets none is
    built with this seed (:func:`seed_filters`); ``None`` leaves the filters' own default seeds
    (the manifest then records 0). ``cache=False`` builds every scan from its sources, in this
    process and in every unit (:func:`snowbench.cache.use_cache`); with the cache on, each process
    keeps the run's decoded scans in memory for its later units (:func:`snowbench.cache.remember_scans`).
    """
    executor = executor or SerialExecutor()
    check_settings(max_scans=max_scans, keep_arrays=keep_arrays, warmup=warmup, seed=seed)
    scan_memory_bytes()  # a bad SNOWBENCH_SCAN_MEMORY is a ConfigError now, not an error per scan
    fspecs = seed_filters(filters, seed)
    dspecs = list(datasets)
    settings = dict(max_scans=max_scans, keep_arrays=keep_arrays, warmup=warmup, scores=bool(scores),
                    seed=0 if seed is None else seed)
    try:
        with use_cache(cache), _sigterm_as_interrupt():
            return _run(fspecs, dspecs, settings, runs_dir=runs_dir, run_dir=run_dir, resume=resume,
                        executor=executor, command=command, progress=progress, seen_data=seen_data, cache=cache,
                        retry_failed=retry_failed)
    finally:
        executor.shutdown()
        forget_scans()  # the scans the run's units kept in this process (serial executor)


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises KeyboardInterrupt in the main thread while a run is on, so that it ends
    as Ctrl-C does (finished units kept, :class:`RunInterrupted`); elsewhere nothing changes."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGTERM"):
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:  # a handler installed outside Python reads as None: the default is put back then
        signal.signal(signal.SIGTERM, old if old is not None else signal.SIG_DFL)


def _add_seen(plan, invocation: dict, seen_data: dict | None) -> None:
    """Records of ``seen_data`` counted in the in-sample table like the filters' own."""
    if not seen_data:
        return
    extra = extra_seen(seen_data, plan.filters)
    for fkey, recs in extra.items():
        meta = plan.filter_meta[fkey]
        meta["seen_data"] = list(meta.get("seen_data") or []) + [r.to_dict() for r in recs]
    invocation["seen_data"] = {k: [r.to_dict() for r in v] for k, v in extra.items()}


def _run_dir_for(plan, *, runs_dir, run_dir, resume: bool) -> tuple[Path, str | None]:
    """The run directory (and the new run's id), checked before its lock is taken."""
    if resume:
        if run_dir is None:
            raise RunError("resume needs the run directory")
        read_manifest(Path(run_dir))  # a clear error for a path that is not a run
        return Path(run_dir), None
    run_id = new_run_id([sorted(plan.filter_meta), sorted(plan.dataset_meta)])
    path = Path(run_dir) if run_dir is not None else Path(runs_dir) / run_id
    RunStore(path).check_new()  # a folder that is not a run: refused without touching it
    return path, run_id


def _run(fspecs, dspecs, settings: dict, *, runs_dir, run_dir, resume, executor, command, progress,
         seen_data=None, cache=True, retry_failed=False) -> Path:
    plan = preflight(fspecs, dspecs, max_scans=settings["max_scans"], executor=executor,
                     scores=settings["scores"], unit_fn=run_unit)
    invocation = invocation_of(fspecs, dspecs, **settings)
    _add_seen(plan, invocation, seen_data)
    path, run_id = _run_dir_for(plan, runs_dir=runs_dir, run_dir=run_dir, resume=resume)
    if retry_failed and not resume:
        raise RunError("retry_failed needs resume (the run whose failed units to rerun)")
    existed = path.exists()
    with RunStore(path) as store:
        if resume:
            run_id = store.resume(invocation, plan.filter_meta, plan.dataset_meta, executor=executor,
                                  command=command, retry_failed=retry_failed)["run_id"]
        else:
            store.start(new_manifest(run_id, invocation=invocation, fmeta=plan.filter_meta,
                                     dmeta=plan.dataset_meta, executor=executor, command=command))
        units = plan_units(plan.filters, plan.datasets, max_scans=settings["max_scans"],
                           keep_arrays=settings["keep_arrays"], warmup=settings["warmup"], scores=settings["scores"],
                           run_id=run_id, cache=cache, filter_meta=plan.filter_meta, dataset_meta=plan.dataset_meta)
        _import_while_workers_start(executor)
        # A new run refused before any unit started leaves nothing behind.
        _execute(store, executor, units, progress,
                 on_refusal=None if resume else (lambda: store.discard_if_empty(remove_dir=not existed)))
        store.finalize(units)
    return path


#: Modules the coordinator needs only once the units have run (the tables of ``store.finalize``).
AFTER_RUN_MODULES = ("pandas",)


def _import_while_workers_start(executor: Executor) -> None:
    """Import :data:`AFTER_RUN_MODULES` now when the executor's workers are separate processes
    (``isolated``): they are still starting (``executor.start`` in pre-flight), so the import
    (about 0.5 s of CPU time for pandas on the loaded 2-core development machine) overlaps their
    start-up instead of following the last unit. In-process executors import them when needed."""
    if getattr(executor, "isolated", False):
        for name in AFTER_RUN_MODULES:
            importlib.import_module(name)


def _execute(store: RunStore, executor: Executor, units: list[WorkUnit], progress, on_refusal=None) -> None:
    """Run the units not stored yet; the coordinator alone writes each result as it arrives.
    ``on_refusal()`` is called when the executor raises before any unit started a scan or ended."""
    done = store.done_units()
    todo = [u for u in units if u.unit_id not in done]
    log.info("run %s: %d units (%d already done)", store.manifest.get("run_id"), len(units), len(units) - len(todo))
    n_done = len(units) - len(todo)
    # Per-scan progress when the caller gave a ScanProgress (snowbench.progress), else per unit.
    tracker = tracker_for(progress, todo)
    started = []

    def on_scan(unit_id: str, scan_index: int) -> None:
        if not started:
            started.append(unit_id)
        if tracker.on_scan is not None:
            tracker.on_scan(unit_id, scan_index)

    if todo and getattr(executor, "runs_idle_work", False):
        results = executor.map_unordered(run_unit, todo, on_scan=on_scan, idle=_cache_fill_steps(todo[0]))
    else:
        results = executor.map_unordered(run_unit, todo, on_scan=on_scan)
    count = {"done": n_done, "new": 0}
    discarded = False
    try:
        _store_results(store, tracker.wrap(results), count)
    except KeyboardInterrupt:
        raise RunInterrupted(store.path, count["done"], len(units)) from None
    except ExecutorLostError as exc:
        log.info("run %s stopped: %s", store.manifest.get("run_id"), exc)
        raise RunInterrupted(store.path, count["done"], len(units), lost=str(exc)) from exc
    except Exception:
        discarded = on_refusal is not None and not started and not count["new"]
        if discarded:
            on_refusal()
        raise
    finally:
        if isinstance(results, Generator):  # an executor's generator stops its workers now, not when collected
            results.close()
        if not discarded:  # a discarded run has no manifest left to record the executor in
            _record_executor(store, executor)


def _cache_fill_steps(unit: WorkUnit) -> Iterator[None]:
    """Load the first unit's scans here, one per step: its first scan (the one the worker warms up
    on), then the others last first. The idle work of an executor whose workers are separate
    processes (``runs_idle_work``: the process executor runs the steps until its worker is
    about to make its first timed call; its interpreter, imports and numba start-up take about
    1 s on a 2-core machine). The worker loads the unit's scans first to last before timing
    (:func:`_load_ahead`), so the two meet in the middle, and each scan decoded here is a disk
    hit there (about 10 against 65 ms a WADS frame). Nothing is kept in this process; a scan
    that fails to load ends the steps (the unit reports it)."""
    if not unit.cache or not cache_enabled():
        return
    try:
        ds = unit.dataset.build()
    except Exception:  # noqa: BLE001 - the unit reports it
        return
    yield
    order = list(unit.scan_indices)
    for idx in order[:1] + order[:0:-1]:
        try:
            if ds.cache_protocol(int(idx)) is None:
                return  # this dataset is not cached: loading here would only duplicate the work
            ds.load(int(idx))
        except Exception:  # noqa: BLE001 - the unit reports it
            return
        yield


def _store_results(store: RunStore, results, count: dict) -> None:
    """Write each unit's result as it arrives; ``count`` ("done", "new") says how far it got."""
    for res in results:
        store.write_part(res)
        count["done"] += 1
        count["new"] += 1
        if res.error:
            log.warning("unit %s failed: %s", res.unit_id, res.error)


def _record_executor(store: RunStore, executor: Executor) -> None:
    """The executor as it ended (Dask: the workers that ran units, retries) in the manifest's
    entry of this session: the run's own, or its latest ``resumed_at`` entry."""
    m = store.manifest
    entry = m["resumed_at"][-1] if m.get("resumed_at") else m
    entry["executor"] = executor.describe()
    try:
        store.write_manifest()
    except OSError as exc:  # never hides why the run stopped; finalize writes the manifest again
        log.warning("cannot update the manifest of %s: %s", store.path, exc)
