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
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from snowbench.errors import InputError, SnowbenchError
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
    "metric_from_counts",
    "removed_fraction",
    "removed_fraction_per_scan",
    "f_iso_precision",
    "metric_value",
    "pooled",
    "per_frame",
    "f_of_means",
    "mean_f",
    "Metric",
    "METRICS",
    "PLACES",
    "DEFAULT_PLACES",
    "metric",
    "register_metric",
    "unregister_metric",
    "default_metrics",
    "metrics_in",
    "MetricError",
    "UnknownMetricError",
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
        raise InputError(f"mask shape {pred.shape} does not match label shape {lab.shape}")
    pos = lab == SNOW
    neg = lab == NOT_SNOW
    tp = int(np.count_nonzero(pred & pos))
    fp = int(np.count_nonzero(pred & neg))
    return Counts(
        tp=tp, fp=fp, fn=int(np.count_nonzero(pos)) - tp, tn=int(np.count_nonzero(neg)) - fp,
        ignored=int(np.count_nonzero(lab == IGNORED)),
    )


#: Where a count metric can appear; a :class:`Metric` lists its places in ``shown_in``.
#: Every registered metric is in every summary (``summary.csv``) whatever its places.
PLACES = {
    "table": "default columns of the `run`/`show` tables and of the report's per-frame table",
    "report": "the report's pooled table, with bootstrap confidence intervals",
    "compare": "`snowbench compare` drift checks, within the metric's tolerance",
    "headline": "the report's per-scan figure and paired differences, the sweep's frontier columns",
    "objective": "accepted as `snowbench sweep --objective`",
}
#: The places :func:`register_metric` gives a metric unless told otherwise.
DEFAULT_PLACES = ("table", "report", "compare", "headline", "objective")


@dataclass(frozen=True)
class Metric:
    """One entry of the metric table: a count metric is its formula and how tables print it.

    Attributes
    ----------
    name : str
        Canonical name, as in ``summary.csv`` column names (``precision``, ``f1``).
    label : str
        Column header of tables and reports (``Precision``, ``F1``).
    higher_is_better : bool
        Direction for "best per column", ``--sort`` and sweep objectives.
    counts : callable
        ``(tp, fp, fn, tn) -> (numerator, denominator)``; works on numbers and numpy arrays.
    aliases : tuple of str
        Other names accepted on the command line (``p`` for precision).
    digits : int
        Decimals printed.
    per_frame : str
        What the per-frame view of a table prints: ``"mean ± std"`` over scans, or ``"mean"``
        only (IoU, as the seed paper's table). F-scores (``f<beta>``) always print F of the
        mean precision and mean recall (:func:`f_of_means`), whatever this says.
    shown_in : tuple of str
        Places of :data:`PLACES` the metric appears in by default.
    tolerance : float
        Absolute tolerance of ``snowbench compare`` on the pooled value (non-deterministic
        filters; deterministic ones are checked on exact counts).
    """

    name: str
    label: str
    higher_is_better: bool
    counts: Callable
    aliases: tuple[str, ...] = ()
    digits: int = 3
    per_frame: str = "mean ± std"
    shown_in: tuple[str, ...] = ()
    tolerance: float = 0.01

    @property
    def is_f(self) -> bool:
        return self.name.startswith("f") and self.name[1:].replace(".", "", 1).isdigit()

    @property
    def beta(self) -> float | None:
        return float(self.name[1:]) if self.is_f else None


class MetricError(SnowbenchError, ValueError):
    """A metric name that is unknown, or a table entry that cannot be registered."""


def _fpr_counts(tp, fp, fn, tn):
    if tn is None:
        raise MetricError("fpr needs tn counts")
    return fp, fp + tn


def _f_beta_counts(beta: float) -> Callable:
    # F-beta = (1+β²)·P·R / (β²·P + R), from counts as (1+β²)·tp / ((1+β²)·tp + β²·fn + fp):
    # identical where P and R are defined, and what scikit-learn computes.
    b2 = beta * beta
    return lambda tp, fp, fn, tn: ((1 + b2) * tp, (1 + b2) * tp + b2 * fn + fp)


_SHOWN = ("table", "report", "compare")
#: The metric table, by canonical name, in the order of summary columns and table columns.
#: Every entry is in every summary; F-beta for any other beta comes from :func:`metric`.
#: Add a count metric with :func:`register_metric`, not by editing other modules.
METRICS: dict[str, Metric] = {m.name: m for m in (
    Metric("precision", "Precision", True, lambda tp, fp, fn, tn: (tp, tp + fp), ("p",), shown_in=(*_SHOWN, "headline")),
    Metric("recall", "Recall", True, lambda tp, fp, fn, tn: (tp, tp + fn), ("r",), shown_in=(*_SHOWN, "headline")),
    Metric("f1", "F1", True, _f_beta_counts(1.0), shown_in=(*_SHOWN, "headline", "objective")),
    Metric("f3", "F3", True, _f_beta_counts(3.0), shown_in=(*_SHOWN, "objective")),
    Metric("f5", "F5", True, _f_beta_counts(5.0), shown_in=(*_SHOWN, "objective")),
    # Jaccard index of the snow class; per frame the mean, as the seed paper's IoU column
    Metric("iou", "IoU", True, lambda tp, fp, fn, tn: (tp, tp + fp + fn), ("jaccard",), per_frame="mean",
           shown_in=(*_SHOWN, "headline", "objective")),
    Metric("fpr", "FPR", False, _fpr_counts, shown_in=("report",)),
    Metric("fnr", "FNR", False, lambda tp, fp, fn, tn: (fn, fn + tp)),
)}

