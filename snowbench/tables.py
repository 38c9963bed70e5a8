"""Plain-text tables in the seed paper's format (Table performance_compare columns).

Two labelled views of one summary: **per-frame** (mean ± std over scans, as the seed paper,
LiSnowNet and CRFOR report) and **pooled** (one confusion matrix over all points, as
3D-OutDet reports). Per-frame F columns are ``f1_of_means`` (F from mean P and mean R, the
seed paper's table); ``mean F1`` is the mean of per-frame F1. Undefined values print "n/a".

Rows of filters that saw the evaluated scans carry the run's in-sample marker (``†`` trained,
tuned or selected on them; ``‡`` calibrated from their label statistics, see
:mod:`snowbench.seen`), with a footnote under the table saying what overlaps.
"""

from __future__ import annotations

import math

from snowbench.metrics import f_of_means
from snowbench.seen import MARKER_LEGEND

__all__ = ["format_table", "format_summary", "in_sample_footnotes", "mixed_machines_note"]


def _num(x, digits=3) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "n/a"
    return "n/a" if math.isnan(x) else f"{x:.{digits}f}"


def _pm(mean, std, digits=3) -> str:
    m = _num(mean, digits)
    return m if m == "n/a" else f"{m} ± {_num(std, digits)}"


def _f_of_means(r, beta: int) -> float:
    col = f"f{beta}_of_means"
    if col in r and r[col] is not None:
        return r[col]
    return f_of_means(r["precision_mean"], r["recall_mean"], beta)


def _marker(r) -> str:
    m = r.get("in_sample_marker", "") if hasattr(r, "get") else ""
    return m if isinstance(m, str) else ""


def _rows(summary, view: str):
    rows = []
    for _, r in summary.iterrows():
        label = (r["filter_key"] if summary["filter"].duplicated(keep=False).any() else r["filter"]) + _marker(r)
        if view == "pooled":
            p, rc = _num(r["precision_pooled"]), _num(r["recall_pooled"])
            f = [_num(r[f"{m}_pooled"]) for m in ("f1", "f3", "f5", "iou")]
        else:
            p = _pm(r["precision_mean"], r["precision_std"])
            rc = _pm(r["recall_mean"], r["recall_std"])
            # Seed-paper convention: F from the mean precision and mean recall (its DROR row,
            # P 0.764 R 0.745 -> F1 0.754, satisfies this); IoU is the per-frame mean.
            f = [_num(_f_of_means(r, b)) for b in (1, 3, 5)]
            f.append(_num(r["iou_mean"]))
        row = [label, p, rc, *f, _num(r["ms_median"], 2), _num(r["hz"], 1), _num(r["removed_fraction"], 3)]
        if view != "pooled":
            row.append(_pm(r.get("mean_f1"), r.get("f1_std")))
        rows.append(row)
    return rows


def format_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(h)), *(len(str(row[i])) for row in rows)) if rows else len(str(h)) for i, h in enumerate(header)]

    def line(cells):
        return "  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True)))

    out = [line(header), line(["-" * w for w in widths])]
    out += [line(r) for r in rows]
    return "\n".join(out)


def in_sample_footnotes(g) -> list[str]:
    """One line per marked row of summary rows ``g``: marker, method, what overlaps."""
    lines = []
    for _, r in g.iterrows():
        m = _marker(r)
        if m:
            label = r["filter_key"] if g["filter"].duplicated(keep=False).any() else r["filter"]
            lines.append(f"{m} {label}: {r.get('in_sample_detail', '')}")
    if lines:
        used = {ch for ln in lines for ch in ln.split(" ", 1)[0]}
        lines.insert(0, "in-sample rows: " + "; ".join(f"{k} = {v}" for k, v in MARKER_LEGEND.items() if k in used))
    return lines


def mixed_machines_note(g) -> list[str]:
    """A warning line when the rows' scans were timed on more than one kind of machine."""
    if "machine_ids" not in g:
        return []
    ids = sorted({i for v in g["machine_ids"].dropna() for i in str(v).split(",") if i})
    if len(ids) <= 1:
        return []
    return [f"! timings from {len(ids)} machines (machine ids {', '.join(ids)}): ms and Hz are not comparable "
            "between rows, nor with single-machine runs (see the records' host and machine_id columns)"]


def format_summary(summary) -> str:
    """Both views of every dataset in ``summary`` (a :func:`snowbench.results.summarize` table)."""
    if summary is None or len(summary) == 0:
        return "(no results)"
    blocks = []
    for dkey, g in summary.groupby("dataset_key", sort=False):
        labelled = bool(g["labelled"].all())
        n = int(g["n_scans"].max())
        views = ("per-frame", "pooled") if labelled else ("per-frame",)
        for view in views:
            if view == "per-frame":
                head = ["Method", "Precision ± std", "Recall ± std", "F1 of means", "F3 of means", "F5 of means",
                        "IoU", "ms", "Hz", "removed", "mean F1 ± std"]
                title = (f"{dkey}: {n} scans, per-frame (macro: P and R mean ± std over scans; 'F of means' = F from "
                         f"mean P and R as in the seed paper; mean F1 = mean of per-frame F1; IoU per-frame mean)")
            else:
                head = ["Method", "Precision", "Recall", "F1", "F3", "F5", "IoU", "ms", "Hz", "removed"]
                title = f"{dkey}: {n} scans, pooled (micro: one confusion matrix over all points)"
            if not labelled:
                title += " — no labels: label metrics unavailable; removed fraction and runtime only"
            block = title + "\n" + format_table(head, _rows(g, view))
            if view == views[-1]:
                notes = in_sample_footnotes(g) + mixed_machines_note(g)
                if notes:
                    block += "\n" + "\n".join(notes)
            blocks.append(block)
    return "\n\n".join(blocks)
