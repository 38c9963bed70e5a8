"""Report figures (matplotlib, Agg backend, imported inside each function).

Every function takes already-derived numbers (from stored runs), writes one PNG and returns
its path. Pooled vs per-frame is stated in each axis label or title.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from snowbench.metrics import f_iso_precision, metric_from_counts

__all__ = ["coincident_offsets", "pr_scatter", "fbeta_vs_hz", "pareto_front", "range_bin_plot", "per_scan_plot", "bev_plot",
           "pr_curve_plot", "pr_curve_from_samples"]

DPI = 100  # module default; `snowbench report --dpi` overrides it


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, dpi: int | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from snowbench.results import atomic_path

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=dpi or DPI, bbox_inches="tight",
                        pil_kwargs={"optimize": True})
    finally:
        _plt().close(fig)
    return path


def _colors(n: int):
    plt = _plt()
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def _legend_outside(ax, **kw) -> None:
    """The legend to the right of the axes, so that it never covers a point."""
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, **kw)


def coincident_offsets(x, y, step_pt: float = 7.0) -> list[float]:
    """Horizontal display offsets (points) that draw methods at the same (x, y) side by side:
    0 for a point of its own; for k methods at one point, offsets centred on it."""
    groups: dict[tuple, list[int]] = {}
    for i, (a, b) in enumerate(zip(x, y, strict=True)):
        if np.isfinite(a) and np.isfinite(b):
            groups.setdefault((round(float(a), 9), round(float(b), 9)), []).append(i)
    off = [0.0] * len(x)
    for members in groups.values():
        k = len(members)
        for j, i in enumerate(members):
            off[i] = (j - (k - 1) / 2) * step_pt
    return off


def _shared_note(labels, x, y) -> dict[int, str]:
    """Legend suffix of methods drawn at one point: ``(same point as B)``."""
    groups: dict[tuple, list[int]] = {}
    for i, (a, b) in enumerate(zip(x, y, strict=True)):
        if np.isfinite(a) and np.isfinite(b):
            groups.setdefault((round(float(a), 9), round(float(b), 9)), []).append(i)
    out = {}
    for members in groups.values():
        if len(members) > 1:
            for i in members:
                others = ", ".join(str(labels[j]) for j in members if j != i)
                out[i] = f" (same point as {others}; drawn side by side)"
    return out


def _offset(ax, fig, dx_pt: float):
    import matplotlib.transforms as mtransforms

    return mtransforms.offset_copy(ax.transData, fig=fig, x=dx_pt, y=0.0, units="points")


def pr_scatter(labels, precision, recall, path, p_ci=None, r_ci=None, betas=(1, 3, 5), title="") -> Path:
    """Pooled precision vs recall per method, with F-beta iso-curves (F = 0.2 … 0.9)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    r = np.linspace(1e-3, 1, 400)
    styles = {1: "-", 3: "--", 5: ":"}
    for b in betas:
        for f in (0.2, 0.4, 0.6, 0.8, 0.9):
            p = f_iso_precision(f, r, b)
            p[(p > 1) | (p < 0)] = np.nan
            ax.plot(r, p, styles.get(b, "-."), color="0.75", lw=0.8, zorder=0)
            ok = np.flatnonzero(~np.isnan(p))
            if ok.size and b == betas[0]:
                ax.text(r[ok[-1]], p[ok[-1]], f"F{b}={f}", fontsize=6, color="0.5", ha="right", va="bottom")
    cols = _colors(len(labels))
    offs = coincident_offsets(recall, precision)
    notes = _shared_note(labels, recall, precision)
    for i, lab in enumerate(labels):
        if not (np.isfinite(precision[i]) and np.isfinite(recall[i])):
            continue
        xerr = yerr = None
        if r_ci is not None and np.all(np.isfinite(r_ci[i])):
            xerr = [[recall[i] - r_ci[i][0]], [r_ci[i][1] - recall[i]]]
        if p_ci is not None and np.all(np.isfinite(p_ci[i])):
            yerr = [[precision[i] - p_ci[i][0]], [p_ci[i][1] - precision[i]]]
        ax.errorbar(recall[i], precision[i], xerr=xerr, yerr=yerr, fmt="o", color=cols[i], label=lab + notes.get(i, ""),
                    capsize=2, ms=6, transform=_offset(ax, fig, offs[i]) if offs[i] else ax.transData)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall (pooled over all points)")
    ax.set_ylabel("precision (pooled over all points)")
    ls = ", ".join(f"F{b} {styles.get(b, '-.')}" for b in betas)
    ax.set_title(title or f"Precision–recall (bars: bootstrap CI over scans; iso-curves {ls})", fontsize=9)
    _legend_outside(ax)
    ax.grid(alpha=0.2)
    return _save(fig, path)


def pareto_front(x, y) -> list[int]:
    """Indices of points not dominated when maximising both x and y, sorted by x."""
    pts = [(float(a), float(b), i) for i, (a, b) in enumerate(zip(x, y, strict=True)) if np.isfinite(a) and np.isfinite(b)]
    front, best_y = [], -math.inf
    for _a, b, i in sorted(pts, key=lambda t: (-t[0], -t[1])):
        if b > best_y:
            front.append(i)
            best_y = b
    return sorted(front, key=lambda i: x[i])


