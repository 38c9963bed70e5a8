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
from pathlib import Path

from snowbench.errors import ConfigError
from snowbench.metrics import METRICS, default_metrics, f_of_means, metric, metrics_in
from snowbench.report.render import Col, Table
from snowbench.seen import MARKER_LEGEND

__all__ = ["format_table", "format_summary", "dataset_title", "dataset_titles", "in_sample_footnotes", "mixed_machines_note",
           "filter_label", "row_labels", "parse_columns", "summary_metrics", "select_rows", "view_tables", "FORMATS",
           "RUN_COLUMNS", "default_columns", "known_columns", "column_spec"]


def _num(x, digits=3) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "n/a"
    return "n/a" if math.isnan(x) else f"{x:.{digits}f}"


def _pm(mean, std, digits=3) -> str:
    m = _num(mean, digits)
    return m if m == "n/a" else f"{m} ± {_num(std, digits)}"


def _val(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _f_of_means(r, beta: float) -> float:
    col = f"f{beta:g}_of_means"
    if col in r and r[col] is not None and not (isinstance(r[col], float) and math.isnan(r[col])):
        return r[col]
    return f_of_means(r.get("precision_mean"), r.get("recall_mean"), beta)


def _marker(r) -> str:
    m = r.get("in_sample_marker", "") if hasattr(r, "get") else ""
    return m if isinstance(m, str) else ""


# ---- columns: the count metrics of snowbench.metrics.METRICS, plus run columns ----------------
#: Columns that are not count metrics: (header, summary column, decimals, higher is better).
RUN_COLUMNS = {"ms": ("ms", "ms_median", 2, False), "hz": ("Hz", "hz", 1, True),
               "removed": ("removed", "removed_fraction", 3, None)}
_RUN_ALIASES = {"latency": "ms", "removed_fraction": "removed", "rf": "removed"}
#: Run columns and the mean of per-frame F1 that follow the metrics in the default columns.
_DEFAULT_TAIL = ("ms", "hz", "removed", "mean_f1")


def default_columns() -> tuple[str, ...]:
    """What ``run`` and ``show`` print by default (``--metrics`` chooses others, ``--beta`` adds
    F-beta): the metrics shown in ``"table"`` (:func:`snowbench.metrics.metrics_in`), then
    ``ms``, ``hz``, ``removed`` and ``mean_f1``."""
    return (*metrics_in("table"), *_DEFAULT_TAIL)


def parse_columns(text: str | None = None, beta: float | None = None, *, option: str = "columns") -> list[str]:
    """``"p,r,f1,iou,ms"`` -> canonical column names (``precision``, ``recall``, ``f1``, ...):
    any metric of :data:`snowbench.metrics.METRICS` or its alias, ``f<beta>``, ``mean_f<beta>``
    (mean of per-frame F, per-frame view only), ``ms``, ``hz``, ``removed``. ``None`` gives
    :func:`default_columns`; ``beta`` appends ``f<beta>`` when missing. A ConfigError (a
    ValueError) names an unknown one as given in ``option`` (the CLI: ``--metrics``, ``--sort``)."""
    names = list(default_columns()) if text is None else [t.strip().lower() for t in str(text).split(",") if t.strip()]
    if not names:
        raise ConfigError(f"{option} is empty; give e.g. {option + ' ' if option.startswith('-') else ''}p,r,f1,iou,ms")
    out: list[str] = []
    for n in names:
        c = _column_name(n, option)
        if c not in out:
            out.append(c)
    if beta is not None:
        if not beta >= 0:
            raise ConfigError(f"beta must be >= 0, got {beta}")
        fb = metric(f"f{beta:g}").name
        if fb not in out:
            out.append(fb)
    return out


def _column_name(n: str, option: str) -> str:
    """The canonical name of one --metrics column (alias, metric, ``mean_f<beta>``, run column)."""
    n = _RUN_ALIASES.get(n, n)
    if n in RUN_COLUMNS:
        return n
    if n.startswith("mean_f") or n.startswith("mf"):
        try:
            return "mean_" + metric(n.split("f", 1)[1].join(("f", ""))).name
        except KeyError:
            raise ConfigError(f"unknown column {n!r} in {option}") from None
    try:
        return metric(n).name
    except KeyError:
        raise ConfigError(f"unknown metric {n!r} in {option}; choose from {', '.join(known_columns())}") from None


def known_columns() -> list[str]:
    """The names ``--metrics`` takes, as help and error messages list them (F-scores of the
    metric table are covered by ``f<beta>``)."""
    return [f"{m.name} ({'/'.join(m.aliases)})" if m.aliases else m.name for m in METRICS.values() if not m.is_f] + \
        ["f<beta>", "mean_f<beta>", *RUN_COLUMNS]



def summary_metrics(columns) -> tuple[str, ...]:
    """The metrics a summary needs for ``columns`` (every metric of the table plus any other F-beta)."""
    base = default_metrics()
    extra = []
    for c in columns:
        name = c[5:] if c.startswith("mean_") else c
        if name not in RUN_COLUMNS and name not in base and name not in extra:
            extra.append(name)
    return (*base, *extra)


def _is_label_column(c: str) -> bool:
    return c not in RUN_COLUMNS


def column_spec(c: str, view: str):
    """(Col, cell(row) -> (text, value)) of column ``c`` (a :func:`parse_columns` name) in
    ``view`` (``per-frame`` or ``pooled``) of a summary row; None where the view has no such
    column (mean of per-frame F in the pooled view). The report's per-frame table uses it too."""
    if c in RUN_COLUMNS:
        head, col, digits, hib = RUN_COLUMNS[c]
        best = None if hib is None else ("max" if hib else "min")
        return Col(head, best), lambda r: (_num(r.get(col), digits), _val(r.get(col)))
    if c.startswith("mean_"):
        if view == "pooled":
            return None
        m = metric(c[5:])
        return Col(f"mean {m.label} ± std", "max"), \
            lambda r: (_pm(r.get(f"mean_{m.name}"), r.get(f"{m.name}_std")), _val(r.get(f"mean_{m.name}")))
    m = metric(c)
    best = "max" if m.higher_is_better else "min"
    if view == "pooled":
        return Col(m.label, best), lambda r: (_num(r.get(f"{m.name}_pooled"), m.digits), _val(r.get(f"{m.name}_pooled")))
    if m.is_f:
        # Seed-paper convention: F from the mean precision and mean recall (its DROR row,
        # P 0.764 R 0.745 -> F1 0.754, satisfies this).
        return Col(f"{m.label} of means", best), lambda r: (_num(_f_of_means(r, m.beta), m.digits), _val(_f_of_means(r, m.beta)))
    if m.per_frame == "mean":  # the per-frame mean only (IoU, as the seed paper's IoU column)
        return Col(m.label, best), lambda r: (_num(r.get(f"{m.name}_mean"), m.digits), _val(r.get(f"{m.name}_mean")))
    return Col(f"{m.label} ± std", best), \
        lambda r: (_pm(r.get(f"{m.name}_mean"), r.get(f"{m.name}_std"), m.digits), _val(r.get(f"{m.name}_mean")))


# ---- row labels ------------------------------------------------------------------------------
def _filter_defaults(name: str) -> dict | None:
    """The filter class's constructor defaults (None when it cannot be loaded)."""
    import inspect

    from snowbench.registry import filters

    try:
        sig = inspect.signature(filters.get(name).__init__)
    except Exception:  # unavailable plugin: the label then names the run's overrides
        return None
    return {k: p.default for k, p in sig.parameters.items() if p.default is not inspect.Parameter.empty}


def _value_text(v) -> str:
    """A parameter value as a label shows it: a file path by its file name."""
    import os

    if isinstance(v, str) and (os.sep in v or "/" in v) and os.path.basename(v.rstrip("/")):
        return os.path.basename(v.rstrip("/"))
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_value_text(x) for x in v) + "]"
    return str(v)


