"""``snowbench run`` with a timeline of its stages, in the coordinator and in its worker process.

    SB_TRACE=FILE .venv/bin/python benchmarks/_runner_trace.py run --filters ... (any ``snowbench`` arguments)

What ``benchmarks/bench_runner.py --bound`` uses for its stage split. This starts the worker
first as the ``snowbench`` command does (:mod:`snowbench._launch`), then runs the CLI
(``snowbench.cli.main``) in this process with timers wrapped around the functions of each
stage, and the spawned worker process gets the same treatment: ``multiprocessing``'s spawn
start imports this file as the worker's ``__mp_main__``, which installs the worker's timers
before the worker unpickles its first unit. Every timer appends one line ``pid<TAB>process
<TAB>stage<TAB>start<TAB>end<TAB>cpu`` to ``FILE``: start and end in ``time.monotonic()``
seconds (one clock for all processes of the machine), cpu the ``time.process_time()`` seconds
the process (all its threads) spent in between, which other jobs on the machine inflate far
less than the wall time. Nested calls of one stage count once (the outermost). Nothing of the
run's results changes; the wrappers cost a few microseconds per call.
"""

from __future__ import annotations

import os
import sys
import time

T_IMPORT = time.monotonic()
_FILE = os.environ.get("SB_TRACE")
_DEPTH: dict[str, int] = {}
_ROLE = "worker" if __name__ == "__mp_main__" else "coordinator"


def emit(stage: str, t0: float, t1: float, cpu: float = float("nan")) -> None:
    if _FILE:
        with open(_FILE, "a") as fh:
            fh.write(f"{os.getpid()}\t{_ROLE}\t{stage}\t{t0:.6f}\t{t1:.6f}\t{cpu:.6f}\n")


_GC = {"t": 0.0, "n": 0, "start": 0.0, "t_told": 0.0, "n_told": 0}


def _gc_timer(phase: str, info: dict) -> None:
    if phase == "start":
        _GC["start"] = time.monotonic()
    else:
        _GC["t"] += time.monotonic() - _GC["start"]
        _GC["n"] += 1


def emit_gc(where: str) -> None:
    """The cyclic garbage collector's passes since the last call, as lines of stage ``gc passes
    WHERE`` (calls = passes, wall s = their time)."""
    n, t = _GC["n"] - _GC["n_told"], _GC["t"] - _GC["t_told"]
    _GC["n_told"], _GC["t_told"] = _GC["n"], _GC["t"]
    if _FILE and n:
        with open(_FILE, "a") as fh:
            fh.writelines(f"{os.getpid()}\t{_ROLE}\tgc passes {where}\t0\t0\t0\n" for _ in range(n - 1))
            fh.write(f"{os.getpid()}\t{_ROLE}\tgc passes {where}\t0\t{t:.6f}\tnan\n")


def wrap(obj, name: str, stage: str) -> None:
    """Replace ``obj.name`` by a timer of stage ``stage`` around it."""
    fn = getattr(obj, name)

    def timed(*a, **k):
        depth = _DEPTH.get(stage, 0)
        _DEPTH[stage] = depth + 1
        t0, c0 = time.monotonic(), time.process_time()
        try:
            return fn(*a, **k)
        finally:
            _DEPTH[stage] = depth
            if depth == 0:
                emit(stage, t0, time.monotonic(), time.process_time() - c0)

    timed.__wrapped__ = fn
    setattr(obj, name, timed)


def _after_import(name: str, patch) -> None:
    """Call ``patch(module)`` right after module ``name`` is first imported (it stays lazy)."""
    import importlib.abc
    import importlib.machinery

    class Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path, target=None):
            if fullname != name:
                return None
            sys.meta_path.remove(self)
            spec = importlib.machinery.PathFinder.find_spec(fullname, path)
            if spec is None or spec.loader is None:
                return spec
            exec_module = spec.loader.exec_module

            def exec_and_patch(module):
                exec_module(module)
                patch(module)

            spec.loader.exec_module = exec_and_patch
            return spec

    sys.meta_path.insert(0, Finder())


