"""``snowbench report RUN [RUN ...]``: Markdown + self-contained HTML report, CSV/LaTeX tables
and figures, all derived from stored runs.

Output (default ``<first run>/report/``)::

    report.md  report.html          the report (HTML embeds its PNGs as base64)
    figures/<dataset>_*.png         PR scatter, F-beta vs Hz, range bins, per-scan, BEV, PR curves
    tables/<dataset>_per_frame.*    seed-paper format (Table performance_compare), .csv and .tex
    tables/<dataset>_pooled.*       pooled metrics with bootstrap CIs, .csv and .tex
    tables/<dataset>_paired.csv     paired bootstrap differences for every pair of methods
    tables/<dataset>_summary.csv    all numbers behind the tables
"""

from __future__ import annotations

import argparse
import itertools
import math
import re
import sys
from pathlib import Path

import numpy as np

from snowbench.metrics import metric, metric_from_counts, metrics_in, removed_fraction_per_scan
from snowbench.progress import StepProgress
from snowbench.report import plots
from snowbench.report.data import Comparison, ReportError, load_comparison
from snowbench.report.render import Col, Doc, Table, fmt, fmt_ci
from snowbench.report.stats import DEFAULT_RESAMPLES, bootstrap_metric, paired_difference
from snowbench.results import atomic_write_text
from snowbench.tables import column_spec, dataset_titles

__all__ = ["build_report", "report_main"]

RANGE_BIN_ORDER = ("0-5", "5-10", "10-20", "20-40", "40+")


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", str(s)).strip("_") or "dataset"


def _fb(beta: float) -> str:
    return f"f{beta:g}"


def _protocol_text(proto: dict) -> str:
    """Short protocol flags inline; long values (rules, lists) are left to the manifest."""
    short = [f"{k}={v}" for k, v in sorted(proto.items()) if len(str(v)) <= 24]
    longer = len(proto) - len(short)
    return (", ".join(short) or "n/a") + (f" (+{longer} more in manifest.json)" if longer else "")


def _threads_text(threads) -> str:
    """The manifest's thread settings in words (nested policy entries flattened), never a
    Python dict literal."""
    if not isinstance(threads, dict):
        return str(threads) if threads else "n/a"
    flat = {}
    for k, v in threads.items():
        if isinstance(v, dict):
            flat.update({kk: vv for kk, vv in v.items()})
        else:
            flat[k] = v
    bits = []
    if "usable_cores" in flat or "cpu_count" in flat:
        bits.append(f"{flat.pop('usable_cores', flat.get('affinity', '?'))} usable of {flat.pop('cpu_count', '?')} CPUs")
        flat.pop("affinity", None)
    if "workers" in flat:
        src = flat.pop("workers_source", "")
        bits.append(f"{flat.pop('workers')} worker(s)" + (f" ({src})" if src else ""))
    if "learned_filter_default_threads" in flat:
        bits.append(f"learned filters {flat.pop('learned_filter_default_threads')} thread(s)")
    bits += [f"{k.replace('_', ' ')} {v}" for k, v in sorted(flat.items())]
    return "; ".join(bits) or "n/a"


def _runs_section(doc: Doc, comp: Comparison) -> None:
    doc.h(2, "Runs")
    t = Table([Col("#", align="l"), Col("Run", align="l"), Col("Status", align="l"), Col("Git commit", align="l"),
               Col("Machine", align="l"), Col("Threads", align="l"), Col("Command", code=True)])
    for i, run in enumerate(comp.runs, 1):
        m = run.manifest
        git = m.get("git", {}) or {}
        commit = (git.get("commit") or "?")[:10] + (" (dirty)" if git.get("dirty") else "")
        mach = m.get("machine", {}) or {}
        machine = f"{mach.get('node', '?')}, {mach.get('cpu_count', '?')} CPUs, id {mach.get('machine_id', '?')}"
        threads = m.get("threads") or mach.get("threads") or {}
        t.add([f"run {i}", m.get("run_id", Path(run.path).name), m.get("status", "?"), commit, machine,
               _threads_text(threads), str(m.get("command", "?"))])
    doc.table(t)
    doc.items([f"**Warning:** {w}" for w in comp.warnings])


def _marked(r) -> str:
    m = r.get("in_sample_marker", "")
    return f"{r.label} {m}" if isinstance(m, str) and m else str(r.label)


