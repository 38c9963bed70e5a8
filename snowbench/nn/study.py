"""Studies through the harness's one evaluation path (imports no torch).

A study (``snowbench study liornet``, ``benchmarks/lisnownet_wads.py``, ...) trains weights and
scores them. Scoring goes through :func:`snowbench.run_benchmark` like every other number of
the project, so each figure comes with a run directory and its manifest:

- :func:`evaluate` runs filter specs (e.g. ``liornet`` with ``weights=`` a trained checkpoint)
  on one dataset spec, in this process, and returns the run directory;
- :func:`frame_counts` reads the per-scan confusion counts of a stored run back, per filter
  spec, in scan order, for tables in a paper's own format;
- :class:`ScanRange` (registered as the dataset ``scan-range``) is scans ``start`` to ``stop``
  of another registered dataset, for a study that trains on the first scans of a dataset and
  evaluates on the next ones.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from snowbench.dataset import Dataset, DatasetCard, DatasetError

__all__ = ["ScanRange", "register_scan_range", "evaluate", "filter_key", "frame_counts"]


class ScanRange(Dataset):
    """Scans ``start`` to ``stop`` (exclusive) of the registered dataset ``dataset``.

    Parameters
    ----------
    dataset : str
        Registry name of the dataset the scans come from (e.g. ``synthetic-default``).
    params : str
        Its parameters as a JSON object (default ``"{}"``), so that the spec stays hashable.
    start, stop : int
        The scan indices kept, ``start <= i < stop``; ``stop`` None = to the end.
    """

    card = DatasetCard(name="scan-range", title="a contiguous range of scans of another dataset",
                       notes="labels, sequences, protocol and scored view are those of the dataset it wraps")

    def __init__(self, dataset: str = "synthetic-default", params: str = "{}", start: int = 0, stop: int | None = None):
        self.dataset = dataset
        self.params = params
        self.start = start
        self.stop = stop
        import snowbench

        try:
            kw = json.loads(params) if isinstance(params, str) else dict(params)
        except json.JSONDecodeError as exc:
            raise DatasetError(f"scan-range: params must be a JSON object, got {params!r} ({exc})") from None
        self.base_ = snowbench.create_dataset(dataset, **kw)
        n = len(self.base_)
        end = n if stop is None else int(stop)
        if not 0 <= int(start) < end <= n:
            raise DatasetError(f"scan-range: scans {start}..{stop} do not fit dataset {dataset!r} of {n} scans")
        self.indices_ = range(int(start), end)

    def scan_ids(self) -> list[str]:
        ids = self.base_.scan_ids()
        return [ids[i] for i in self.indices_]

    def load(self, index: int):
        return self.base_.load(self.indices_[index])

    def sequence_of(self, index: int) -> str:
        return self.base_.sequence_of(self.indices_[index])

    def protocol(self) -> dict:
        return self.base_.protocol()

    def scored_view(self, scan, mask, score=None):
        return self.base_.scored_view(scan, mask, score)

    @property
    def has_labels(self) -> bool:
        return self.base_.has_labels

    def fingerprint(self) -> str:
        return f"{self.base_.fingerprint()}[{self.indices_.start}:{self.indices_.stop}]"


def register_scan_range() -> None:
    """Register :class:`ScanRange` as ``scan-range`` (once; a run in this process can then name it)."""
    from snowbench.registry import datasets

    if "scan-range" not in datasets:
        datasets.register("scan-range", ScanRange)


def evaluate(filters: Sequence, dataset, *, run_dir=None, runs_dir: str | Path = "runs", max_scans: int | None = None,
             command: str | None = None) -> Path:
    """Run ``filters`` (:class:`snowbench.FilterSpec`) on ``dataset`` (:class:`snowbench.DatasetSpec`) with
    :func:`snowbench.run_benchmark` in this process (no warm-up call, no stored arrays); returns the run directory."""
    from snowbench.runner import run_benchmark

    return run_benchmark(list(filters), [dataset], run_dir=run_dir, runs_dir=runs_dir, max_scans=max_scans,
                         keep_arrays=0, warmup=0, scores=False, command=command)


def filter_key(spec) -> str:
    """The key a run gives the filter spec ``spec`` (name and parameter hash, as in its manifest)."""
    return f"{spec.name}-{spec.build().params_hash()[:8]}"


def frame_counts(run_dir, specs: Sequence | None = None, dataset=None):
    """Per-scan confusion counts of a stored run (one dataset, or the dataset spec ``dataset`` of it), in scan order.

    Returns ``{filter key: [Counts, ...]}``, or with ``specs`` (filter specs of the run) one
    list per spec, in their order. Raises :class:`snowbench.errors.InputError` when a scan of
    the run failed (its record has an error): a table without it would not be the study's.
    """
    from snowbench.errors import InputError
    from snowbench.metrics import Counts
    from snowbench.results import COUNT_COLUMNS, load_run

    rec = load_run(run_dir).records
    if dataset is not None:
        rec = rec[rec["dataset_key"] == dataset.key]
    failed = rec[rec["error"].notna()] if "error" in rec else rec.iloc[:0]
    if len(failed):
        bad = failed.iloc[0]
        raise InputError(f"run {run_dir}: scan {bad['scan_id']} of {bad['filter_key']} failed: {bad['error']}")
    out: dict[str, list] = {}
    for key, g in rec.sort_values("scan_index", kind="stable").groupby("filter_key", sort=False):
        out[str(key)] = [Counts(*(int(v) for v in row)) for row in g[COUNT_COLUMNS].itertuples(index=False)]
    if specs is None:
        return out
    return [out[filter_key(s)] for s in specs]
