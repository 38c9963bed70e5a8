"""The process executor gives a worker its next unit while the caller stores the last result,
and the unit's timed calls wait until the caller has stored it (no overlap with timed calls);
its idle work (the runner's cache fill) runs only until the first unit is about to time."""

from __future__ import annotations

import os
import time

import pytest

from snowbench.executors.local import ProcessExecutor
from snowbench.plan import plan_units, preflight
from snowbench.runner import DatasetSpec, FilterSpec

TIMELINE_ENV = "SB_TEST_TIMELINE"


def _units(names, n_scans: int = 2):
    plan = preflight([FilterSpec.of(n) for n in names], [DatasetSpec.of("toy", n_scans=n_scans)], max_scans=None)
    return plan_units(plan.filters, plan.datasets, max_scans=None, keep_arrays=0, warmup=1, scores=False, run_id="t",
                      filter_meta=plan.filter_meta, dataset_meta=plan.dataset_meta)


def _logged_unit(unit, on_scan=None):
    """run_unit with the start of the unit and every timed call written to $SB_TEST_TIMELINE;
    the filter ``none`` stands for a unit that ends before any timed call (set-up failed)."""
    import snowbench.runner as runner
    from snowbench.executors.base import UnitResult

    def note(kind, t0, t1):
        with open(os.environ[TIMELINE_ENV], "a") as fh:
            fh.write(f"{kind}\t{unit.unit_id}\t{t0!r}\t{t1!r}\n")

    t_unit = time.monotonic()
    if unit.filter.name == "none":
        note("unit", t_unit, time.monotonic())
        return UnitResult(unit.unit_id, error="set-up failed (on purpose)")
    real = runner.timed_call

    def timed(fn, *a, **k):
        t0 = time.monotonic()
        try:
            return real(fn, *a, **k)
        finally:
            note("timed", t0, time.monotonic())

    runner.timed_call = timed
    try:
        return runner.run_unit(unit, on_scan=on_scan)
    finally:
        runner.timed_call = real
        note("unit", t_unit, time.monotonic())


@pytest.mark.slow
def test_the_next_unit_sets_up_while_the_result_is_stored_and_times_only_after(tmp_path, monkeypatch):
    log = tmp_path / "timeline.tsv"
    monkeypatch.setenv(TIMELINE_ENV, str(log))
    units = _units(["all", "none", "random"])
    ex = ProcessExecutor(jobs=1)
    stores = []  # (unit id, start, end) of the caller's "storing" of each result
    try:
        for res in ex.map_unordered(_logged_unit, units):
            t0 = time.monotonic()
            time.sleep(0.6)  # a slow store: the worker would time its calls meanwhile without the wait
            stores.append((res.unit_id, t0, time.monotonic()))
    finally:
        ex.shutdown()
    assert [s[0] for s in stores] == [u.unit_id for u in units]
    rows = [line.split("\t") for line in log.read_text().splitlines()]
    timed = [(uid, float(a), float(b)) for kind, uid, a, b in rows if kind == "timed"]
    started = {uid: float(a) for kind, uid, a, _ in rows if kind == "unit"}
    assert len(timed) == 2 * 2  # two units that time, two scans each (the warm-up call is untimed)
    for uid, a, b in timed:
        for sid, s0, s1 in stores:
            assert b <= s0 or a >= s1, f"a timed call of {uid} overlapped the storing of {sid}"
    for prev, unit in zip(stores[:-1], units[1:], strict=True):
        # each later unit started (set-up, scan loads, warm-up) while the one before was stored
        assert started[unit.unit_id] < prev[2], unit.unit_id


def test_before_timed_calls_runs_the_hook_set_with_the_unit_id():
    from snowbench import timing

    seen = []
    timing.set_before_timed_calls(seen.append)
    try:
        timing.before_timed_calls("u1")
    finally:
        timing.set_before_timed_calls(None)
    timing.before_timed_calls("u2")  # no hook: nothing
    assert seen == ["u1"]


@pytest.mark.slow
def test_idle_work_runs_while_the_worker_starts_and_stops_before_its_first_timed_call(tmp_path, monkeypatch):
    log = tmp_path / "timeline.tsv"
    monkeypatch.setenv(TIMELINE_ENV, str(log))
    units = _units(["all", "random"])
    steps, closed = [], []

    def idle_work():  # endless: only the worker's request for quiet ends it
        try:
            while True:
                t0 = time.monotonic()
                time.sleep(0.05)
                steps.append((t0, time.monotonic()))
                yield
        finally:
            closed.append(time.monotonic())

    ex = ProcessExecutor(jobs=1)
    ex.start(_logged_unit)
    try:
        results = list(ex.map_unordered(_logged_unit, units, idle=idle_work()))
    finally:
        ex.shutdown()
    assert sorted(r.unit_id for r in results) == sorted(u.unit_id for u in units) and not any(r.error for r in results)
    rows = [line.split("\t") for line in log.read_text().splitlines()]
    timed = sorted(float(a) for kind, _, a, _ in rows if kind == "timed")
    first_unit = min(float(a) for kind, _, a, _ in rows if kind == "unit")
    assert len(closed) == 1 and len(timed) == 4
    assert len(steps) >= 5 and steps[0][0] < first_unit  # it ran while the worker started
    assert steps[-1][1] <= closed[0] <= timed[0]  # closed before the first timed call, after its last step
    assert all(end <= timed[0] for _, end in steps), "an idle step overlapped a timed call"


@pytest.mark.slow
def test_idle_work_that_runs_out_or_fails_leaves_the_run_as_it_was(tmp_path, monkeypatch):
    monkeypatch.setenv(TIMELINE_ENV, str(tmp_path / "timeline.tsv"))
    units = _units(["all"])

    def failing():
        yield
        raise RuntimeError("idle work failed")

    for idle in ([None, None], failing()):
        ex = ProcessExecutor(jobs=1)
        try:
            results = list(ex.map_unordered(_logged_unit, units, idle=idle))
        finally:
            ex.shutdown()
        assert [r.unit_id for r in results] == [units[0].unit_id] and not results[0].error
