"""Evaluation: what is measured on every scan of a work unit, as a list of measures.

After the timed call, the runner hands each scan's outcome (a :class:`ScanOutcome`: the scan, the
filter's mask and score, the dataset protocol's scored view and the scan's record) to every
entry of :data:`MEASURES`, in order. A measure writes into the scan's record (``record``), into
the unit's :class:`~snowbench.executors.UnitResult` (range-bin rows, kept arrays) or into the
unit's ``state`` (a dict per unit), and may have a ``finish`` step run once at the end of the
unit (the score sample is cut to its final size there). A new per-scan measure is one :class:`Measure`
entry (:func:`register_measure`); where its output is stored is the store's business
(:mod:`snowbench.store`): record fields need a column in
:data:`~snowbench.results.RECORD_COLUMNS`, unit-level outputs a field of ``UnitResult``.

Confusion counts of the scan and of every 3-D range bin come from one ``np.bincount`` over
(range bin, label class, prediction) per scan (:func:`binned_counts`), which gives exactly the
counts of :func:`snowbench.metrics.confusion_counts` on the whole view and on each bin's subset.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from snowbench import columnar as _columnar
from snowbench.columnar import SCORE_SAMPLE_TOTAL, bottom_k, point_keys
from snowbench.errors import ConfigError, InputError
from snowbench.results import RANGE_BINS
from snowbench.scan import IGNORED, NOT_SNOW, SNOW

__all__ = ["ScanOutcome", "Measure", "MEASURES", "register_measure", "measure_scan", "finish_unit",
           "binned_counts", "range_bin_rows", "SCORE_SAMPLE_TOTAL"]


# Upper edges of the first bins; the last bin is [40, inf): a point at inf or NaN range, or at a
# negative one, is in no bin (it still counts in the scan's totals).
_EDGES = np.array([hi for _, hi, _ in RANGE_BINS[:-1]], dtype=np.float64)
_N_BINS = len(RANGE_BINS)
_NO_BIN = _N_BINS            # slot of the points outside every bin
_CLASSES = 4                 # label class: 0 snow, 1 not snow, 2 ignored, 3 any other value


class ProtocolShapeError(InputError, ValueError):
    """A scored view whose mask and labels differ in length."""


@dataclass(frozen=True)
class BinnedCounts:
    """Counts per (bin, label class, prediction): ``table[b, c, p]``; bin ``_N_BINS`` holds the
    points in no range bin."""

    table: np.ndarray  # (_N_BINS + 1, _CLASSES, 2) int64
    labelled: bool

    def counts(self, rows: slice | int) -> dict:
        t = self.table[rows]
        t = t.reshape(-1, _CLASSES, 2).sum(axis=0)
        tp, fp = int(t[0, 1]), int(t[1, 1])
        return {"tp": tp, "fp": fp, "fn": int(t[0].sum()) - tp, "tn": int(t[1].sum()) - fp, "ignored": int(t[2].sum())}

    def n_points(self, rows: slice | int) -> int:
        return int(self.table[rows].sum())

    def n_pred(self, rows: slice | int) -> int:
        return int(self.table[rows][..., 1].sum())


def binned_counts(pred: np.ndarray, label: np.ndarray | None, range_m: np.ndarray) -> BinnedCounts:
    """The counts of (3-D range bin of :data:`~snowbench.results.RANGE_BINS`, label class,
    prediction) over the scored elements: in one numba pass (:mod:`snowbench._evaluate_kernels`)
    when this process has imported numba already (every run with a numba filter), else with
    numpy (:func:`_binned_counts_numpy`); both give the same table."""
    pred = np.asarray(pred, dtype=bool)
    rng = np.asarray(range_m)
    if label is not None and np.shape(label) != pred.shape:
        raise ProtocolShapeError(f"mask shape {pred.shape} does not match label shape {np.shape(label)}")
    if rng.shape != pred.shape:
        raise ProtocolShapeError(f"range shape {rng.shape} does not match mask shape {pred.shape}")
    if not _kernels_loaded():
        return _binned_counts_numpy(pred, label, rng)
    from snowbench._evaluate_kernels import binned_table

    lab = np.zeros(1, np.int8) if label is None else np.asarray(label)
    if lab.dtype.kind not in "iub":  # a float label array (NaN never equals a class)
        lab = lab.astype(np.float64)
    table = np.zeros((_N_BINS + 1, _CLASSES, 2), dtype=np.int64)
    # NaN, negative and infinite ranges go to the last slot (_NO_BIN)
    binned_table(pred.ravel(), lab.ravel(), label is not None, rng.ravel(), _EDGES, SNOW, NOT_SNOW, IGNORED, table)
    return BinnedCounts(table, label is not None)


def _binned_counts_numpy(pred: np.ndarray, label: np.ndarray | None, rng: np.ndarray) -> BinnedCounts:
    """:func:`binned_counts` with numpy alone (a ``searchsorted``, the label classes, one
    ``bincount``): the same table, for processes that have not imported numba."""
    bins = np.searchsorted(_EDGES, rng, side="right")
    bins[~((rng >= 0.0) & (rng < np.inf))] = _NO_BIN  # NaN, negative and infinite ranges
    cls = np.full(pred.shape, 3, dtype=np.intp)
    if label is not None:
        lab = np.asarray(label)
        cls[lab == SNOW] = 0
        cls[lab == NOT_SNOW] = 1
        cls[lab == IGNORED] = 2
    key = (bins * _CLASSES + cls) * 2 + pred
    table = np.bincount(key.ravel(), minlength=(_N_BINS + 1) * _CLASSES * 2).reshape(_N_BINS + 1, _CLASSES, 2)
    return BinnedCounts(table, label is not None)


def range_bin_rows(bc: BinnedCounts) -> list[dict]:
    """One row per range bin: ``bin``, ``n_points``, ``n_pred_snow`` and, when labelled, the
    confusion counts of the points in that bin."""
    rows = []
    for b, (_, _, name) in enumerate(RANGE_BINS):
        row = {"bin": name, "n_points": bc.n_points(b), "n_pred_snow": bc.n_pred(b)}
        if bc.labelled:
            row.update(bc.counts(b))
        rows.append(row)
    return rows


@dataclass
class ScanOutcome:
    """One scan of a unit after its timed call: what every measure reads."""

    unit: Any              # the WorkUnit (filter_key, dataset_key, keep_arrays, ...)
    index: int             # scan index in the dataset
    scan: Any              # the Scan
    mask: np.ndarray       # (N,) bool, the filter's decision per point
    score: np.ndarray | None
    view: Any              # the dataset protocol's ScoredView
    record: dict = field(default_factory=dict)

    @cached_property
    def binned(self) -> BinnedCounts:
        """The scan's counts per range bin, computed once for every measure that needs them."""
        return binned_counts(self.view.pred, self.view.label, self.view.range_m)