def _in_sample_cell(r) -> tuple:
    m = r.get("in_sample_marker", "")
    m = m if isinstance(m, str) else ""
    n = int(r.get("in_sample_scans", 0) or 0)
    return (f"{m} {n} scans" if m else (f"{n} scans (validation only)" if n else "none"), None)


def _in_sample_notes(t: Table, summ) -> None:
    """Footnotes of marked rows (marker, method, what overlaps), after a legend line."""
    from snowbench.seen import MARKER_LEGEND

    lines = []
    for _, r in summ.iterrows():
        m = r.get("in_sample_marker", "")
        if isinstance(m, str) and m:
            lines.append((m, f"{m} **{r.label}**: {r.get('in_sample_detail', '')}"))
    if lines:
        used = set("".join(m for m, _ in lines))
        t.notes.append("In-sample rows (from the filters' declared seen data, see snowbench.seen): "
                       + "; ".join(f"{k} = {v}" for k, v in MARKER_LEGEND.items() if k in used) + ".")
        t.notes += [line for _, line in lines]


def _after_f_scores(names, *extra) -> list[str]:
    """Metric ``names`` with ``extra`` columns right after their first run of F-scores (at the
    end when there is none): where the report puts mean F1 and an extra F-beta."""
    names = list(names)
    i = next((k for k, n in enumerate(names) if metric(n).is_f), len(names))
    while i < len(names) and metric(names[i]).is_f:
        i += 1
    return names[:i] + [e for e in extra if e not in names] + names[i:]


def per_frame_columns() -> list[str]:
    """Label columns of the per-frame table: the metrics of the table shown in ``"table"``
    (:func:`snowbench.metrics.metrics_in`), with the mean of per-frame F1 after the F-scores."""
    return _after_f_scores(metrics_in("table"), "mean_f1")


def pooled_columns(beta: float) -> list[str]:
    """Metrics of the pooled table: those shown in ``"report"``, with F-beta of ``beta``
    after the F-scores when it is not one of them."""
    return _after_f_scores(metrics_in("report"), _fb(beta))


def _per_frame_table(summ, labelled: bool, comparable: bool, dkey: str, n_scans: int) -> Table:
    ms_best = "min" if comparable else None
    hz_best = "max" if comparable else None
    # the columns of `snowbench show` (snowbench.tables.column_spec), headers capitalised
    specs = [column_spec(c, "per-frame") for c in per_frame_columns()] if labelled else []
    label_cols = [Col(col.name[:1].upper() + col.name[1:], col.best) for col, _ in specs]
    t = Table([Col("Method"), *label_cols, Col("Removed %", align="r"),
               Col("ms", ms_best), Col("Hz", hz_best), Col("In-sample")],
              caption=f"{dkey}: {n_scans} scans — per-frame (macro) metrics, seed-paper format")
    dag = "" if comparable else " §"
    for _, r in summ.iterrows():
        cells = [cell(r) for _, cell in specs]  # no labels: no label columns (runtime and removed fraction only)
        t.add([_marked(r), *cells, (fmt(100 * r.removed_fraction, 2), None),
               (fmt(r.ms_median, 2) + dag, r.ms_median), (fmt(r.hz, 1) + dag, r.hz), _in_sample_cell(r)])
    t.notes.append("Per-frame (macro): precision and recall are mean ± sample std over scans; \"F of means\" "
                   "(f1_of_means) is F computed from the mean precision and mean recall, as in the seed paper's "
                   "Table performance_compare; \"Mean F1\" (mean_f1) is the mean ± std of per-frame F1; IoU is "
                   "the per-frame mean; undefined values are n/a. ms = median latency per scan, "
                   "Hz = 1000 / median ms. Best per column in **bold**.")
    if not labelled:
        t.notes.append("This dataset has **no labels**: label metrics are unavailable (so not shown); "
                       "removed fraction and runtime are reported.")
    if not comparable:
        t.notes.append("§ Timings come from different machines (different machine_id): **not comparable**, "
                       "not ranked.")
    return t