def filter_label(meta: dict | None, name: str = "", title: str | None = None) -> str:
    """``dror (radius_multiplier=2.5)``: the filter's name (or ``title``), then every parameter of
    manifest entry ``meta`` that differs from the filter class's default (files by name)."""
    meta = meta or {}
    name = str(meta.get("name") or name)
    params = dict(meta.get("params") or {})
    defaults = _filter_defaults(name)
    if defaults is None:
        diff = dict(meta.get("overrides") or {})
    else:
        # parameters the class does not take (an older card's) are not the filter's settings
        diff = {k: v for k, v in params.items() if k in defaults and not _same(defaults[k], v)}
    head = title or name
    return f"{head} (" + ", ".join(f"{k}={_value_text(v)}" for k, v in diff.items()) + ")" if diff else head


def _same(a, b) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    try:
        return bool(a == b)
    except Exception:  # noqa: BLE001 - arrays and odd values: compare their text
        return repr(a) == repr(b)


def row_labels(summary, filters_meta: dict | None = None) -> dict[str, str]:
    """``{filter_key: label}`` for the rows of ``summary``: :func:`filter_label` from the run's
    manifest ``filters``; two keys that would share a label on one dataset get their key."""
    labels = {}
    for fk, name in zip(summary["filter_key"], summary["filter"], strict=True):
        labels[fk] = filter_label((filters_meta or {}).get(fk), name)
    for _, g in summary.groupby("dataset_key", sort=False):
        seen: dict[str, list[str]] = {}
        for fk in g["filter_key"]:
            seen.setdefault(labels[fk], []).append(fk)
        for lab, fks in seen.items():
            if len(fks) > 1:
                for fk in fks:
                    labels[fk] = f"{lab} [{fk}]"
    return labels


