"""Bootstrap CIs over scans: coverage on a model with a known answer, scipy cross-check,
paired differences."""

import numpy as np
import pytest
from scipy import stats as sps

from snowbench.metrics import Counts, pooled
from snowbench.report.stats import (
    bootstrap_indices,
    bootstrap_metric,
    metric_from_counts,
    paired_difference,
)


def _scans(rng, n_scans, recall_mean, fp_rate, difficulty=None):
    """Scans with a known population pooled recall.

    Snow count per scan ~ Poisson(400); per-scan recall r_s ~ Beta with mean ``recall_mean``
    (overdispersed, like real frames), drawn independently of the snow count, so the population
    pooled recall E[tp]/E[n_snow] equals ``recall_mean`` exactly.
    """
    n_pos = rng.poisson(400, n_scans) + 1
    n_neg = rng.poisson(20000, n_scans)
    if difficulty is None:
        difficulty = rng.beta(8 * recall_mean, 8 * (1 - recall_mean), n_scans)
    tp = rng.binomial(n_pos, difficulty)
    fp = rng.binomial(n_neg, fp_rate)
    return {"tp": tp, "fp": fp, "fn": n_pos - tp, "tn": n_neg - fp}


def test_metric_from_counts_matches_snowbench_metrics():
    rng = np.random.default_rng(1)
    for _ in range(50):
        tp, fp, fn, tn = (int(v) for v in rng.integers(0, 50, 4))
        ref = pooled([Counts(tp, fp, fn, tn)])
        for m, v in ref.items():
            got = float(metric_from_counts(m, tp, fp, fn, tn))
            assert (np.isnan(got) and np.isnan(v)) or got == pytest.approx(v), m
    assert np.isnan(metric_from_counts("precision", 0, 0, 5))


def test_percentile_ci_covers_true_recall_about_95_percent():
    rng = np.random.default_rng(20261213)
    true_r, reps, hits = 0.8, 300, 0
    for _ in range(reps):
        c = _scans(rng, 40, true_r, 0.01)
        ci = bootstrap_metric("recall", c, n_resamples=1000, seed=int(rng.integers(1 << 31)))
        hits += ci.lo <= true_r <= ci.hi
    coverage = hits / reps
    # Percentile bootstrap on 40 scans runs slightly below nominal; ±3.5 binomial SE band.
    assert 0.90 <= coverage <= 0.99, coverage


def test_point_level_interval_would_undercover_so_the_test_can_fail():
    """A binomial CI that treats points as independent ignores between-scan spread: on the
    same model it covers far less than 95 %, which the scan bootstrap must not do."""
    rng = np.random.default_rng(7)
    true_r, reps, hits = 0.8, 200, 0
    for _ in range(reps):
        c = _scans(rng, 40, true_r, 0.01)
        tp, n = c["tp"].sum(), (c["tp"] + c["fn"]).sum()
        lo, hi = sps.binomtest(int(tp), int(n)).proportion_ci(0.95)
        hits += lo <= true_r <= hi
    assert hits / reps < 0.8


def test_agrees_with_scipy_percentile_bootstrap():
    rng = np.random.default_rng(3)
    c = _scans(rng, 60, 0.7, 0.02)
    ours = bootstrap_metric("f1", c, n_resamples=8000, seed=5)

    def f1(tp, fp, fn, axis=-1):
        tp, fp, fn = tp.sum(axis), fp.sum(axis), fn.sum(axis)
        return 2 * tp / (2 * tp + fp + fn)

    ref = sps.bootstrap((c["tp"], c["fp"], c["fn"]), f1, paired=True, vectorized=True,
                        n_resamples=8000, method="percentile", random_state=11).confidence_interval
    assert ours.value == pytest.approx(f1(c["tp"], c["fp"], c["fn"]))
    width = ours.hi - ours.lo
    assert abs(ours.lo - ref.low) < 0.08 * width
    assert abs(ours.hi - ref.high) < 0.08 * width


def test_resamples_depend_only_on_seed_and_size():
    assert np.array_equal(bootstrap_indices(10, 50, 3), bootstrap_indices(10, 50, 3))
    assert not np.array_equal(bootstrap_indices(10, 50, 3), bootstrap_indices(10, 50, 4))


def test_paired_difference_identity_and_dominance():
    rng = np.random.default_rng(4)
    b = _scans(rng, 30, 0.7, 0.01)
    same = paired_difference("f1", b, b)
    assert same.diff == 0 and same.lo == 0 and same.hi == 0 and same.p_a_better == 0.5
    better = dict(b, tp=b["tp"] + 5, fn=b["fn"] - 5)  # A finds 5 more snow points on every scan
    d = paired_difference("recall", better, b)
    assert d.diff > 0 and d.lo > 0 and d.p_a_better == 1.0
    with pytest.raises(ValueError, match="same scans"):
        paired_difference("f1", b, _scans(rng, 29, 0.7, 0.01))


def test_paired_difference_covers_true_gap_and_is_tighter_than_unpaired():
    rng = np.random.default_rng(11)
    reps, hits, paired_w, unpaired_w = 200, 0, [], []
    for _ in range(reps):
        diff = rng.beta(5.6, 2.4, 40)             # shared scan difficulty, mean 0.7
        a = _scans(rng, 40, 0.0, 0.01, difficulty=np.clip(diff + 0.1, 0, 1))
        b = _scans(rng, 40, 0.0, 0.01, difficulty=diff)
        # Same snow counts per scan for both filters (same scans).
        npos = a["tp"] + a["fn"]
        b["tp"] = rng.binomial(npos, diff)
        b["fn"] = npos - b["tp"]
        true_gap = float(np.mean(np.clip(diff + 0.1, 0, 1) - diff))  # ~ recall gap on these scans
        d = paired_difference("recall", a, b, n_resamples=1000, seed=int(rng.integers(1 << 31)))
        hits += d.lo - 0.01 <= true_gap <= d.hi + 0.01
        paired_w.append(d.hi - d.lo)
        ca = bootstrap_metric("recall", a, n_resamples=1000, seed=1)
        cb = bootstrap_metric("recall", b, n_resamples=1000, seed=2)
        unpaired_w.append(np.hypot(ca.hi - ca.lo, cb.hi - cb.lo))
    assert hits / reps >= 0.88
    assert np.median(paired_w) < 0.6 * np.median(unpaired_w)


def test_nan_counts_are_rejected():
    with pytest.raises(ValueError, match="NaN"):
        bootstrap_metric("f1", {"tp": [1.0, np.nan], "fp": [0, 0], "fn": [0, 0]})


def test_resamples_drawn_in_chunks_are_the_indices_drawn_at_once():
    from snowbench.report.stats import iter_bootstrap_indices

    for n, b in [(1, 5), (7, 300), (300, 129), (13, 128)]:
        chunks = list(iter_bootstrap_indices(n, b, seed=3))
        assert all(len(c) <= 128 for c in chunks)
        assert np.array_equal(np.concatenate(chunks), bootstrap_indices(n, b, seed=3)), (n, b)
    g = np.random.default_rng(0)
    c = {"tp": g.integers(0, 50, 40), "fp": g.integers(0, 50, 40), "fn": g.integers(0, 50, 40)}
    a = bootstrap_metric("f1", c, n_resamples=300, seed=2)
    b = bootstrap_metric("f1", c, idx=bootstrap_indices(40, 300, 2))
    assert (a.value, a.lo, a.hi, a.n_defined, a.n_resamples) == (b.value, b.lo, b.hi, b.n_defined, b.n_resamples)