def _pooled_table(summ, level: float, beta: float, dkey: str) -> Table:
    names = pooled_columns(beta)
    pct = f"{100 * level:g}%"
    cols = [Col("Method")] + [Col(f"{metric(m).label} [{pct} CI]", "max" if metric(m).higher_is_better else "min", None)
                              for m in names]
    cols += [Col("Scans"), Col("Errors"), Col("In-sample")]
    t = Table(cols, caption=f"{dkey}: pooled (micro) metrics — one confusion matrix over all points")
    for _, r in summ.iterrows():
        cells = []
        for m in names:
            v = r[f"{m}_pooled"]
            cells.append((fmt_ci(v, r.get(f"{m}_ci_lo"), r.get(f"{m}_ci_hi"), metric(m).digits), v))
        t.add([_marked(r), *cells, str(int(r.n_scans)), str(int(r.n_errors)), _in_sample_cell(r)])
    t.notes.append(f"Pooled: counts summed over all scans, then the metric. Brackets: {pct} percentile "
                   "bootstrap interval over scans (scans resampled with replacement, the pooled metric "
                   "recomputed from the summed counts; seeded).")
    _in_sample_notes(t, summ)
    return t


def _paired(comp: Comparison, dkey: str, summ, beta: float, level: float, n_resamples: int, seed: int):
    """All pairs (A, B) of labelled methods on their common ok scans."""
    fb = _fb(beta)
    rows = []
    counts = {m: comp.counts(dkey, m) for m in summ["method"]}
    for a, b in itertools.permutations(summ["method"], 2):
        ca, cb = counts[a], counts[b]
        common = ca.index.intersection(cb.index)
        if "scan_id" in ca and "scan_id" in cb:
            # Runs of one dataset key on different data must not be paired index by index.
            same = ca.loc[common, "scan_id"].astype(str).to_numpy() == cb.loc[common, "scan_id"].astype(str).to_numpy()
            common = common[same]
        if not len(common):
            continue
        row = {"a": comp.methods[a].label, "b": comp.methods[b].label, "n_scans": len(common)}
        for m in (fb, *(h for h in metrics_in("headline") if not metric(h).is_f)):
            d = paired_difference(m, ca.loc[common], cb.loc[common], level=level, n_resamples=n_resamples, seed=seed)
            row.update({f"d_{m}": d.diff, f"d_{m}_lo": d.lo, f"d_{m}_hi": d.hi, f"p_a_better_{m}": d.p_a_better})
        rows.append(row)
    return rows


def _paired_table(rows, best_label: str, beta: float, level: float, dkey: str) -> Table:
    fb = _fb(beta)
    pct = f"{100 * level:g}%"
    t = Table([Col("Method A"), Col(f"ΔF{beta:g} (A − best) [{pct} CI]"), Col(f"P(A > best) on F{beta:g}"),
               Col("ΔPrecision [CI]"), Col("ΔRecall [CI]")],
              caption=f"{dkey}: paired bootstrap against the best pooled F{beta:g} ({best_label})")
    for r in rows:
        if r["b"] != best_label:
            continue
        t.add([r["a"], fmt_ci(r[f"d_{fb}"], r[f"d_{fb}_lo"], r[f"d_{fb}_hi"]), fmt(r[f"p_a_better_{fb}"], 3),
               fmt_ci(r["d_precision"], r["d_precision_lo"], r["d_precision_hi"]),
               fmt_ci(r["d_recall"], r["d_recall_lo"], r["d_recall_hi"])])
    t.notes.append("Paired: A and the best method are scored on the *same* resampled scans, so shared "
                   "scan difficulty cancels. A CI excluding 0 means the difference is unlikely to be "
                   "resampling noise on these scans; P(A > best) is the fraction of resamples where A's "
                   "pooled metric is higher (ties count half). Every pair: tables/*_paired.csv.")
    return t


def _range_bins(comp: Comparison, dkey: str, methods: list[str], labelled: bool):
    import pandas as pd

    frames = []
    for run in comp.runs:
        rb = run.range_bins
        if not len(rb):
            continue
        rb = rb[rb["dataset_key"] == dkey].copy()
        rid = run.manifest.get("run_id", Path(run.path).name)
        rb["method"] = rid + "/" + rb["filter_key"].astype(str)
        frames.append(rb)
    if not frames:
        return None
    rb = pd.concat(frames, ignore_index=True)
    out = {}
    for m in methods:
        g = rb[rb["method"] == m]
        if not len(g):
            continue
        s = g.groupby("bin").sum(numeric_only=True)
        s = s.reindex([b for b in RANGE_BIN_ORDER if b in s.index] + [b for b in s.index if b not in RANGE_BIN_ORDER])
        entry = {"bins": list(s.index),
                 "removed_fraction": list(removed_fraction_per_scan(s["n_pred_snow"], s["n_points"])),
                 "n_points": list(s["n_points"])}
        if labelled and "tp" in s:
            entry["recall"] = list(metric_from_counts("recall", s["tp"], s["fp"], s["fn"]))
            entry["precision"] = list(metric_from_counts("precision", s["tp"], s["fp"], s["fn"]))
        out[comp.methods[m].label] = entry
    return out or None