def fbeta_vs_hz(labels, fbeta, hz, beta, path, comparable=True, title="") -> Path:
    """Pooled F-beta against throughput (Hz = 1000 / median ms, log axis) with the Pareto front."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    cols = _colors(len(labels))
    offs = coincident_offsets(np.log10(np.where(np.asarray(hz, float) > 0, hz, np.nan)), fbeta)
    notes = _shared_note(labels, np.log10(np.where(np.asarray(hz, float) > 0, hz, np.nan)), fbeta)
    for i, lab in enumerate(labels):
        if np.isfinite(fbeta[i]) and np.isfinite(hz[i]) and hz[i] > 0:
            ax.scatter(hz[i], fbeta[i], color=cols[i], label=lab + notes.get(i, ""), s=36, zorder=3,
                       transform=_offset(ax, fig, offs[i]) if offs[i] else ax.transData)
    front = pareto_front(hz, fbeta)
    if len(front) > 1:
        ax.step([hz[i] for i in front], [fbeta[i] for i in front], where="post", color="k", lw=1, alpha=0.6,
                label="Pareto front", zorder=2)
    elif front:
        ax.scatter([hz[front[0]]], [fbeta[front[0]]], facecolors="none", edgecolors="k", s=120, label="Pareto front")
    ax.set_xscale("log")
    ax.set_xlabel("throughput, Hz (1000 / median latency per scan)")
    ax.set_ylabel(f"F{beta:g} (pooled)")
    t = title or f"F{beta:g} vs speed"
    if not comparable:
        t += " — timings from different machines: NOT comparable"
    ax.set_title(t, fontsize=9)
    _legend_outside(ax)
    ax.grid(alpha=0.2, which="both")
    return _save(fig, path)


def range_bin_plot(labels, table, bins, path, labelled=True, title="") -> Path:
    """``table[label]`` -> dict metric -> list per bin. Labelled: recall and precision pooled
    within each 3-D range bin; unlabelled: removed fraction per bin."""
    plt = _plt()
    metrics = ("recall", "precision") if labelled else ("removed_fraction",)
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.6 * len(metrics) + 1.6, 4), squeeze=False,
                             layout="constrained")
    cols = _colors(len(labels))
    x = np.arange(len(bins))
    for ax, m in zip(axes[0], metrics, strict=True):
        for i, lab in enumerate(labels):
            ax.plot(x, table[lab][m], "o-", color=cols[i], label=lab, ms=4)
        ax.set_xticks(x, [f"{b} m" for b in bins])
        ax.set_xlabel("3-D range bin")
        ax.set_ylabel(m.replace("_", " ") + (" (pooled within bin)" if labelled else ""))
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.2)
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.suptitle(title or "Metrics by range", fontsize=9)
    return _save(fig, path)


def _horizontal() -> dict:
    """boxplot's keyword for horizontal boxes (``orientation`` since Matplotlib 3.10, ``vert`` before)."""
    import matplotlib

    major, minor = (int(x) for x in matplotlib.__version__.split(".")[:2])
    return {"orientation": "horizontal"} if (major, minor) >= (3, 10) else {"vert": False}


def per_scan_plot(labels, values: dict, path, title="") -> Path:
    """``values[metric][label]`` -> per-scan values; one box plot panel per metric (per-frame).
    Boxes are horizontal, one row per method, labelled with the tables' row labels (unrotated,
    on the first panel of each row of panels)."""
    plt = _plt()
    metrics = list(values)
    ncol = min(2, len(metrics))
    nrow = math.ceil(len(metrics) / ncol)
    h = max(2.2, 0.28 * len(labels) + 1.2)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol + 1.6, h * nrow), squeeze=False, layout="constrained",
                             sharey=True)
    pos = np.arange(len(labels), 0, -1)  # first method on top, as in the tables
    for ax, m in zip(axes.flat, metrics, strict=False):
        data = [np.asarray(values[m][lab], float) for lab in labels]
        data = [d[np.isfinite(d)] for d in data]
        ax.boxplot([d if d.size else [np.nan] for d in data], positions=pos, showmeans=True, widths=0.6, **_horizontal())
        ax.set_yticks(pos, [str(lab) for lab in labels], fontsize=7)
        ax.set_title(f"{m.replace('_', ' ')} per scan", fontsize=9)
        ax.grid(alpha=0.2, axis="x")
    for ax in list(axes.flat)[len(metrics):]:
        ax.axis("off")
    fig.suptitle(title or "Per-scan (per-frame) distributions; triangle = mean", fontsize=9)
    return _save(fig, path)


