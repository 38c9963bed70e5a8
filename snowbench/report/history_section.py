"""The "History" section of ``snowbench report``: earlier recorded runs of the report's
configurations, from the DuckDB run history (:mod:`snowbench.history`, docs/history.md).

For each labelled dataset of the report, every configuration (filter key on that dataset key)
of the report that the history holds in at least two runs gets its runs in commit order
(:func:`snowbench.history.query.trend`, the order of ``snowbench history trend``): the pooled
metric (F1 by default) and the median latency as a ratio to a reference filter's median latency
in the same run (absolute times are comparable only on one machine). A table (the newest
``max_rows`` runs of each configuration) and a PNG (every run, :func:`snowbench.history.plot.plot_trend`)
per dataset. With no history file: nothing; with a file that holds no configuration of the
report's labelled datasets in two runs: one line saying so. A history that cannot be read (corrupt, newer schema,
locked too long) is a warning on stderr and no section; the report is built all the same.
"""

from __future__ import annotations

import math
import re
import sys
from pathlib import Path

__all__ = ["history_section", "reference_filter"]

MAX_ROWS = 20


def reference_filter(comp, reference: str | None = None) -> str | None:
    """``reference``, else the name of the report's first filter (first run, manifest order)."""
    if reference:
        return reference
    first = next(iter(comp.methods.values()), None)
    return None if first is None else first.filter


def _trend_of(h, dkey: str, keys: set[str], metric: str, reference: str | None):
    """Rows of ``trend`` on ``dkey`` for the filter keys ``keys`` that have >= 2 runs, or None."""
    from snowbench.errors import ConfigError
    from snowbench.history.query import trend

    try:
        df = trend(h, metric, reference=reference, dataset=dkey)
    except ConfigError:  # the metric was never recorded
        return None
    df = df[df["filter_key"].isin(keys)]
    df = df[df.groupby("filter_key")["run_id"].transform("nunique") >= 2]
    return df if len(df) else None


def _read(path: Path, comp, dkeys, metric: str, reference: str | None) -> dict | None:
    """{dataset key: trend rows} of the report's labelled datasets; None when unreadable."""
    from snowbench.history.store import HistoryError, open_history

    keys = {m.filter_key for m in comp.methods.values()}
    try:
        with open_history(path) as h:
            got = {d: _trend_of(h, d, keys, metric, reference) for d in dkeys if comp.labelled(d)}
    except HistoryError as exc:
        print(f"snowbench report: warning: no history section: {str(exc).splitlines()[0]}", file=sys.stderr)
        return None
    return {d: df for d, df in got.items() if df is not None}


def _fmt(v, digits: int = 3) -> tuple[str, float | None]:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ("n/a", None)
    return (f"{float(v):.{digits}f}", float(v))


def _table(df, title: str, reference: str | None, report_runs: set[str], max_rows: int):
    from snowbench.report.render import Col, Table

    metric = str(df["metric"].iloc[0])
    cols = [Col("Filter", align="l"), Col("Commit", align="l"), Col("Run", align="l"), Col("Machine", align="l"),
            Col(metric)]
    if reference:
        cols.append(Col(f"Latency / {reference}"))
    cols.append(Col("In this report", align="l"))
    t = Table(cols, caption=f"{title}: {metric} per recorded run, in commit order")
    shown = df.groupby("filter_key", sort=False, group_keys=False).tail(max_rows)
    for fk, g in shown.groupby("filter_key", sort=True):
        for _, r in g.iterrows():
            cells = [fk, r["commit_short"], r["run_id"], str(r["machine_id"] or "?"), _fmt(r["value"], 4)]
            if reference:
                cells.append(_fmt(r.get("latency_ratio"), 3))
            cells.append("yes" if r["run_id"] in report_runs else "")
            t.add(cells)
    if len(shown) < len(df):
        t.notes.append(f"The newest {max_rows} runs of each configuration; the figure shows all {len(df)} rows.")
    t.notes.append("Commit order: by the committer time of each run's commit (docs/history.md). "
                   + (f"Latency / {reference}: the filter's median latency over {reference}'s in the same run "
                      "(n/a: that run has no such filter)." if reference else ""))
    return t


def history_section(doc, comp, dkeys, history, fig_dir, titles=None, reference: str | None = None,
                    metric: str = "f1", max_rows: int = MAX_ROWS) -> list[Path]:
    """Add the history section for the datasets ``dkeys`` to ``doc``; the figures written.

    ``history`` is the history file (nothing is added when it does not exist), ``reference`` the
    filter of the latency ratio (default: :func:`reference_filter`), ``metric`` a summary column
    or metric name as in ``snowbench history trend --metric``.
    """
    from snowbench.history.plot import plot_trend

    path = Path(history)
    if not path.exists():
        return []
    reference = reference_filter(comp, reference)
    trends = _read(path, comp, dkeys, metric, reference)
    if trends is None:
        return []
    if not trends:
        doc.p(f"Run history `{path}`: no filter of this report has two recorded runs on a labelled dataset yet.")
        return []
    doc.h(2, "History")
    doc.p(f"From the run history `{path}`: every recorded run of this report's configurations "
          "(filter key on dataset key) that has at least two, in commit order (`snowbench history trend`).")
    report_runs = {r.manifest.get("run_id", Path(r.path).name) for r in comp.runs}
    figures = []
    for dkey, df in trends.items():
        title = (titles or {}).get(dkey, dkey)
        doc.h(3, f"{title}: trend")
        doc.table(_table(df, title, reference, report_runs, max_rows))
        slug = re.sub(r"[^A-Za-z0-9._-]+", "_", str(dkey)).strip("_") or "dataset"
        fig = plot_trend(df, Path(fig_dir) / f"{slug}_history.png", reference)
        doc.img(fig, f"{title}: {df['metric'].iloc[0]} per run in commit order"
                + (f", and latency as a ratio to {reference} in the same run" if reference else ""))
        figures.append(fig)
    return figures