def _bev(comp: Comparison, dkey: str, methods: list[str], scan_index, fig_dir: Path, slug: str):
    """Bird's-eye figure from the first run that stored arrays for ``dkey``."""
    for run in comp.runs:
        adir = Path(run.path) / "arrays" / dkey
        stored = sorted(int(p.stem) for p in adir.glob("*.npz")) if adir.exists() else []
        if not stored:
            continue
        idx = stored[0] if scan_index is None else int(scan_index)
        if idx not in stored:
            continue
        scene = run.arrays(dkey, idx)
        masks = {}
        for m in methods:
            meth = comp.methods[m]
            p = Path(meth.run.path) / "arrays" / dkey / meth.filter_key / f"{idx}.npz"
            if p.exists():
                mask, _ = meth.run.mask(dkey, meth.filter_key, idx)
                if len(mask) == len(scene["xyz"]):
                    masks[meth.label] = mask
        if not masks:
            return None
        path = plots.bev_plot(scene["xyz"], scene.get("label"), masks, fig_dir / f"{slug}_bev_scan{idx}.png")
        return path, idx
    return None


def _pr_curves(comp: Comparison, dkey: str, summ) -> dict:
    curves = {}
    for _, r in summ.iterrows():
        meth = comp.methods[r.method]
        h = meth.run.score_sample(dkey, meth.filter_key)
        if not h or "score" not in h or "label" not in h:
            continue
        p, rc = plots.pr_curve_from_samples(h["score"], h["label"], h.get("weight"))
        if np.isfinite(rc).any():
            curves[meth.label] = (p, rc, (r.precision_pooled, r.recall_pooled))
    return curves


def _dataset_section(doc, comp, dkey, titles, steps, figures, tables, fig_dir, tab_dir, fb, beta, level,
                     n_resamples, seed, bev_scan) -> None:
    """The report's section of one dataset: tables (written to ``tab_dir``), figures."""
    slug = _slug(dkey)
    title = titles.get(dkey, dkey)
    steps.now("summary and bootstrap intervals")
    summ = comp.summary(dkey, level=level, n_resamples=n_resamples, seed=seed)
    if not len(summ):
        return
    labelled = comp.labelled(dkey)
    comparable = comp.timings_comparable(dkey)
    if fb not in metrics_in("report"):  # the summary has CIs of those already
        _add_fbeta_intervals(summ, comp, dkey, fb, labelled, level, n_resamples, seed)
    n_scans = int(summ["n_scans"].max())
    _section_head(doc, comp, dkey, title, n_scans, labelled, comparable)
    summ.to_csv(tab_dir / f"{slug}_summary.csv", index=False)
    pf = _per_frame_table(summ, labelled, comparable, title, n_scans)
    _in_sample_notes(pf, summ)
    pf.notes += _failure_notes(comp, dkey)
    doc.h(3, "Per-frame (seed-paper format)")
    doc.table(pf)
    tables += _write_table(pf, tab_dir, slug, "per_frame")
    if labelled:
        _pooled_and_paired(doc, comp, dkey, summ, title, tab_dir, slug, tables, steps, fb, beta, level, n_resamples, seed)
        doc.h(3, "Figures")
        steps.now("figures")
        figures += _pooled_figures(doc, summ, title, fig_dir, slug, fb, beta, level, comparable)
    else:
        doc.h(3, "Figures")
    methods, labels = list(summ["method"]), list(summ["label"])
    figures += _range_bin_figure(doc, comp, dkey, methods, labelled, title, fig_dir, slug)
    figures += _per_scan_figure(doc, comp, dkey, methods, labels, labelled, title, fig_dir, slug)
    steps.now("bird's-eye view")
    bev = _bev(comp, dkey, methods, bev_scan, fig_dir, slug)
    if bev:
        doc.img(bev[0], f"{title}: bird's-eye view of scan index {bev[1]} before and after each filter"
                + (" (TP red, FP orange, FN blue, kept grey)" if labelled else " (removed red)"))
        figures.append(bev[0])
    if labelled:
        figures += _pr_curve_figure(doc, comp, dkey, summ, title, fig_dir, slug)