def select_rows(summary, names: str | None, labels: dict[str, str] | None = None, *, option: str = "select"):
    """Rows of ``summary`` whose filter name, filter key or label is in comma-separated
    ``names`` (all rows for None); a ConfigError (a ValueError) naming, after ``option``, a
    name that matches no row."""
    if not names:
        return summary
    want = [n.strip() for n in str(names).split(",") if n.strip()]
    labels = labels or {}
    keep = []
    for n in want:
        hit = [i for i, (fk, f) in enumerate(zip(summary["filter_key"], summary["filter"], strict=True))
               if n in (fk, f, labels.get(fk))]
        if not hit:
            have = ", ".join(dict.fromkeys(summary["filter"])) or "(none)"
            raise ConfigError(f"{option} {n!r}: no row of this run is that filter; it has: {have}")
        keep += [i for i in hit if i not in keep]
    return summary.iloc[sorted(keep)]


def _sort_rows(g, sort: str | None, view: str):
    if not sort:
        return g
    c = parse_columns(sort, option="sort")[0]
    col, cell = column_spec(c, "per-frame" if c.startswith("mean_") else view)
    vals = [cell(r)[1] for _, r in g.iterrows()]
    desc = col.best != "min"
    order = sorted(range(len(vals)), key=lambda i: (math.isnan(vals[i]), -vals[i] if desc and not math.isnan(vals[i])
                                                     else (vals[i] if not math.isnan(vals[i]) else 0)))
    return g.iloc[order]


def view_tables(g, view: str, columns, labels: dict[str, str], sort: str | None = None) -> Table:
    """One view (``per-frame`` or ``pooled``) of summary rows ``g`` of one dataset as a
    :class:`snowbench.report.render.Table` (one renderer for text, Markdown, LaTeX, CSV)."""
    labelled = bool(g["labelled"].all()) if len(g) else True
    cols = [c for c in columns if labelled or not _is_label_column(c)]
    if not cols:
        cols = list(RUN_COLUMNS)
    specs = [s for s in (column_spec(c, view) for c in cols) if s is not None]
    t = Table([Col("Method")] + [s[0] for s in specs])
    for _, r in _sort_rows(g, sort, view).iterrows():
        t.add([labels.get(r["filter_key"], r["filter"]) + _marker(r), *(cell(r) for _, cell in specs)])
    return t