@dataclass(frozen=True)
class Measure:
    """One per-scan measure: ``scan(outcome, result, state)`` after every scan of a unit,
    ``finish(result, state)`` once at the end of the unit (None: nothing to finish)."""

    name: str
    scan: Callable[[ScanOutcome, Any, dict], None]
    finish: Callable[[Any, dict], None] | None = None


def _counts(o: ScanOutcome, res, state: dict) -> None:
    o.record["n_pred_snow"] = int(np.count_nonzero(o.mask))
    if o.view.label is not None:
        o.record.update(o.binned.counts(slice(None)))
        o.record["n_label_snow"] = int(o.binned.table[:, 0, :].sum())


def _range_bins(o: ScanOutcome, res, state: dict) -> None:
    u = o.unit
    for row in range_bin_rows(o.binned):
        row.update(filter_key=u.filter_key, dataset_key=u.dataset_key, scan_index=o.index)
        res.range_bins.append(row)


def _kept_arrays(o: ScanOutcome, res, state: dict) -> None:
    if o.index not in o.unit.keep_arrays:
        return
    entry = {"mask_packed": np.packbits(o.mask), "n": np.int64(len(o.mask))}
    if o.score is not None:
        entry["score"] = o.score.astype(np.float32)
    res.arrays[o.index] = entry
    scene = {"xyz": np.asarray(o.scan.xyz), "range": o.scan.range}
    if o.scan.label is not None:
        scene["label"] = np.asarray(o.scan.label)
    res.scene[o.index] = scene