def _add_fbeta_intervals(summ, comp, dkey, fb, labelled, level, n_resamples, seed) -> None:
    """Columns ``{fb}_pooled``, ``{fb}_ci_lo``, ``{fb}_ci_hi`` of an F-beta the summary lacks."""
    vals, lo, hi = [], [], []
    for m in summ["method"]:
        c = comp.counts(dkey, m)
        if labelled and len(c) and not c["tp"].isna().any():
            ci = bootstrap_metric(fb, c, level=level, n_resamples=n_resamples, seed=seed)
            vals.append(ci.value), lo.append(ci.lo), hi.append(ci.hi)
        else:
            vals.append(math.nan), lo.append(math.nan), hi.append(math.nan)
    summ[f"{fb}_pooled"], summ[f"{fb}_ci_lo"], summ[f"{fb}_ci_hi"] = vals, lo, hi


def _section_head(doc, comp, dkey, title, n_scans, labelled, comparable) -> None:
    """The dataset's heading and its key, scans, labels, protocol and machines."""
    proto = comp.datasets.get(dkey, {}).get("protocol") or {}
    doc.h(2, f"Dataset {title}")
    doc.p(f"Key `{dkey}` (in the CSV files); {n_scans} scans; labels: {'yes' if labelled else '**no** (label metrics unavailable)'}; "
          f"protocol: {_protocol_text(proto)}; "
          f"machines: {', '.join(sorted(comp.machines(dkey)))}"
          + ("" if comparable else " — **timings are not comparable across these machines**") + ".")


def _failure_notes(comp, dkey) -> list[str]:
    """One note per method with failed scans: on how many, and the first error."""
    notes = []
    for m, g in comp.dataset_records(dkey).groupby("method", sort=False):
        bad = g[g["status"] != "ok"]
        if not len(bad):
            continue
        err = str(bad["error"].iloc[0])
        what = ("failed on every scan (not in the tables)" if len(bad) == len(g)
                else f"failed on {len(bad)} of {len(g)} scans (scored on the rest)")
        notes.append(f"**{comp.methods[m].label}** {what}: {err}")
    return notes


def _write_table(t, tab_dir, slug, name) -> list[Path]:
    """Write table ``t`` as ``{slug}_{name}.csv`` and ``.tex``; their paths."""
    paths = [tab_dir / f"{slug}_{name}.csv", tab_dir / f"{slug}_{name}.tex"]
    atomic_write_text(paths[0], t.csv())
    atomic_write_text(paths[1], t.latex(label=f"tab:{slug}_{name}"))
    return paths


def _pooled_and_paired(doc, comp, dkey, summ, title, tab_dir, slug, tables, steps, fb, beta, level,
                       n_resamples, seed) -> None:
    """The pooled table with bootstrap CIs and the paired comparison against the best."""
    import pandas as pd

    pt = _pooled_table(summ, level, beta, title)
    doc.h(3, "Pooled with bootstrap confidence intervals")
    doc.table(pt)
    tables += _write_table(pt, tab_dir, slug, "pooled")
    steps.now("paired bootstrap")
    rows = _paired(comp, dkey, summ, beta, level, n_resamples, seed)
    if not rows:
        return
    pd.DataFrame(rows).to_csv(tab_dir / f"{slug}_paired.csv", index=False)
    tables.append(tab_dir / f"{slug}_paired.csv")
    fvals = summ[f"{fb}_pooled"].astype(float)
    if fvals.notna().any():
        best = summ.loc[fvals.idxmax(), "label"]
        doc.h(3, f"Is A better than the best? (paired bootstrap, F{beta:g})")
        doc.table(_paired_table(rows, best, beta, level, title))


