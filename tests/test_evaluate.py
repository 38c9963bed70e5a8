"""snowbench.evaluate: the per-scan measures. The binned counts (one np.bincount per scan) must
equal snowbench.metrics.confusion_counts on the whole view and on every range bin's subset, and
a new per-scan measure is one registered entry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snowbench import evaluate as E
from snowbench.metrics import confusion_counts
from snowbench.plan import DatasetSpec, FilterSpec, plan_units, preflight
from snowbench.results import RANGE_BINS
from snowbench.runner import run_unit


def _brute_bins(pred, label, rng):
    """The per-bin counts as the runner computed them before evaluate.py: a boolean selection
    and confusion_counts per bin."""
    rows = []
    for lo, hi, name in RANGE_BINS:
        sel = (rng >= lo) & (rng < hi)
        row = {"bin": name, "n_points": int(sel.sum()), "n_pred_snow": int(pred[sel].sum())}
        if label is not None:
            row.update(confusion_counts(pred[sel], label[sel]).as_dict())
        rows.append(row)
    return rows


@pytest.mark.parametrize("seed", range(6))
def test_binned_counts_equal_confusion_counts_per_bin_and_overall(seed):
    g = np.random.default_rng(seed)
    n = int(g.integers(0, 3000))
    pred = g.random(n) < 0.3
    label = g.choice(np.array([1, 0, -1, 2], dtype=np.int8), n, p=[0.2, 0.6, 0.15, 0.05])
    rng = g.uniform(-2.0, 60.0, n).astype(np.float32 if seed % 2 else np.float64)
    # exact bin edges, NaN, inf and negative ranges are all in the sample
    for value in (0.0, 5.0, 10.0, 20.0, 40.0, math.nan, math.inf, -math.inf, -0.5):
        if n:
            rng[g.integers(0, n, 5)] = value
    import numba  # noqa: F401 - binned_counts takes its numba kernel once numba is imported

    for count in (E.binned_counts, E._binned_counts_numpy):  # the kernel and the numpy path
        bc = count(pred, label, rng)
        assert E.range_bin_rows(bc) == _brute_bins(pred, label, rng)
        assert bc.counts(slice(None)) == confusion_counts(pred, label).as_dict()
        assert bc.n_points(slice(None)) == n and bc.n_pred(slice(None)) == int(pred.sum())
        unlabelled = E.range_bin_rows(count(pred, None, rng))
        assert unlabelled == _brute_bins(pred, None, rng)


def test_binned_counts_refuse_mismatched_labels():
    with pytest.raises(ValueError, match="does not match label shape"):
        E.binned_counts(np.zeros(3, bool), np.zeros(4, np.int8), np.zeros(3))


def _units(tmp_path, **kw):
    plan = preflight([FilterSpec.of("dror")], [DatasetSpec.of("toy", n_scans=3)], max_scans=None)
    return plan, plan_units(plan.filters, plan.datasets, max_scans=None, keep_arrays=1, warmup=0, scores=True,
                            run_id="t", filter_meta=plan.filter_meta, dataset_meta=plan.dataset_meta, **kw)


def test_a_registered_measure_runs_on_every_scan_and_its_finish_once(tmp_path):
    calls = {"finish": 0}

    def near(o, res, state):  # points within 5 m that the filter calls snow
        o.record["near_snow"] = int(np.count_nonzero(o.mask & (o.scan.range < 5.0)))
        state.setdefault("seen", []).append(o.index)

    def finish(res, state):
        calls["finish"] += 1
        calls["seen"] = list(state["seen"])

    plan, units = _units(tmp_path)
    E.register_measure(E.Measure("near_snow", near, finish))
    try:
        with pytest.raises(ValueError, match="already registered"):
            E.register_measure(E.Measure("near_snow", near))
        results = [run_unit(u) for u in units]
    finally:
        E.MEASURES[:] = [m for m in E.MEASURES if m.name != "near_snow"]
    ds = plan.datasets[0][2]
    filt = FilterSpec.of("dror").build()
    for rec in (r for res in results for r in res.records):
        scan = ds.load(rec["scan_index"])
        expect = int(np.count_nonzero(filt.predict_snow(scan) & (scan.range < 5.0)))
        assert rec["status"] == "ok" and rec["near_snow"] == expect
    assert calls["finish"] == len(units)
    assert calls["seen"] == list(units[-1].scan_indices)


def test_units_carry_the_timed_call_and_data_fingerprint_preflight_decided(tmp_path):
    plan, units = _units(tmp_path)
    fkey = plan.filters[0][1]
    dkey = plan.datasets[0][1]
    assert {u.timed_call for u in units} == {plan.filter_meta[fkey]["timed_call"]}
    assert {u.data_fingerprint for u in units} == {plan.datasets[0][2].fingerprint()}
    assert plan.dataset_meta[dkey]["fingerprint"] == plan.datasets[0][2].fingerprint()