def _score_sample(o: ScanOutcome, res, state: dict) -> None:
    """Add the scan's scored points whose keys (:mod:`snowbench.columnar`) are below the unit's
    threshold to its candidates; when more than twice SCORE_SAMPLE_TOTAL are held, keep the
    SCORE_SAMPLE_TOTAL smallest and make the largest of them the threshold. A point of the final
    sample is never dropped (its key is below every threshold), so the unit's sample is exact.

    In a process that has imported numba already (as for :func:`binned_counts`), the candidates
    live in one set of growing columns (:class:`_Candidates`, numba kernels of
    :mod:`snowbench._evaluate_kernels`); otherwise in a list of per-scan chunks cut with
    :func:`~snowbench.columnar.bottom_k`. Both keep the same rows in the same order."""
    view = o.view
    if view.score is None or view.label is None:
        return
    if "candidates" in state or ("score_sample" not in state and _kernels_loaded()):
        cand = state.get("candidates")
        if cand is None:
            cand = state["candidates"] = _Candidates()
        cand.add(np.asarray(view.label), np.asarray(view.score), o.unit.filter_key, o.scan.source_id, o.index)
        return
    label = view.label
    scored = np.flatnonzero(label >= 0)
    state["n_scored"] = state.get("n_scored", 0) + int(scored.size)
    keys = point_keys(o.unit.filter_key, o.scan.source_id, scored.size)
    chunks = state.setdefault("score_sample", [])
    threshold = state.get("score_threshold", np.inf)
    if threshold < np.inf:
        below = keys < threshold
        scored, keys = scored[below], keys[below]
    chunks.append({"score": view.score[scored], "label": label[scored],
                   "scan_index": np.full(scored.size, o.index, np.int32), "key": keys})
    state["n_held"] = state.get("n_held", 0) + int(scored.size)
    k = _columnar.SCORE_SAMPLE_TOTAL  # read at call time (a test may set a smaller total)
    if state["n_held"] > 2 * k:
        kept = bottom_k(chunks, k)
        chunks[:] = [kept]
        state["n_held"], state["score_threshold"] = k, float(kept["key"].max())


def _kernels_loaded() -> bool:
    """True when this process has imported numba (numba's start-up, about 1 s, is not worth it
    for the measures alone)."""
    return "numba" in sys.modules


def _finish_score_sample(res, state: dict) -> None:
    if "candidates" in state:
        res.score_sample = state.pop("candidates").sample()
        return
    chunks = state.get("score_sample")
    if chunks is not None:
        res.score_sample = {**bottom_k(chunks, _columnar.SCORE_SAMPLE_TOTAL), "n_scored": np.int64(state["n_scored"])}