#: Names a metric may not take: the run columns of tables (:data:`snowbench.tables.RUN_COLUMNS`
#: and their aliases) and the summary's own columns.
_RESERVED = {"ms", "hz", "removed", "latency", "removed_fraction", "rf", "objective"}


def register_metric(name: str, label: str, counts: Callable, *, higher_is_better: bool = True,
                    aliases: tuple[str, ...] = (), digits: int = 3, per_frame: str = "mean ± std",
                    shown_in: tuple[str, ...] | None = None, tolerance: float = 0.01) -> Metric:
    """Add a count metric to :data:`METRICS`; the one step that makes it appear everywhere.

    From then on, in this process, it is in every summary (``summary.csv``: ``<name>_pooled``,
    the per-frame mean, std and number of defined scans), accepted by ``--metrics``, ``--sort``
    and ``--tol``, and shown in the places ``shown_in`` names (see :data:`PLACES`; default
    :data:`DEFAULT_PLACES`, without ``"objective"`` for a metric where lower is better).
    ``counts(tp, fp, fn, tn)`` returns ``(numerator, denominator)`` and must work on numbers
    and numpy arrays alike; a denominator of 0 makes the value undefined (NaN). The other
    arguments are the :class:`Metric` fields. Returns the new entry; :class:`MetricError`
    when the name or an alias is taken or an argument is invalid.
    """
    name = str(name).strip().lower()
    aliases = tuple(str(a).strip().lower() for a in aliases)
    taken = set(METRICS) | {a for m in METRICS.values() for a in m.aliases} | _RESERVED
    for n in (name, *aliases):
        if not n or not n.replace("_", "").replace(".", "").isalnum():
            raise MetricError(f"metric name {n!r}: use letters, digits, '_' and '.'")
        if n in taken or n.startswith("mean_"):
            raise MetricError(f"metric name {n!r} is taken (known: {', '.join(METRICS)}; reserved: mean_*, "
                              f"{', '.join(sorted(_RESERVED))})")
    if shown_in is None:
        shown_in = tuple(p for p in DEFAULT_PLACES if higher_is_better or p != "objective")
    bad = [p for p in shown_in if p not in PLACES]
    if bad:
        raise MetricError(f"metric {name!r}: unknown place(s) {', '.join(bad)}; places: {', '.join(PLACES)}")
    if "objective" in shown_in and not higher_is_better:
        raise MetricError(f"metric {name!r}: a sweep objective is maximised; {name} is lower-is-better")
    if per_frame not in ("mean ± std", "mean"):
        raise MetricError(f"metric {name!r}: per_frame must be 'mean ± std' or 'mean', got {per_frame!r}")
    if not callable(counts):
        raise MetricError(f"metric {name!r}: counts must be a function (tp, fp, fn, tn) -> (numerator, denominator)")
    try:
        num, den = counts(1, 1, 1, 1)
        float(num), float(den)
    except Exception as exc:  # noqa: BLE001 - any failure of the formula is the entry's fault
        raise MetricError(f"metric {name!r}: counts(1, 1, 1, 1) must return (numerator, denominator): {exc}") from None
    m = Metric(name, str(label), bool(higher_is_better), counts, aliases, int(digits), per_frame, tuple(shown_in),
               float(tolerance))
    METRICS[name] = m
    return m


def unregister_metric(name: str) -> Metric:
    """Remove a metric added by :func:`register_metric` (KeyError for an unknown name)."""
    return METRICS.pop(str(name).strip().lower())


def default_metrics() -> tuple[str, ...]:
    """Names of every metric of :data:`METRICS`, in table order: what every summary holds."""
    return tuple(METRICS)


def metrics_in(place: str) -> tuple[str, ...]:
    """Names of the metrics shown in ``place`` (a key of :data:`PLACES`), in table order."""
    if place not in PLACES:
        raise MetricError(f"unknown place {place!r}; places: {', '.join(PLACES)}")
    return tuple(n for n, m in METRICS.items() if place in m.shown_in)