def format_table(header: list[str], rows: list[list[str]]) -> str:
    """Plain aligned text of ``rows`` under ``header`` (first column left, the others right)."""
    t = Table([Col(str(h), align="l" if i == 0 else "r") for i, h in enumerate(header)])
    for r in rows:
        t.add([str(c) for c in r])
    return t.text()


def in_sample_footnotes(g, labels: dict[str, str] | None = None) -> list[str]:
    """One line per marked row of summary rows ``g``: marker, method, what overlaps."""
    lines = []
    for _, r in g.iterrows():
        m = _marker(r)
        if m:
            label = (labels or {}).get(r["filter_key"], r["filter"])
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


def _dataset_defaults(name: str) -> dict:
    """The dataset class's constructor defaults ({} when it cannot be loaded)."""
    import inspect

    from snowbench.registry import datasets

    try:
        sig = inspect.signature(datasets.get(name).__init__)
    except Exception:  # unavailable plugin, odd class: the title then names every parameter
        return {}
    return {k: p.default for k, p in sig.parameters.items() if p.default is not inspect.Parameter.empty}


def dataset_title(meta: dict, key: str, full_root: bool = False) -> str:
    """``wads (wads-mini, split val)`` from a manifest's ``datasets[key]`` entry: the dataset's
    name, its root's last folder (``full_root``: the whole path) and every parameter that
    differs from the dataset's default. The key (a hash of every parameter) stays in the CSV
    files and the manifest; a title never shows it (without a name: ``dataset``)."""
    if not meta or not meta.get("name"):
        return "dataset"
    params = dict(meta.get("params") or {})
    defaults = _dataset_defaults(str(meta["name"]))
    root = str(params.get("root") or "")
    bits = [(root if full_root else (Path(root.rstrip("/\\")).name or root))] if root else []
    params.pop("root", None)
    for k, v in params.items():
        if k in defaults and defaults[k] == v or (not defaults and v is None):
            continue
        if k == "dedup":
            bits.append("dedup" if v else "no dedup")
            continue
        if isinstance(v, (list, tuple)):
            v = ",".join(map(str, v)) if len(v) <= 4 else f"{v[0]}…{v[-1]} ({len(v)})"
        bits.append(f"{k} {v}")
    return f"{meta['name']} ({', '.join(bits)})" if bits else str(meta["name"])


def dataset_titles(datasets: dict) -> dict[str, str]:
    """``{key: title}`` for a manifest's ``datasets``. Titles two keys would share name the
    whole root path instead of its last folder, and, if still shared, get a number (#1, #2)."""
    datasets = datasets or {}
    titles = {k: dataset_title(m, k) for k, m in datasets.items()}
    for k in list(titles):
        if list(titles.values()).count(titles[k]) > 1:
            titles[k] = dataset_title(datasets[k], k, full_root=True)
    out, seen = {}, {}
    for k, t in titles.items():
        if list(titles.values()).count(t) > 1:
            seen[t] = seen.get(t, 0) + 1
            t = f"{t} #{seen[t]}"
        out[k] = t
    return out


FORMATS = ("table", "md", "csv", "json", "latex")


def _view_title(name: str, n: int, view: str, labelled: bool) -> str:
    if view == "per-frame":
        title = (f"{name}: {n} scans, per-frame (macro: mean ± std over scans; 'F of means' = F from mean P and R "
                 f"as in the seed paper; mean F1 = mean of per-frame F1; IoU per-frame mean)")
    else:
        title = f"{name}: {n} scans, pooled (micro: one confusion matrix over all points)"
    if not labelled:
        title = f"{name}: {n} scans — no labels: runtime and removed fraction only"
    return title


