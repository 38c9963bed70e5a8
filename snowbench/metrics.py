"""Confusion counts and the metrics derived from them.

Per-scan confusion counts (tp, fp, fn, tn, ignored) are the stored truth; every metric is a
pure function of counts. Two aggregations, always labelled:

- **pooled** ("micro"): sum the counts over all scans, then compute the metric
  (3D-OutDet's protocol);
- **per-frame** ("macro"): compute the metric per scan, then mean ± std over scans
  (LiSnowNet, CRFOR and the LIORNet paper report mean ± std per frame).

Two per-frame F-scores exist, and each has one name everywhere (summary.csv, tables, reports):

- ``mean_f1`` (:func:`mean_f`): the mean of the per-frame F1 values;
- ``f1_of_means`` (:func:`f_of_means`): F computed from the mean precision and the mean recall,
  what the seed paper's per-frame table prints (its DROR row, P 0.764 R 0.745 -> F1 0.754).

Zero-division policy
--------------------
A ratio whose denominator is 0 (precision of a filter that flags nothing, recall of a scan
without snow) is *undefined* and returned as ``NaN`` by default (``zero_division="nan"``).
Per-frame means skip undefined scans and report how many scans were defined
(``n_defined``). ``zero_division=0.0`` or ``1.0`` reproduces scikit-learn's options.
Std over scans is the sample std (ddof = 1); a single defined scan gives std 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from snowbench.scan import IGNORED, NOT_SNOW, SNOW

__all__ = [
    "Counts",
    "confusion_counts",
    "precision",
    "recall",
    "f_beta",
    "iou",
    "fpr",
    "fnr",
    "METRICS",
    "metric_value",
    "pooled",
    "per_frame",
    "f_of_means",
    "mean_f",
    "DEFAULT_METRICS",
]

COUNT_FIELDS = ("tp", "fp", "fn", "tn", "ignored")


@dataclass(frozen=True)
class Counts:
    """Confusion counts of the snow class (positive = snow)."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0
    ignored: int = 0

    def __add__(self, other: Counts) -> Counts:
        return Counts(*(getattr(self, f) + getattr(other, f) for f in COUNT_FIELDS))

    @property
    def n_scored(self) -> int:
        return self.tp + self.fp + self.fn + self.tn

    def as_dict(self) -> dict:
        return {f: int(getattr(self, f)) for f in COUNT_FIELDS}


def confusion_counts(is_snow: np.ndarray, label: np.ndarray) -> Counts:
    """Counts of predicted ``is_snow`` (N,) bool against ``label`` (N,) int8 (1/0/-1)."""
    pred = np.asarray(is_snow, dtype=bool)
    lab = np.asarray(label)
    if pred.shape != lab.shape:
        raise ValueError(f"mask shape {pred.shape} does not match label shape {lab.shape}")
    pos = lab == SNOW
    neg = lab == NOT_SNOW
    tp = int(np.count_nonzero(pred & pos))
    fp = int(np.count_nonzero(pred & neg))
    return Counts(
        tp=tp, fp=fp, fn=int(np.count_nonzero(pos)) - tp, tn=int(np.count_nonzero(neg)) - fp,
        ignored=int(np.count_nonzero(lab == IGNORED)),
    )


def _ratio(num: float, den: float, zero_division) -> float:
    if den == 0:
        return math.nan if zero_division == "nan" else float(zero_division)
    return num / den


def precision(c: Counts, zero_division="nan") -> float:
    return _ratio(c.tp, c.tp + c.fp, zero_division)


def recall(c: Counts, zero_division="nan") -> float:
    return _ratio(c.tp, c.tp + c.fn, zero_division)


def f_beta(c: Counts, beta: float = 1.0, zero_division="nan") -> float:
    """F-beta = (1+β²)·P·R / (β²·P + R), computed from counts as
    (1+β²)·tp / ((1+β²)·tp + β²·fn + fp) — identical where P and R are defined, and what
    scikit-learn computes."""
    b2 = beta * beta
    return _ratio((1 + b2) * c.tp, (1 + b2) * c.tp + b2 * c.fn + c.fp, zero_division)


def iou(c: Counts, zero_division="nan") -> float:
    """Jaccard index of the snow class, tp / (tp + fp + fn)."""
    return _ratio(c.tp, c.tp + c.fp + c.fn, zero_division)


def fpr(c: Counts, zero_division="nan") -> float:
    return _ratio(c.fp, c.fp + c.tn, zero_division)


def fnr(c: Counts, zero_division="nan") -> float:
    return _ratio(c.fn, c.fn + c.tp, zero_division)


# name -> (function, higher_is_better)
METRICS = {
    "precision": (precision, True),
    "recall": (recall, True),
    "f1": (lambda c, zd="nan": f_beta(c, 1.0, zd), True),
    "f3": (lambda c, zd="nan": f_beta(c, 3.0, zd), True),
    "f5": (lambda c, zd="nan": f_beta(c, 5.0, zd), True),
    "iou": (iou, True),
    "fpr": (fpr, False),
    "fnr": (fnr, False),
}
DEFAULT_METRICS = ("precision", "recall", "f1", "f3", "f5", "iou", "fpr", "fnr")


def metric_value(name: str, c: Counts, zero_division="nan") -> float:
    """Metric ``name`` of counts ``c``; ``f<beta>`` works for any beta (``f2``, ``f0.5``)."""
    if name in METRICS:
        return METRICS[name][0](c, zero_division)
    if name.startswith("f"):
        try:
            beta = float(name[1:])
        except ValueError:
            pass
        else:
            return f_beta(c, beta, zero_division)
    raise KeyError(f"unknown metric {name!r}; known: {', '.join(METRICS)} or f<beta>")


def higher_is_better(name: str) -> bool:
    return METRICS[name][1] if name in METRICS else True


def pooled(counts: list[Counts], metrics=DEFAULT_METRICS, zero_division="nan") -> dict[str, float]:
    """Metrics of the summed counts ("micro", pooled over all points)."""
    total = sum(counts, Counts())
    return {m: metric_value(m, total, zero_division) for m in metrics}


def per_frame(counts: list[Counts], metrics=DEFAULT_METRICS, zero_division="nan") -> dict[str, dict]:
    """Per-scan metrics aggregated as mean, std (ddof=1) and the number of defined scans."""
    out = {}
    for m in metrics:
        vals = np.array([metric_value(m, c, zero_division) for c in counts], dtype=float)
        ok = vals[~np.isnan(vals)]
        out[m] = {
            "mean": float(ok.mean()) if ok.size else math.nan,
            "std": float(ok.std(ddof=1)) if ok.size > 1 else (0.0 if ok.size == 1 else math.nan),
            "n_defined": int(ok.size),
            "n_scans": int(vals.size),
        }
    return out


def f_of_means(mean_precision: float, mean_recall: float, beta: float = 1.0) -> float:
    """F-beta of the mean precision and mean recall (``f1_of_means``, the seed paper's per-frame
    F); NaN when either mean is undefined or both are 0 (zero division, see the module policy)."""
    try:
        p, r = float(mean_precision), float(mean_recall)
    except (TypeError, ValueError):
        return math.nan
    b2 = float(beta) ** 2
    den = b2 * p + r
    if math.isnan(den) or den == 0:
        return math.nan
    return (1 + b2) * p * r / den


def mean_f(counts: list[Counts], beta: float = 1.0, zero_division="nan") -> float:
    """Mean over scans of the per-frame F-beta (``mean_f1``); undefined scans are skipped."""
    return per_frame(counts, (f"f{beta:g}",), zero_division)[f"f{beta:g}"]["mean"]