def _worker_patches() -> None:
    import multiprocessing.connection as mpc

    t0, c0 = time.monotonic(), time.process_time()
    import snowbench.datasets._io as io_mod
    import snowbench.datasets.kitti as kitti

    import snowbench._launch  # noqa: F401 - what the console script, the real worker's __mp_main__, imports
    import snowbench.dataset as dataset
    import snowbench.executors.local as local
    import snowbench.runner as runner
    import snowbench.sensors as sensors
    from snowbench.base import SnowFilter

    emit("imports: snowbench._launch, snowbench.runner (the console script, the unit function)", t0, time.monotonic(),
         time.process_time() - c0)
    _after_import("numba.core.dispatcher", lambda nd: wrap(nd.Dispatcher, "_compile_for_args", "numba: load (or compile) a kernel"))
    wrap(runner, "run_unit", "unit (all of it)")
    wrap(runner, "_setup", "unit set-up: build, prepare the filter and dataset")
    wrap(dataset.Dataset, "load", "scan load (cache hit or miss)")
    wrap(dataset.Dataset, "_load_uncached", "scan build on a cache miss (read, de-dup, ring)")
    wrap(kitti, "read_bin", "read .bin")
    wrap(io_mod, "dedup_points", "de-dup")
    wrap(sensors, "ring_from_elevation", "ring assignment")
    wrap(SnowFilter, "predict_with_score", "filter calls (warm-up and timed)")
    wrap(runner, "timed_call", "timed calls")
    wrap(runner, "measure_scan", "measures (counts, range bins, kept arrays, score sample)")
    wrap(runner, "finish_unit", "finish unit")
    wrap(dataset.Dataset, "scored_view", "scored view")
    wrap(runner, "_load_ahead", "load the unit's scans ahead of its timed calls")
    wrap(local, "_wait_until_quiet", "wait before timed calls until the coordinator has stored")
    send = mpc.Connection.send

    def traced_send(self, obj):
        t = time.monotonic()
        try:
            return send(self, obj)
        finally:
            kind = obj[0] if isinstance(obj, tuple) and obj else None
            if kind == "ready":
                emit("ready (interpreter, imports, the filters' modules)", T_IMPORT, t, time.process_time())
            elif kind == "done":
                emit("send a unit's result", t, time.monotonic())
                emit_gc("(worker, up to its last result)")

    mpc.Connection.send = traced_send


def _coordinator_patches() -> None:
    import snowbench.cli.commands as commands
    import snowbench.dataset as dataset_mod
    import snowbench.executors.local as local
    import snowbench.plan as plan
    import snowbench.results as results
    import snowbench.runner as runner
    import snowbench.store as store

    wrap(runner, "preflight", "pre-flight (all of it)")
    wrap(plan, "_build_filters", "pre-flight: build filters")
    wrap(local.ProcessExecutor, "start", "spawn the worker (CLI), send it the filters' modules (pre-flight)")
    wrap(plan, "_build_datasets", "pre-flight: datasets, files, data identity")
    wrap(plan, "_prepare_filters", "pre-flight: prepare filters")
    wrap(runner, "new_manifest", "new manifest (versions, git)")
    wrap(store.RunStore, "start", "run store: start")
    wrap(runner, "plan_units", "plan units")
    wrap(dataset_mod.Dataset, "load", "scan loads before the first timed call (coordinator)")
    wrap(runner, "_execute", "execute: from filling the cache to the last result stored")
    wrap(store.RunStore, "write_part", "run store: write a part")
    wrap(local._Worker, "stop", "stop the worker")
    wrap(store.RunStore, "finalize", "run store: finalize")
    wrap(commands, "record_history", "history: record the run")
    wrap(results, "load_run", "load the run for its tables")
    wrap(commands, "_summary_text", "tables (summary, text)")


def main() -> int:
    t0, c0 = time.monotonic(), time.process_time()
    from snowbench import _launch  # as the snowbench command does first (snowbench._launch.console_main)

    if _launch.wants_worker(sys.argv[1:]):
        _launch._start_worker()
        emit("spawn the worker before the CLI's imports (snowbench._launch)", t0, time.monotonic(), time.process_time() - c0)
    t0, c0 = time.monotonic(), time.process_time()
    import snowbench.cli as cli
    import snowbench.cli.commands  # noqa: F401
    import snowbench.runner  # noqa: F401

    emit("imports: snowbench.cli, snowbench.runner", t0, time.monotonic(), time.process_time() - c0)
    _coordinator_patches()
    t0, c0 = time.monotonic(), time.process_time()
    try:
        code = cli.main(sys.argv[1:])
        import gc

        gc.freeze()  # as snowbench.cli.console_main does
        return code
    finally:
        emit("cli.main (all of it)", t0, time.monotonic(), time.process_time() - c0)
        emit_gc("(coordinator, during cli.main)")


if _FILE:
    import gc

    gc.callbacks.append(_gc_timer)
if _ROLE == "worker" and _FILE:
    _worker_patches()

if __name__ == "__main__":
    raise SystemExit(main())
