"""Gather one or more stored runs into a comparison: methods, per-scan counts, summaries.

A *method* is one filter configuration in one run. Methods from several runs are compared
side by side; a filter key that appears in two runs becomes two methods, labelled with the
run id. Every number is read from the runs (``records.csv`` and friends); nothing reruns a
filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from snowbench.errors import SnowbenchError
from snowbench.metrics import metrics_in
from snowbench.report.stats import (
    DEFAULT_RESAMPLES,
    DEFAULT_SEED,
    bootstrap_metric,
)

__all__ = ["Method", "Comparison", "load_comparison", "ReportError"]



class ReportError(SnowbenchError, ValueError):
    """A run cannot be reported or compared (missing files, inconsistent runs)."""


@dataclass
class Method:
    id: str            # unique key inside the comparison ("<run_id>/<filter_key>")
    label: str         # what tables and plots print
    run: object        # snowbench.results.RunResult
    filter_key: str
    filter: str
    meta: dict         # manifest["filters"][filter_key]

    @property
    def run_id(self) -> str:
        return self.run.manifest.get("run_id", Path(self.run.path).name)

    @property
    def machine_id(self) -> str:
        return str(self.run.manifest.get("machine", {}).get("machine_id", "?"))

    @property
    def card(self) -> dict:
        return self.meta.get("card", {}) or {}

    @property
    def deterministic(self) -> bool:
        return bool(self.card.get("deterministic", True))


@dataclass
class Comparison:
    runs: list
    methods: dict[str, Method]
    records: object                     # DataFrame of all runs, with a "method" column
    datasets: dict[str, dict]           # dataset_key -> manifest entry (first run that has it)
    warnings: list[str] = field(default_factory=list)

    def dataset_records(self, dkey: str):
        return self.records[self.records["dataset_key"] == dkey]

    def labelled(self, dkey: str) -> bool:
        meta = self.datasets.get(dkey, {})
        if "has_labels" in meta:
            return bool(meta["has_labels"])
        g = self.dataset_records(dkey)
        return bool(len(g)) and bool(g["tp"].notna().all())

    def machines(self, dkey: str) -> set[str]:
        ids = self.dataset_records(dkey)["method"].unique()
        return {self.methods[m].machine_id for m in ids}

    def timings_comparable(self, dkey: str) -> bool:
        return len(self.machines(dkey)) <= 1

    def counts(self, dkey: str, method: str):
        """Per-scan counts of ``method`` on ``dkey`` (ok scans only), indexed by scan_index."""
        g = self.dataset_records(dkey)
        g = g[(g["method"] == method) & (g["status"] == "ok")]
        cols = ["tp", "fp", "fn", "tn", "n_points", "n_pred_snow", "latency_ms"] + (["scan_id"] if "scan_id" in g else [])
        return g.set_index("scan_index").sort_index()[cols]

    def summary(self, dkey: str, level: float = 0.95, n_resamples: int = DEFAULT_RESAMPLES,
                seed: int = DEFAULT_SEED):
        """Summary rows (one per method) with bootstrap CIs of pooled metrics.

        Built on :func:`snowbench.results.summarize` (same definitions as the run's
        summary.csv: ``f<b>_of_means``, ``mean_f<b>``), plus ``<m>_ci_lo``/``<m>_ci_hi``, error
        counts and the in-sample columns of each method's run (``in_sample_marker``,
        ``in_sample_scans``, ``in_sample_kind``, ``in_sample_detail``; :mod:`snowbench.seen`).
        """
        import pandas as pd

        from snowbench.results import in_sample_columns, summarize

        g = self.dataset_records(dkey).copy()
        g["filter_key"] = g["method"]  # summarize groups by filter_key; methods are unique
        summ = summarize(g)
        if not len(summ):
            return summ
        summ = summ.rename(columns={"filter_key": "method"})
        summ["label"] = [self.methods[m].label for m in summ["method"]]
        summ["run_id"] = [self.methods[m].run_id for m in summ["method"]]
        summ["machine_id"] = [self.methods[m].machine_id for m in summ["method"]]
        errs = g[g["status"] != "ok"].groupby("method").size()
        summ["n_errors"] = [int(errs.get(m, 0)) for m in summ["method"]]
        cols = [in_sample_columns(self.methods[m].run.manifest.get("in_sample", {}), self.methods[m].filter_key, dkey)
                for m in summ["method"]]
        for k in ("in_sample_marker", "in_sample_scans", "in_sample_kind", "in_sample_detail"):
            summ[k] = [c[k] for c in cols]
        labelled = self.labelled(dkey)
        for m in metrics_in("report"):  # the pooled metrics of the report get bootstrap CIs
            lo, hi = [], []
            for meth in summ["method"]:
                c = self.counts(dkey, meth)
                if not labelled or not len(c) or c["tp"].isna().any():
                    lo.append(math.nan)
                    hi.append(math.nan)
                    continue
                ci = bootstrap_metric(m, c, level=level, n_resamples=n_resamples, seed=seed)
                lo.append(ci.lo)
                hi.append(ci.hi)
            summ[f"{m}_ci_lo"] = lo
            summ[f"{m}_ci_hi"] = hi
        return pd.DataFrame(summ).reset_index(drop=True)


def _label_methods(entries: list[tuple[object, str, dict]], dsets: list[set] | None = None,
                   run_numbers: dict | None = None) -> list[str]:
    """Readable labels: the card title and every parameter that differs from the filter's
    default (:func:`snowbench.tables.filter_label`, weight files by name); where two methods
    that share a dataset would still print the same label, the parameters that differ between
    them, then the run's number in the report's Runs table (``[run 2]``)."""
    from snowbench.tables import filter_label

    dsets = dsets or [set() for _ in entries]

    def clash(i: int, j: int) -> bool:
        return not dsets[i] or not dsets[j] or bool(dsets[i] & dsets[j])

    titles = [(m.get("card", {}) or {}).get("title") or m.get("name") or fk for _, fk, m in entries]
    labels = [filter_label(m, m.get("name") or fk, title=t) for (_, fk, m), t in zip(entries, titles, strict=True)]
    base = list(labels)
    for i in range(len(entries)):
        same = [j for j in range(len(entries)) if base[j] == base[i] and clash(i, j)]
        if len(same) < 2:
            continue
        params = [entries[j][2].get("params", {}) or {} for j in same]
        keys = sorted({k for p in params for k in p})
        differing = [k for k in keys if len({repr(p.get(k)) for p in params}) > 1]
        if differing:
            p = entries[i][2].get("params", {}) or {}
            labels[i] = f"{titles[i]} (" + ", ".join(f"{k}={p.get(k)!r}" for k in differing) + ")"
    final = list(labels)
    for i in range(len(entries)):
        if any(j != i and labels[j] == labels[i] and clash(i, j) for j in range(len(entries))):
            run = entries[i][0]
            n = (run_numbers or {}).get(id(run))
            final[i] = f"{labels[i]} [run {n}]" if n else f"{labels[i]} [{run.manifest.get('run_id', Path(run.path).name)}]"
    return final


def load_comparison(run_refs, runs_dir=None) -> Comparison:
    """Open runs (directories or run ids) and merge their records."""
    import pandas as pd

    runs = _open_runs(run_refs, runs_dir)
    entries, dsets, frames, warnings, datasets = [], [], [], [], {}
    for run in runs:
        man = run.manifest
        rid = man.get("run_id", Path(run.path).name)
        if man.get("status") != "complete":
            warnings.append(f"run {rid} is {man.get('status', 'of unknown status')}: some work units are missing")
        try:
            rec = run.records
        except FileNotFoundError as exc:
            raise ReportError(str(exc)) from None
        for fk in rec["filter_key"].dropna().unique():
            meta = (man.get("filters", {}) or {}).get(fk, {"name": fk})
            entries.append((run, fk, meta))
            dsets.append(set(rec.loc[rec["filter_key"] == fk, "dataset_key"].dropna()))
        rec = rec.copy()
        rec["method"] = rid + "/" + rec["filter_key"].astype(str)
        frames.append(rec)
        _merge_datasets(datasets, man, warnings)
    labels = _label_methods(entries, dsets, {id(r): i + 1 for i, r in enumerate(runs)})
    methods = {}
    for (run, fk, meta), lab in zip(entries, labels, strict=True):
        rid = run.manifest.get("run_id", Path(run.path).name)
        methods[f"{rid}/{fk}"] = Method(f"{rid}/{fk}", lab, run, fk, meta.get("name", fk), meta)
    records = pd.concat(frames, ignore_index=True)
    return Comparison(runs, methods, records, datasets, warnings)


def _open_runs(run_refs, runs_dir=None) -> list:
    """The stored runs of ``run_refs``; a missing or unreadable one is a ReportError."""
    from snowbench import results as R

    runs = []
    for ref in run_refs:
        try:
            runs.append(R.load_run(ref) if runs_dir is None else R.load_run(ref, runs_dir))
        except (FileNotFoundError, ValueError) as exc:
            raise ReportError(str(exc)) from None
    if not runs:
        raise ReportError("no runs given")
    return runs


def _merge_datasets(datasets: dict, manifest: dict, warnings: list[str]) -> None:
    """Add a run's manifest datasets to ``datasets`` (first seen wins), warning when two runs
    read different data under one key."""
    for dk, dm in (manifest.get("datasets", {}) or {}).items():
        prev = datasets.get(dk)
        if prev is not None and prev.get("fingerprint") != dm.get("fingerprint"):
            warnings.append(f"dataset {dk}: runs read different data (fingerprints differ); compare with care")
        datasets.setdefault(dk, dm)