class _Candidates:
    """A unit's score-sample candidates as one set of columns (the SAMPLE_COLUMNS) that grow
    as scans are added: the numba path of :func:`_score_sample`. Per WADS frame it saves the
    ``flatnonzero``, comparison, gathers and chunk joins of the numpy path: the 12 wads-mini
    frames as one unit (random scores, two cuts) took 33-39 ms here against 48-55 ms there, in
    interleaved rounds on the 2-core AMD EPYC VM; a third of what is left is drawing the keys."""

    def __init__(self) -> None:
        self.cols = {name: np.empty(0, dt) for name, dt in _columnar.SAMPLE_COLUMNS.items()}
        self.n = 0               # rows held
        self.n_scored = 0        # scored points seen
        self.threshold = np.inf  # keys at or above it cannot be in the sample
        self.keys = np.empty(0, np.float64)  # scratch: one scan's keys

    def _room(self, rows: int) -> None:
        if len(self.cols["key"]) < rows:  # grow by half at least, keeping the held rows
            size = max(rows, len(self.cols["key"]) * 3 // 2)
            for name, a in self.cols.items():
                b = np.empty(size, a.dtype)
                b[:self.n] = a[:self.n]
                self.cols[name] = b

    def add(self, label: np.ndarray, score: np.ndarray, filter_key: str, scan_id: str, index: int) -> None:
        from snowbench._evaluate_kernels import append_below

        n_scored = int(np.count_nonzero(label >= 0))
        self.n_scored += n_scored
        if len(self.keys) < n_scored:
            self.keys = np.empty(n_scored, np.float64)
        keys = point_keys(filter_key, scan_id, n_scored, out=self.keys)
        self._room(self.n + n_scored)
        c = self.cols
        self.n = append_below(label.ravel(), score.ravel(), keys, self.threshold, np.int32(index),
                              c["score"], c["label"], c["scan_index"], c["key"], self.n)
        k = _columnar.SCORE_SAMPLE_TOTAL  # read at call time (a test may set a smaller total)
        if self.n > 2 * k:
            self.threshold = float(self._cut(k))

    def _cut(self, k: int):
        """Keep the rows with the k smallest keys, in their order (bottom_k's rule, ties included);
        returns the k-th smallest key, the largest one kept."""
        from snowbench._evaluate_kernels import keep_at_most

        c, n = self.cols, self.n
        kth = np.partition(c["key"][:n], k - 1)[k - 1]
        if np.count_nonzero(c["key"][:n] <= kth) <= k:
            self.n = keep_at_most(kth, n, c["score"], c["label"], c["scan_index"], c["key"])
            return kth
        kept = bottom_k([{name: a[:n] for name, a in c.items()}], k)  # keys tie at the k-th value
        for name, a in c.items():
            a[:k] = kept[name]
        self.n = k
        return kth

    def sample(self) -> dict:
        """The unit's sample: the SAMPLE_COLUMNS of its k smallest keys, and ``n_scored``."""
        k = _columnar.SCORE_SAMPLE_TOTAL
        if self.n > k:
            self._cut(k)
        return {**{name: a[:self.n].copy() for name, a in self.cols.items()}, "n_scored": np.int64(self.n_scored)}


#: The per-scan measures, run in this order after every timed call.
MEASURES: list[Measure] = [
    Measure("counts", _counts),
    Measure("range_bins", _range_bins),
    Measure("kept_arrays", _kept_arrays),
    Measure("score_sample", _score_sample, _finish_score_sample),
]


def register_measure(measure: Measure) -> Measure:
    """Append ``measure`` to :data:`MEASURES` of this process (ConfigError when its name is
    taken). Worker processes (the process and Dask executors) build their own list when they
    import this module: they run the measure only if the registering module is imported there
    too (a filter's own module is, when the unit builds the filter before its first scan)."""
    if any(m.name == measure.name for m in MEASURES):
        raise ConfigError(f"per-scan measure {measure.name!r} is already registered")
    MEASURES.append(measure)
    return measure


def measure_scan(outcome: ScanOutcome, res, state: dict, measures: list[Measure] | None = None) -> None:
    """Run every measure on one scan's outcome."""
    for m in MEASURES if measures is None else measures:
        m.scan(outcome, res, state)


def finish_unit(res, state: dict, measures: list[Measure] | None = None) -> None:
    """Run the ``finish`` step of every measure that has one, once per unit."""
    for m in MEASURES if measures is None else measures:
        if m.finish is not None:
            m.finish(res, state)