def _pooled_figures(doc, summ, title, fig_dir, slug, fb, beta, level, comparable) -> list[Path]:
    """Pooled precision vs recall with CIs, and pooled F-beta vs throughput."""
    labels = list(summ["label"])
    p_ci = list(zip(summ["precision_ci_lo"], summ["precision_ci_hi"], strict=True))
    r_ci = list(zip(summ["recall_ci_lo"], summ["recall_ci_hi"], strict=True))
    f1 = plots.pr_scatter(labels, summ["precision_pooled"].to_numpy(float), summ["recall_pooled"].to_numpy(float),
                          fig_dir / f"{slug}_pr_scatter.png", p_ci=p_ci, r_ci=r_ci,
                          title=f"{title}: pooled precision vs recall, {100 * level:g}% bootstrap CIs")
    doc.img(f1, f"{title}: pooled precision–recall per filter with bootstrap CIs and F1/F3/F5 iso-curves")
    f2 = plots.fbeta_vs_hz(labels, summ[f"{fb}_pooled"].to_numpy(float), summ["hz"].to_numpy(float), beta,
                           fig_dir / f"{slug}_f{beta:g}_vs_hz.png", comparable=comparable,
                           title=f"{title}: pooled F{beta:g} vs throughput")
    doc.img(f2, f"{title}: pooled F{beta:g} vs Hz with the Pareto front"
            + ("" if comparable else " (timings NOT comparable: different machines)"))
    return [f1, f2]


def _range_bin_figure(doc, comp, dkey, methods, labelled, title, fig_dir, slug) -> list[Path]:
    """Recall and precision (unlabelled: removed fraction) by 3-D range bin, when stored."""
    rb = _range_bins(comp, dkey, methods, labelled)
    if not rb:
        return []
    bins = next(iter(rb.values()))["bins"]
    table = {lab: {k: v for k, v in e.items() if k != "bins"} for lab, e in rb.items()}
    f = plots.range_bin_plot(list(rb), table, bins, fig_dir / f"{slug}_range_bins.png", labelled=labelled,
                             title=f"{title}: " + ("recall and precision pooled within 3-D range bins"
                                                  if labelled else "removed fraction by 3-D range bin (no labels)"))
    doc.img(f, f"{title}: " + ("recall and precision by range bin" if labelled else "removed fraction by range bin"))
    return [f]


def _per_scan_figure(doc, comp, dkey, methods, labels, labelled, title, fig_dir, slug) -> list[Path]:
    """Per-scan distributions of the headline metrics (unlabelled: removed fraction only)."""
    per_scan = {}
    for m, lab in zip(methods, labels, strict=True):
        c = comp.counts(dkey, m)
        metrics = metrics_in("headline") if labelled else ()
        for name in metrics:
            per_scan.setdefault(name, {})[lab] = metric_from_counts(name, c["tp"], c["fp"], c["fn"], c["tn"])
        per_scan.setdefault("removed_fraction", {})[lab] = removed_fraction_per_scan(c["n_pred_snow"], c["n_points"])
    f = plots.per_scan_plot(labels, per_scan, fig_dir / f"{slug}_per_scan.png",
                            title=f"{title}: per-scan (per-frame) distributions; triangle = mean")
    doc.img(f, f"{title}: per-scan metric distributions")
    return [f]


def _pr_curve_figure(doc, comp, dkey, summ, title, fig_dir, slug) -> list[Path]:
    """PR curves of the filters that stored score samples."""
    curves = _pr_curves(comp, dkey, summ)
    if not curves:
        return []
    f = plots.pr_curve_plot(curves, fig_dir / f"{slug}_pr_curves.png",
                            title=f"{title}: PR curves from stored scores (dot = operating point)")
    doc.img(f, f"{title}: precision–recall curves of filters that give scores (dot = the filter's own "
            "mask; a dot off its curve means the mask is not a plain threshold of the score, "
            "e.g. extra range/height/intensity conditions)")
    return [f]