def metric(name: str) -> Metric:
    """The table entry of ``name`` (canonical name, alias, or ``f<beta>`` for any beta >= 0:
    ``f2``, ``f0.5``); :class:`MetricError` (a KeyError too) naming the known metrics otherwise."""
    key = str(name).strip().lower()
    if key in METRICS:
        return METRICS[key]
    for m in METRICS.values():
        if key in m.aliases:
            return m
    if key.startswith("f"):
        try:
            beta = float(key[1:])
        except ValueError:
            beta = math.nan
        if beta >= 0 and math.isfinite(beta):
            return Metric(f"f{beta:g}", f"F{beta:g}", True, _f_beta_counts(beta),
                          shown_in=("objective",) if beta > 0 else ())
    raise UnknownMetricError(f"unknown metric {name!r}; known: {', '.join(default_metrics())} or f<beta>")


class UnknownMetricError(MetricError, KeyError):
    """A metric name :func:`metric` does not know (a KeyError, as a failed table lookup)."""

    def __str__(self) -> str:  # the message, not KeyError's quoted repr
        return str(self.args[0]) if self.args else ""


def _num_den(name: str, tp, fp, fn, tn):
    """(numerator, denominator) of metric ``name``, from the metric table (the one place each
    formula is written); works on Python numbers and on numpy arrays alike (the scalar and
    vectorised forms below share it, so the two cannot drift apart)."""
    return metric(name).counts(tp, fp, fn, tn)


def _ratio(num: float, den: float, zero_division) -> float:
    if den == 0:
        return math.nan if zero_division == "nan" else float(zero_division)
    return num / den


def _scalar(name: str, c: Counts, zero_division) -> float:
    return _ratio(*_num_den(name, c.tp, c.fp, c.fn, c.tn), zero_division)


def precision(c: Counts, zero_division="nan") -> float:
    return _scalar("precision", c, zero_division)


def recall(c: Counts, zero_division="nan") -> float:
    return _scalar("recall", c, zero_division)


def f_beta(c: Counts, beta: float = 1.0, zero_division="nan") -> float:
    """F-beta of counts (see :func:`_num_den` for the formula)."""
    return _scalar(f"f{float(beta)!r}", c, zero_division)


def iou(c: Counts, zero_division="nan") -> float:
    """Jaccard index of the snow class, tp / (tp + fp + fn)."""
    return _scalar("iou", c, zero_division)


def fpr(c: Counts, zero_division="nan") -> float:
    return _scalar("fpr", c, zero_division)


def fnr(c: Counts, zero_division="nan") -> float:
    return _scalar("fnr", c, zero_division)


def metric_from_counts(name: str, tp, fp, fn, tn=None) -> np.ndarray:
    """Vectorised metric ``name`` of count arrays (any shape, broadcast), NaN where the
    denominator is 0 — the same formulas as the scalar functions, so thousands of bootstrap
    resamples or every threshold of a PR curve cost one numpy expression."""
    tp = np.asarray(tp, dtype=np.float64)
    fp = np.asarray(fp, dtype=np.float64)
    fn = np.asarray(fn, dtype=np.float64)
    tn = None if tn is None else np.asarray(tn, dtype=np.float64)
    num, den = _num_den(name, tp, fp, fn, tn)
    num, den = np.broadcast_arrays(np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def removed_fraction(n_pred_snow, n_points) -> float:
    """Share of all points a filter flagged, pooled over scans (0 for no points at all)."""
    return float(n_pred_snow / max(float(n_points), 1.0))


def removed_fraction_per_scan(n_pred_snow, n_points) -> np.ndarray:
    """(S,) per-scan removed fraction, NaN for a scan without points."""
    n_pred = np.asarray(n_pred_snow, dtype=np.float64)
    n = np.asarray(n_points, dtype=np.float64)
    return np.where(n > 0, n_pred / np.where(n > 0, n, 1.0), np.nan)


def f_iso_precision(f: float, recall, beta: float = 1.0) -> np.ndarray:
    """Precision at which F-beta equals ``f`` for each ``recall`` (NaN where none exists):
    F = (1+β²)PR/(β²P+R) solved for P = F·R / ((1+β²)R − β²F); for iso-F curves."""
    r = np.asarray(recall, dtype=np.float64)
    b2 = float(beta) ** 2
    den = (1 + b2) * r - b2 * f
    return np.where(den > 0, f * r / np.where(den > 0, den, 1.0), np.nan)


def metric_value(name: str, c: Counts, zero_division="nan") -> float:
    """Metric ``name`` of counts ``c``; ``f<beta>`` works for any beta (``f2``, ``f0.5``)."""
    return _scalar(name, c, zero_division)


def pooled(counts: list[Counts], metrics=None, zero_division="nan") -> dict[str, float]:
    """Metrics of the summed counts ("micro", pooled over all points); ``metrics`` defaults to
    every metric of the table (:func:`default_metrics`)."""
    metrics = default_metrics() if metrics is None else metrics
    total = sum(counts, Counts())
    return {m: metric_value(m, total, zero_division) for m in metrics}


def per_frame(counts: list[Counts], metrics=None, zero_division="nan") -> dict[str, dict]:
    """Per-scan metrics aggregated as mean, std (ddof=1) and the number of defined scans
    (``metrics`` defaults to :func:`default_metrics`)."""
    metrics = default_metrics() if metrics is None else metrics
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