def bev_plot(xyz, label, masks: dict, path, extent_m: float = 40.0, title="", max_points: int = 20000) -> Path:
    """Bird's-eye views: the input scan, then each filter's output.

    Labelled: TP (snow removed) red, FP (non-snow removed) orange, FN (snow kept) blue, kept
    non-snow grey. Unlabelled: removed red, kept grey.
    """
    plt = _plt()
    xyz = np.asarray(xyz)  # (N, 3) float32
    n = len(xyz)
    # A fixed subsample keeps the figure light; the same points appear in every panel.
    sel = np.arange(n) if n <= max_points else np.sort(np.random.default_rng(0).choice(n, max_points, replace=False))
    panels = [("input", None)] + list(masks.items())
    ncol = min(4, len(panels))
    nrow = math.ceil(len(panels) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.4 * ncol, 3.5 * nrow), squeeze=False, layout="constrained")
    x, y = xyz[sel, 0], xyz[sel, 1]
    full_lab = None if label is None else np.asarray(label)  # (N,) int8; legend counts use all points
    lab = None if label is None else full_lab[sel]
    for ax, (name, mask) in zip(axes.flat, panels, strict=False):
        if mask is None:
            if lab is None:
                ax.scatter(x, y, s=0.2, c="0.4", linewidths=0, rasterized=True)
            else:
                ax.scatter(x[lab != 1], y[lab != 1], s=0.2, c="0.6", linewidths=0, rasterized=True)
                ax.scatter(x[lab == 1], y[lab == 1], s=0.8, c="tab:red", linewidths=0, rasterized=True, label="snow")
            ax.set_title("input" + (" (red = labelled snow)" if lab is not None else ""), fontsize=8)
        else:
            full = np.asarray(mask)  # (N,) bool
            m = full[sel]
            if lab is None:
                ax.scatter(x[~m], y[~m], s=0.2, c="0.6", linewidths=0, rasterized=True)
                ax.scatter(x[m], y[m], s=0.8, c="tab:red", linewidths=0, rasterized=True)
                ax.set_title(f"{name}: removed {int(full.sum())} (red)", fontsize=8)
            else:
                groups = [((~m) & (lab != 1), (~full) & (full_lab != 1), "0.75", 0.2, "kept"),
                          (m & (lab == 1), full & (full_lab == 1), "tab:red", 0.8, "TP"),
                          (m & (lab == 0), full & (full_lab == 0), "tab:orange", 0.8, "FP"),
                          ((~m) & (lab == 1), (~full) & (full_lab == 1), "tab:blue", 0.8, "FN")]
                for g, gfull, c, s, gl in groups:
                    ax.scatter(x[g], y[g], s=s, c=c, linewidths=0, rasterized=True, label=f"{gl} {int(gfull.sum())}")
                ax.set_title(name, fontsize=8)
                ax.legend(fontsize=6, markerscale=8, loc="upper right", handletextpad=0.1)
        ax.set_xlim(-extent_m, extent_m)
        ax.set_ylim(-extent_m, extent_m)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    shown = f"{len(sel)} of {n} points drawn; counts use all" if len(sel) < n else f"{n} points"
    fig.suptitle(title or f"Bird's-eye view, ±{extent_m:g} m ({shown})", fontsize=9)
    return _save(fig, path, dpi=max(40, int(DPI * 0.8)))  # many points: keep the PNG small


def pr_curve_from_samples(score, label, weight=None):
    """(precision, recall) arrays over all thresholds from per-point score samples
    (label 1 = snow, 0 = not, <0 ignored), weights undo the runner's subsampling; two empty
    arrays when no point is scored."""
    score = np.asarray(score, np.float64)
    label = np.asarray(label)
    w = np.ones_like(score) if weight is None else np.asarray(weight, np.float64)
    keep = label >= 0
    score, label, w = score[keep], label[keep], w[keep]
    if not score.size:  # no scored point (every one ignored): no curve
        return np.empty(0), np.empty(0)
    order = np.argsort(-score, kind="stable")
    s, pos, wt = score[order], (label[order] == 1), w[order]
    tp = np.cumsum(wt * pos)
    fp = np.cumsum(wt * ~pos)
    last = np.r_[np.flatnonzero(np.diff(s) != 0), s.size - 1]  # one point per distinct threshold
    tp, fp = tp[last], fp[last]
    total = tp[-1] if tp.size else 0.0
    fn = total - tp  # snow points scoring below the threshold
    return metric_from_counts("precision", tp, fp, fn), metric_from_counts("recall", tp, fp, fn)


def pr_curve_plot(curves: dict, path, title="") -> Path:
    """``curves[label] = (precision, recall, (op_precision, op_recall) or None)``."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.0, 4.8))
    cols = _colors(len(curves))
    for c, (lab, (p, r, op)) in zip(cols, curves.items(), strict=True):
        ax.plot(r, p, color=c, label=lab, lw=1.2)
        if op is not None and all(np.isfinite(op)):
            ax.scatter([op[1]], [op[0]], color=c, edgecolors="k", zorder=3, s=30)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall (pooled)")
    ax.set_ylabel("precision (pooled)")
    ax.set_title(title or "PR curves from stored scores (dot = the filter's own operating point)", fontsize=9)
    _legend_outside(ax)
    ax.grid(alpha=0.2)
    return _save(fig, path)