def build_report(run_refs, out=None, *, beta: float = 1.0, level: float = 0.95, n_resamples: int = DEFAULT_RESAMPLES,
                 seed: int = 0, html: bool = True, bev_scan=None, quiet=None, runs_dir=None, history=None,
                 history_reference=None) -> dict:
    """Write the report; returns {"markdown", "html", "dir", "figures", "tables"} paths. ``history``:
    a run-history file for the History section (None: none; snowbench.report.history_section)."""

    if beta <= 0:
        raise ReportError(f"beta must be positive, got {beta}")
    comp = load_comparison(run_refs, runs_dir)
    out = Path(out) if out is not None else Path(comp.runs[0].path) / "report"
    fig_dir, tab_dir = out / "figures", out / "tables"
    fig_dir.mkdir(parents=True, exist_ok=True)
    tab_dir.mkdir(parents=True, exist_ok=True)
    ids = ", ".join(r.manifest.get("run_id", Path(r.path).name) for r in comp.runs)
    doc = Doc(f"snowbench report: {ids}")
    doc.p("Every number below is derived from the stored runs (per-scan confusion counts, latencies, "
          "range bins, stored masks and scores); no filter was rerun. **Pooled** = one confusion "
          "matrix over all points (micro); **per-frame** = metric per scan, then mean ± std (macro).")
    _runs_section(doc, comp)
    figures, tables = [], []
    fb = _fb(beta)
    dkeys = list(dict.fromkeys(comp.records["dataset_key"].dropna()))
    titles = dataset_titles(comp.datasets)
    with StepProgress(len(dkeys), "snowbench report", quiet=quiet) as steps:
        for dkey in dkeys:
            steps.start(f"dataset {titles.get(dkey, dkey)}")
            _dataset_section(doc, comp, dkey, titles, steps, figures, tables, fig_dir, tab_dir, fb, beta, level,
                             n_resamples, seed, bev_scan)
            steps.finish_item()
    if history is not None:
        from snowbench.report.history_section import history_section

        figures += history_section(doc, comp, dkeys, history, fig_dir, titles, reference=history_reference)
    md = out / "report.md"
    atomic_write_text(md, doc.markdown(out))
    res = {"dir": out, "markdown": md, "figures": figures, "tables": tables, "html": None}
    if html:
        hp = out / "report.html"
        atomic_write_text(hp, doc.html())
        res["html"] = hp
    return res


def report_main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="snowbench report", description=(
        "Markdown + self-contained HTML report, CSV/LaTeX tables and figures from stored runs "
        "(several runs are compared side by side)."))
    ap.add_argument("runs", nargs="+", metavar="RUN", help="run directory or run id (under results/runs)")
    ap.add_argument("--out", "-o", help="output directory (default: <first run>/report)")
    ap.add_argument("--beta", type=float, default=1.0, help="beta of the F-beta vs Hz plot and the paired test (default 1)")
    ap.add_argument("--level", type=float, default=0.95, help="confidence level of bootstrap intervals (default 0.95)")
    ap.add_argument("--resamples", type=int, default=DEFAULT_RESAMPLES, help=f"bootstrap resamples (default {DEFAULT_RESAMPLES})")
    ap.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    ap.add_argument("--bev-scan", type=int, default=None, help="scan index of the bird's-eye figure (default: first stored)")
    ap.add_argument("--dpi", type=int, default=plots.DPI, help=f"figure resolution (default {plots.DPI})")
    ap.add_argument("--no-html", action="store_true", help="skip the HTML report")
    ap.add_argument("--runs-dir", default=None, help="where run ids are looked up (default results/runs)")
    ap.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    ap.add_argument("--history", metavar="PATH", help="run history for the History section (default: $SNOWBENCH_HISTORY, "
                                                      "else RUNS_DIR/history.duckdb; skipped when absent)")
    ap.add_argument("--no-history", action="store_true", help="no History section")
    ap.add_argument("--history-reference", metavar="FILTER", help="latency ratio of the History section to this filter "
                                                                  "(default: the report's first filter)")
    args = ap.parse_args(argv)
    if not 0 < args.level < 1:
        ap.error(f"--level must be in (0, 1), got {args.level}")
    if args.resamples < 1:
        ap.error("--resamples must be >= 1")
    if not 30 <= args.dpi <= 600:
        ap.error(f"--dpi must be in 30..600, got {args.dpi}")
    plots.DPI = args.dpi
    from snowbench.history.store import default_history_path  # as `snowbench history` finds it

    history = None if args.no_history else default_history_path(args.runs_dir or "results/runs", args.history)
    try:
        res = build_report(args.runs, args.out, beta=args.beta, level=args.level, n_resamples=args.resamples,
                           seed=args.seed, html=not args.no_html, bev_scan=args.bev_scan,
                           quiet=True if args.quiet else None, runs_dir=args.runs_dir, history=history,
                           history_reference=args.history_reference)
    except ReportError as exc:
        print(f"snowbench report: error: {exc}", file=sys.stderr)
        return 2
    print(f"report: {res['markdown']}" + (f"\nhtml:   {res['html']}" if res["html"] else ""))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(report_main())
