"""Bootstrap confidence intervals over scans, and paired bootstrap differences.

Scans, not points, are the unit of resampling: points inside one sweep are strongly
correlated (a snow burst, a wall), so a point-level bootstrap would give CIs that are far too
narrow. Each resample draws ``S`` scans with replacement, sums their confusion counts and
recomputes the *pooled* metric from the summed counts with
:func:`snowbench.metrics.metric_from_counts` (the formulas of :func:`snowbench.metrics.pooled`).
The interval is the percentile interval of the resampled values (Efron's percentile bootstrap).

Resample indices depend only on ``(seed, n_scans, n_resamples)``, so every filter evaluated on
the same scans of a dataset sees *the same* resamples. That makes a paired comparison free:
the difference A − B is computed resample by resample, which cancels the between-scan
variance both filters share (hard scans are hard for everyone).

A resample whose metric is undefined (e.g. precision of a filter that flagged nothing in the
drawn scans) is dropped; the number of defined resamples is returned so a reader can tell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from snowbench.errors import ConfigError, InputError
from snowbench.metrics import metric_from_counts  # re-exported: the vectorised formulas

__all__ = [
    "metric_from_counts",
    "bootstrap_indices",
    "iter_bootstrap_indices",
    "bootstrap_metric",
    "paired_difference",
    "CI",
    "PairedDiff",
]

DEFAULT_RESAMPLES = 2000
DEFAULT_SEED = 0


def bootstrap_indices(n_scans: int, n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED) -> np.ndarray:
    """(n_resamples, n_scans) int64 indices of scans drawn with replacement.

    Depends only on its arguments, so filters on the same scans share resamples.
    """
    if n_scans < 1:
        raise InputError("bootstrap needs at least one scan")
    rng = np.random.default_rng([int(seed), int(n_scans), int(n_resamples)])
    return rng.integers(0, n_scans, size=(int(n_resamples), int(n_scans)))


@dataclass(frozen=True)
class CI:
    """Point estimate (on all scans) and percentile interval of a pooled metric."""

    metric: str
    value: float
    lo: float
    hi: float
    level: float
    n_resamples: int   # resamples drawn
    n_defined: int     # resamples where the metric was defined
    n_scans: int

    def fmt(self, digits: int = 3) -> str:
        if math.isnan(self.value):
            return "n/a"
        return f"{self.value:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


@dataclass(frozen=True)
class PairedDiff:
    """Pooled metric of A minus that of B on the same scans, with a paired bootstrap CI."""

    metric: str
    diff: float
    lo: float
    hi: float
    level: float
    p_a_better: float  # fraction of resamples where A's metric > B's (ties count half)
    n_defined: int
    n_scans: int


def _counts(c) -> tuple[np.ndarray, ...]:
    """Accept a DataFrame/dict with tp, fp, fn[, tn] columns -> float64 arrays (S,)."""
    tp = np.asarray(c["tp"], dtype=np.float64)
    fp = np.asarray(c["fp"], dtype=np.float64)
    fn = np.asarray(c["fn"], dtype=np.float64)
    try:
        tn = np.asarray(c["tn"], dtype=np.float64)
    except (KeyError, IndexError):
        tn = None
    if not (tp.shape == fp.shape == fn.shape) or tp.ndim != 1:
        raise InputError("tp, fp, fn must be 1-D arrays of equal length (one entry per scan)")
    if np.isnan(tp).any() or np.isnan(fp).any() or np.isnan(fn).any():
        raise InputError("counts contain NaN (unlabelled or failed scans); drop them before bootstrapping")
    return tp, fp, fn, tn


#: Resamples drawn and summed at a time: memory stays about CHUNK x n_scans x 8 bytes, not
#: n_resamples x n_scans (32 MB per array at 2,000 resamples of 2,000 scans).
CHUNK = 128


def iter_bootstrap_indices(n_scans: int, n_resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED,
                           chunk: int = CHUNK):
    """The rows of :func:`bootstrap_indices`, ``chunk`` rows at a time (the same generator,
    drawn in pieces: the concatenated chunks equal ``bootstrap_indices(n_scans, n_resamples, seed)``)."""
    if n_scans < 1:
        raise InputError("bootstrap needs at least one scan")
    rng = np.random.default_rng([int(seed), int(n_scans), int(n_resamples)])
    for start in range(0, int(n_resamples), chunk):
        yield rng.integers(0, n_scans, size=(min(chunk, int(n_resamples) - start), int(n_scans)))


def _resampled(name: str, counts, idx) -> tuple[float, np.ndarray]:
    """(metric on all scans, metric per resample); ``idx`` is an (B, S) index array or an
    iterable of row chunks of one (:func:`iter_bootstrap_indices`)."""
    tp, fp, fn, tn = _counts(counts)
    point = float(metric_from_counts(name, tp.sum(), fp.sum(), fn.sum(), None if tn is None else tn.sum()))
    chunks = [idx] if isinstance(idx, np.ndarray) else idx
    vals = []
    for ix in chunks:  # (b, S) gather then sum over scans -> (b,) pooled counts per resample
        vals.append(metric_from_counts(name, tp[ix].sum(1), fp[ix].sum(1), fn[ix].sum(1),
                                       None if tn is None else tn[ix].sum(1)))
    return point, np.concatenate(vals) if vals else np.empty(0)


def bootstrap_metric(
    name: str, counts, level: float = 0.95, n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED, idx: np.ndarray | None = None,
) -> CI:
    """Percentile bootstrap CI of the pooled metric ``name`` over scans.

    ``counts``: mapping/DataFrame with per-scan ``tp``, ``fp``, ``fn`` (and ``tn`` for fpr).
    """
    if not 0 < level < 1:
        raise ConfigError(f"confidence level must be in (0, 1), got {level}")
    n = len(np.asarray(counts["tp"]))
    point, vals = _resampled(name, counts, iter_bootstrap_indices(n, n_resamples, seed) if idx is None else idx)
    ok = vals[~np.isnan(vals)]
    a = (1 - level) / 2
    lo, hi = (np.quantile(ok, [a, 1 - a]) if ok.size else (math.nan, math.nan))
    return CI(name, point, float(lo), float(hi), level, int(vals.shape[0]), int(ok.size), n)


def paired_difference(
    name: str, counts_a, counts_b, level: float = 0.95, n_resamples: int = DEFAULT_RESAMPLES,
    seed: int = DEFAULT_SEED,
) -> PairedDiff:
    """Paired bootstrap of pooled ``metric(A) − metric(B)``; both count sets cover the same
    scans in the same order (row i of A and of B is the same scan)."""
    na, nb = len(np.asarray(counts_a["tp"])), len(np.asarray(counts_b["tp"]))
    if na != nb:
        raise InputError(f"paired bootstrap needs the same scans for both filters ({na} vs {nb} scans)")
    pa, va = _resampled(name, counts_a, iter_bootstrap_indices(na, n_resamples, seed))
    pb, vb = _resampled(name, counts_b, iter_bootstrap_indices(na, n_resamples, seed))
    d = va - vb
    ok = ~np.isnan(d)
    a = (1 - level) / 2
    if ok.any():
        lo, hi = np.quantile(d[ok], [a, 1 - a])
        p = float((np.count_nonzero(d[ok] > 0) + 0.5 * np.count_nonzero(d[ok] == 0)) / ok.sum())
    else:
        lo = hi = p = math.nan
    return PairedDiff(name, pa - pb, float(lo), float(hi), level, p, int(ok.sum()), na)