def format_summary(summary, titles: dict[str, str] | None = None, filters: dict | None = None, *,
                   fmt: str = "table", columns=None, sort: str | None = None, select: str | None = None) -> str:
    """Every dataset of ``summary`` (a :func:`snowbench.results.summarize` table), per-frame and
    pooled views (unlabelled datasets: one table of runtime and removed fraction).

    ``titles`` names each dataset key (:func:`dataset_titles` of the run's manifest);
    ``filters`` (the manifest's ``filters``) names each row by :func:`filter_label`;
    ``fmt`` is one of :data:`FORMATS`; ``columns`` (:func:`parse_columns`; default
    :func:`default_columns`), ``sort`` (a column, best first) and ``select`` (comma-separated
    filter names or keys) choose what is shown. ``json``: a list with one object per row and
    every ``summary.csv`` field, plus ``label`` and ``dataset_title``.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"unknown format {fmt!r}; choose from {', '.join(FORMATS)}")
    if summary is None or len(summary) == 0:
        return "[]" if fmt == "json" else "(no results)"
    columns = list(columns) if columns is not None else list(default_columns())
    labels = row_labels(summary, filters)
    summary = select_rows(summary, select, labels)
    if sort:
        parse_columns(sort, option="sort")  # an unknown column is named before anything is printed
    if fmt == "json":
        return _json(summary, titles, labels, sort)
    blocks, csv_rows = [], []
    for dkey, g in summary.groupby("dataset_key", sort=False):
        name = (titles or {}).get(dkey, str(g["dataset"].iloc[0]))
        labelled = bool(g["labelled"].all())
        n = int(g["n_scans"].max())
        views = ("per-frame", "pooled") if labelled else ("per-frame",)
        for view in views:
            if fmt == "csv":  # one table of numbers over every dataset and view, canonical column names
                csv_rows += _csv_rows(g, view, columns, labels, sort, name, dkey)
                continue
            t = view_tables(g, view, columns, labels, sort)
            t.caption = _view_title(name, n, view, labelled)
            notes = (in_sample_footnotes(g, labels) + mixed_machines_note(g)) if view == views[-1] else []
            blocks.append(_render_view(t, notes, fmt))
    if fmt == "csv":
        return _csv(csv_rows)
    return "\n\n".join(blocks)


def _render_view(t: Table, notes: list[str], fmt: str) -> str:
    """One captioned view table with its notes, as ``fmt`` (table, md or latex) shows it."""
    if fmt == "md":
        return "\n".join([f"**{t.caption}**", "", t.markdown(), *([""] + [f"> {x}" for x in notes] if notes else [])])
    if fmt == "latex":
        return t.latex().rstrip("\n") + ("".join(f"\n% {x}" for x in notes))
    return "\n".join([t.caption, t.text(), *notes])


def _csv_rows(g, view, columns, labels, sort, name, dkey) -> list[dict]:
    labelled = bool(g["labelled"].all())
    cols = [c for c in columns if labelled or not _is_label_column(c)] or list(RUN_COLUMNS)
    out = []
    for _, r in _sort_rows(g, sort, view).iterrows():
        row = {"dataset": name, "dataset_key": dkey, "view": view, "method": labels.get(r["filter_key"], r["filter"]),
               "filter_key": r["filter_key"], "in_sample_marker": _marker(r)}
        for c in cols:
            spec = column_spec(c, view)
            if spec is None:
                continue
            head, cell = spec
            row[c] = _plain(cell(r)[1])
            if "± std" in head.name:
                base = c[5:] if c.startswith("mean_") else c
                row[f"{c}_std"] = _plain(_val(r.get(f"{base}_std")))
        out.append(row)
    return out


def _csv(rows: list[dict]) -> str:
    import csv
    import io

    fields = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue().rstrip("\n")


def _json(summary, titles, labels, sort) -> str:
    import json

    rows = []
    groups = [g for _, g in summary.groupby("dataset_key", sort=False)]
    for g in groups:
        if sort:
            g = _sort_rows(g, sort, "pooled" if bool(g["labelled"].all()) else "per-frame")
        for _, r in g.iterrows():
            d = {k: _plain(v) for k, v in r.items()}
            d["label"] = labels.get(r["filter_key"], r["filter"])
            d["dataset_title"] = (titles or {}).get(r["dataset_key"], str(r["dataset"]))
            rows.append(d)
    return json.dumps(rows, indent=1, allow_nan=False)


def _plain(v):
    """A JSON value: numpy scalars as Python, NaN as null."""
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
