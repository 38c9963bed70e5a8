"""The process executor's workers end at once when told to, and are reaped by ``shutdown``."""

from __future__ import annotations

import pytest

from snowbench.executors.local import ProcessExecutor
from snowbench.plan import plan_units, preflight
from snowbench.runner import DatasetSpec, FilterSpec, run_unit


def _units(n_scans: int = 2):
    plan = preflight([FilterSpec.of("none"), FilterSpec.of("all")], [DatasetSpec.of("toy", n_scans=n_scans)], max_scans=None)
    return plan_units(plan.filters, plan.datasets, max_scans=None, keep_arrays=0, warmup=0, scores=False, run_id="t",
                      filter_meta=plan.filter_meta, dataset_meta=plan.dataset_meta)


@pytest.mark.slow
def test_workers_are_told_to_end_after_the_last_result_and_reaped_by_shutdown():
    ex = ProcessExecutor(jobs=1)
    units = _units()
    results = list(ex.map_unordered(run_unit, units))
    assert sorted(r.unit_id for r in results) == sorted(u.unit_id for u in units)
    assert all(not r.error for r in results)
    ending = list(ex._ending)
    assert len(ending) == 1  # the one worker ran both units, then was told to end
    ex.shutdown()
    assert ex._ending == [] and ex._ready == []
    for w in ending:
        assert not w.proc.is_alive() and w.proc.exitcode == 0
    ex.shutdown()  # idempotent


@pytest.mark.slow
def test_a_started_worker_that_ran_nothing_is_killed_by_shutdown():
    # A run refused after the CLI started its worker (an unknown filter, say): the worker may
    # still be importing or warming numba, and holds nothing, so it is killed, not waited for.
    import signal

    ex = ProcessExecutor(jobs=1)
    ex.start(run_unit)
    (w,) = ex._ready
    ex.shutdown()
    assert not w.proc.is_alive() and w.proc.exitcode == -signal.SIGKILL
    assert ex._ready == []


@pytest.mark.slow
def test_a_second_start_sends_the_missing_modules_to_the_started_worker():
    ex = ProcessExecutor(jobs=1)
    ex.start(run_unit)
    (w,) = ex._ready
    mods = ("json", "snowbench_no_such_module")  # a module that fails to import is left to the units
    ex.start(run_unit, preload=mods)
    assert ex._ready == [w] and w.preload == mods  # sent to the started worker: no second one
    results = list(ex.map_unordered(run_unit, _units()))  # the worker reads the message, then its units
    assert len(results) == 2 and all(not r.error for r in results)
    assert list(ex._ending) == [w]
    ex.shutdown()
    assert w.proc.exitcode == 0


@pytest.mark.slow
def test_a_worker_started_before_its_modules_are_known_waits_for_them_then_runs():
    import time

    ex = ProcessExecutor(jobs=1)
    ex.start(run_unit, preload=None)  # what the CLI does before it resolves the run's filters
    (w,) = ex._ready
    time.sleep(3.0)  # long enough to import everything it imports by itself
    assert ex.starting() and w.awaits_preload  # it has not said it is ready: it waits for the list
    ex.start(run_unit, preload=("json",))
    assert ex._ready == [w] and w.preload == ("json",) and not w.awaits_preload
    assert w.conn.poll(60)  # now it says it is ready
    results = list(ex.map_unordered(run_unit, _units()))
    assert len(results) == 2 and all(not r.error for r in results)
    ex.shutdown()
    assert w.proc.exitcode == 0


@pytest.mark.slow
def test_a_worker_waiting_for_its_modules_runs_a_unit_sent_instead():
    ex = ProcessExecutor(jobs=1)
    ex.start(run_unit, preload=None)  # the list never comes (no pre-flight start call)
    (w,) = ex._ready
    results = list(ex.map_unordered(run_unit, _units()))
    assert len(results) == 2 and all(not r.error for r in results)
    assert list(ex._ending) == [w]  # the same worker ran them
    ex.shutdown()
    assert w.proc.exitcode == 0


def _write_then_exit(conn) -> None:
    import sys

    from snowbench.executors.local import _exit_now

    sys.stdout.write("unflushed-stdout")  # no newline: still in the buffer
    sys.stderr.write("unflushed-stderr")
    _exit_now(conn)
    raise AssertionError("not reached")


@pytest.mark.slow
def test_a_worker_ending_at_once_still_flushes_what_it_printed(capfd, monkeypatch):
    import multiprocessing

    monkeypatch.delenv("PYTHONUNBUFFERED", raising=False)  # buffered streams, as in a terminal-less run
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_write_then_exit, args=(child,))
    proc.start()
    child.close()
    proc.join(60)
    out, err = capfd.readouterr()
    assert proc.exitcode == 0
    assert "unflushed-stdout" in out and "unflushed-stderr" in err
    with pytest.raises(EOFError):
        parent.recv()  # the worker closed its end of the pipe


def _gc_probe(unit, on_scan=None):
    import gc

    from snowbench.executors.base import UnitResult
    from snowbench.timing import warmup_done

    res = UnitResult(unit.unit_id)
    paused = not gc.isenabled()
    warmup_done()  # what the runner calls once a unit's warm-up has ended
    res.records.append({"paused": paused, "enabled_after_warmup": gc.isenabled(), "frozen": gc.get_freeze_count()})
    return res


@pytest.mark.slow
def test_the_worker_pauses_the_collector_until_its_first_warm_up_has_ended():
    ex = ProcessExecutor(jobs=1)
    try:
        results = list(ex.map_unordered(_gc_probe, _units()))
    finally:
        ex.shutdown()
    assert all(not r.error for r in results) and len(results) == 2
    first, second = (r.records[0] for r in results)
    assert first["paused"] and first["enabled_after_warmup"] and first["frozen"] > 0
    assert not second["paused"] and second["enabled_after_warmup"]


def test_warmup_done_runs_each_callback_once():
    from snowbench import timing

    calls = []
    timing.on_warmup_done(lambda: calls.append(1))
    timing.warmup_done()
    timing.warmup_done()
    assert calls == [1]
