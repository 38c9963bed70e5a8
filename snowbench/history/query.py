"""What ``snowbench history`` computes from the history file: run lists, trends and drift checks.

Run order ("commit order"): by the committer time of each run's git commit when it was known
at recording time, else by the run's start time (to the second); ties by start time, then by
the order the runs were recorded in. A
*configuration* is one filter key (name and parameter hash) on one dataset key.
"""

from __future__ import annotations

import json
import math
import subprocess
from dataclasses import dataclass, field

from snowbench.errors import ConfigError

__all__ = ["COUNT_COLUMNS", "Drift", "runs_table", "trend", "check", "metric_column", "commits_in_range"]

COUNT_COLUMNS = ("n_points", "n_pred_snow", "n_label_snow", "tp", "fp", "fn", "tn", "ignored")

_CONFIGS_SQL = """
SELECT c.run_id, c.filter_key, c.filter, c.params_hash, c.params, c.dataset_key, c.dataset, c.dataset_fingerprint,
       c.n_scans, c.n_failed, r.started_at, r.status, r.git_commit, r.git_dirty, r.commit_time, r.machine_id, r.seq
FROM configs c JOIN runs r USING (run_id)
"""


def _ordered(df):
    """``df`` (rows with started_at, commit_time, seq) in commit order."""
    import pandas as pd

    start = pd.to_datetime(df["started_at"], utc=True, errors="coerce")
    key = df["commit_time"].astype("float64").where(df["commit_time"].notna(), start.astype("int64") / 1e9)
    return df.assign(_order=key, _start=start).sort_values(["_order", "_start", "seq"], kind="stable") \
        .drop(columns=["_order", "_start"]).reset_index(drop=True)


def commits_in_range(spec: str, cwd=None) -> set[str]:
    """Full hashes of ``git rev-list SPEC`` (``A..B``, or one commit and its ancestors)."""
    try:
        out = subprocess.run(["git", "rev-list", spec], cwd=cwd, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as exc:
        raise ConfigError(f"--commits {spec}: git is not available ({exc})") from None
    if out.returncode != 0:
        why = out.stderr.strip().splitlines()[0] if out.stderr.strip() else "git failed"
        raise ConfigError(f"--commits {spec}: not a commit range git knows here ({why})")
    return set(out.stdout.split())


def _same_value(stored, given: str) -> bool:
    """``given`` (command-line text) names the stored parameter value: as JSON (``3`` is 3.0,
    ``null`` is None, ``[1,2]`` a list) or as the text itself."""
    try:
        parsed = json.loads(given)
    except ValueError:
        parsed = given
    if isinstance(parsed, (int, float)) and isinstance(stored, (int, float)) and not isinstance(stored, bool):
        return float(parsed) == float(stored)
    return parsed == stored or str(stored) == given


def _param_matches(params_json: str, wanted: dict) -> bool:
    params = json.loads(params_json or "{}")
    return all(k in params and _same_value(params[k], v) for k, v in wanted.items())


def parse_params(items) -> dict:
    """``KEY=VALUE`` strings as a dict; a malformed one is a ConfigError naming it."""
    out = {}
    for it in items or []:
        key, eq, val = str(it).partition("=")
        if not eq or not key:
            raise ConfigError(f"--param {it!r}: expected KEY=VALUE (a filter parameter as stored in the run)")
        out[key.split(".", 1)[-1]] = val
    return out


def configs(h, filter=None, dataset=None, params=None, machine=None, commits=None):
    """Configuration rows of every recorded run that match, in commit order."""
    df = h.frame(_CONFIGS_SQL)
    if filter:
        df = df[(df["filter"] == filter) | (df["filter_key"] == filter)]
    if dataset:
        df = df[(df["dataset"] == dataset) | (df["dataset_key"] == dataset)]
    if machine:
        df = df[df["machine_id"] == machine]
    if commits is not None:
        df = df[df["git_commit"].isin(commits)]
    if params:
        df = df[[_param_matches(p, params) for p in df["params"]]]
    return _ordered(df)


def runs_table(h, **filters):
    """One row per matching run (commit order): commit, machine, status, filters, datasets."""
    import pandas as pd

    df = configs(h, **filters)
    rows = []
    for rid, g in df.groupby("run_id", sort=False):
        r = g.iloc[0]
        commit = _commit_label(r["git_commit"], r["git_dirty"])
        rows.append({"run_id": rid, "started_at": r["started_at"], "commit": commit, "machine": r["machine_id"],
                     "status": r["status"], "filters": ",".join(dict.fromkeys(g["filter"])),
                     "datasets": ",".join(dict.fromkeys(g["dataset"]))})
    return pd.DataFrame(rows, columns=["run_id", "started_at", "commit", "machine", "status", "filters", "datasets"])


def _commit_label(commit, dirty) -> str:
    """The first 10 hex digits of ``commit`` ("?" when unknown), ``+dirty`` when the tree had changes."""
    is_dirty = dirty is not None and not (isinstance(dirty, float) and math.isnan(dirty)) and bool(dirty)
    return (commit[:10] if isinstance(commit, str) else "?") + ("+dirty" if is_dirty else "")


def metric_column(h, metric: str) -> str:
    """The summary column of ``metric``: itself when stored, else ``<metric>_pooled``; a count
    column (``tp``, ``fp`` ... summed over scans) stays as it is."""
    if metric in COUNT_COLUMNS:
        return metric
    names = {r[0] for r in h.con.execute("SELECT DISTINCT name FROM summary").fetchall()}
    for cand in (metric, f"{metric}_pooled"):
        if cand in names:
            return cand
    shown = ", ".join(sorted(n for n in names if n.endswith("_pooled"))) or "none recorded"
    raise ConfigError(f"--metric {metric!r}: not a summary column of the history (pooled metrics: {shown}; "
                      f"or a count: {', '.join(COUNT_COLUMNS)})")


def _values(h, rows, column: str) -> list[float]:
    """``column`` of each (run_id, filter_key, dataset_key) row of ``rows``."""
    out = []
    for _, r in rows.iterrows():
        key = [r["run_id"], r["filter_key"], r["dataset_key"]]
        if column in COUNT_COLUMNS:
            v = h.con.execute(f"SELECT sum({column}) FROM records WHERE run_id = ? AND filter_key = ? AND dataset_key = ? "
                              "AND status = 'ok'", key).fetchone()[0]
        else:
            got = h.con.execute("SELECT value FROM summary WHERE run_id = ? AND filter_key = ? AND dataset_key = ? AND name = ?",
                                [*key, column]).fetchone()
            v = got[0] if got else None
        out.append(math.nan if v is None else float(v))
    return out


def latency_ratio(h, run_id: str, filter_key: str, dataset_key: str, reference: str) -> float:
    """Median latency of ``filter_key`` over the median latency of the filter ``reference``
    (name or key) on the same dataset in the same run; NaN when the run has no such filter."""
    q = "SELECT value FROM summary WHERE run_id = ? AND dataset_key = ? AND name = 'ms_median' AND filter_key = ?"
    own = h.con.execute(q, [run_id, dataset_key, filter_key]).fetchone()
    ref = h.con.execute(
        "SELECT s.value FROM summary s JOIN configs c USING (run_id, filter_key, dataset_key) WHERE s.run_id = ? "
        "AND s.dataset_key = ? AND s.name = 'ms_median' AND (c.filter = ? OR c.filter_key = ?) ORDER BY c.filter_key LIMIT 1",
        [run_id, dataset_key, reference, reference]).fetchone()
    if not own or not ref or own[0] is None or ref[0] is None or ref[0] <= 0:
        return math.nan
    return float(own[0]) / float(ref[0])


def trend(h, metric: str, reference: str | None = None, **filters):
    """Per configuration, its runs in commit order with ``metric`` (and the latency ratio to
    ``reference``): a DataFrame with one row per (configuration, run)."""
    column = metric_column(h, metric)
    df = configs(h, **filters)
    df = df.assign(value=_values(h, df, column), metric=column)
    if reference:
        df["latency_ratio"] = [latency_ratio(h, r["run_id"], r["filter_key"], r["dataset_key"], reference) for _, r in df.iterrows()]
    df["commit_short"] = [_commit_label(c, d) for c, d in zip(df["git_commit"], df["git_dirty"], strict=True)]
    return df


@dataclass
class Drift:
    """One configuration's newest run against its baseline."""

    filter_key: str
    dataset_key: str
    newest: str
    baseline: str | None
    lines: list[str] = field(default_factory=list)   # one per drift beyond tolerance
    notes: list[str] = field(default_factory=list)   # what could not be checked


def _scan_counts(h, run_id, fk, dk):
    return h.frame(f"SELECT scan_index, status, {', '.join(COUNT_COLUMNS)} FROM records WHERE run_id = ? AND filter_key = ? "
                   "AND dataset_key = ?", [run_id, fk, dk]).set_index("scan_index").sort_index()


def _count_drifts(h, new, base, count_tol: int) -> list[str]:
    a, b = _scan_counts(h, base["run_id"], base["filter_key"], base["dataset_key"]), \
        _scan_counts(h, new["run_id"], new["filter_key"], new["dataset_key"])
    where = f"{new['filter_key']} on {new['dataset_key']}"
    lines = []
    if set(a.index) != set(b.index):
        lines.append(f"{where}: scans differ ({len(b)} scans in {new['run_id']}, {len(a)} in baseline {base['run_id']})")
    common = a.index.intersection(b.index)
    a, b = a.loc[common], b.loc[common]
    changed = (a["status"] != b["status"])
    if changed.any():
        lines.append(f"{where}: scan status changed on {int(changed.sum())} of {len(common)} scans "
                     f"({new['run_id']} vs baseline {base['run_id']})")
    for c in COUNT_COLUMNS:
        x, y = a[c].astype("float64"), b[c].astype("float64")
        both = x.notna() & y.notna()
        diff = (y[both] - x[both]).abs()
        bad = int((diff > count_tol).sum()) + int((x.isna() != y.isna()).sum())
        if bad:
            lines.append(f"{where}: {c} differs on {bad} of {len(common)} scans (total {x.sum():.0f} -> {y.sum():.0f}, "
                         f"tolerance {count_tol} per scan; {new['run_id']} vs baseline {base['run_id']})")
    return lines


def _metric_drifts(h, new, base, metrics, metric_tol: float) -> list[str]:
    lines = []
    for m in metrics:
        col = metric_column(h, m)
        if col in COUNT_COLUMNS:
            continue  # counts are compared scan by scan
        (va,), (vb,) = _values(h, base.to_frame().T, col), _values(h, new.to_frame().T, col)
        if (math.isnan(va) != math.isnan(vb)) or (not math.isnan(va) and abs(vb - va) > metric_tol):
            lines.append(f"{new['filter_key']} on {new['dataset_key']}: {col} {va:.6g} -> {vb:.6g} (tolerance {metric_tol:g}; "
                         f"{new['run_id']} vs baseline {base['run_id']})")
    return lines


def _median_ms(h, run_id, fk, dk) -> float:
    got = h.con.execute("SELECT value FROM summary WHERE run_id = ? AND filter_key = ? AND dataset_key = ? AND name = 'ms_median'",
                        [run_id, fk, dk]).fetchone()
    return math.nan if not got or got[0] is None else float(got[0])


def _latency_drift(h, rows, reference: str, window: int, latency_tol: float, min_ms: float) -> tuple[list[str], list[str]]:
    import numpy as np

    new = rows.iloc[-1]
    where = f"{new['filter_key']} on {new['dataset_key']}"
    ms = _median_ms(h, new["run_id"], new["filter_key"], new["dataset_key"])
    if not ms >= min_ms:
        return [], [f"{where}: latency not checked (median {ms:.3g} ms, under {min_ms:g} ms)"]
    same = rows.iloc[:-1]
    same = same[same["machine_id"] == new["machine_id"]].tail(window)
    ratio = latency_ratio(h, new["run_id"], new["filter_key"], new["dataset_key"], reference)
    past = [latency_ratio(h, r["run_id"], r["filter_key"], r["dataset_key"], reference) for _, r in same.iterrows()]
    past = [p for p in past if not math.isnan(p)]
    if math.isnan(ratio) or not past:
        return [], [f"{where}: latency not checked (no earlier run with reference filter {reference!r} on machine "
                    f"{new['machine_id']})"]
    med = float(np.median(past))
    if med > 0 and abs(ratio / med - 1.0) > latency_tol:
        return [f"{where}: latency ratio to {reference} {ratio:.3g} vs median {med:.3g} of the last {len(past)} run(s) on "
                f"machine {new['machine_id']} ({ratio / med - 1.0:+.0%}, tolerance ±{latency_tol:.0%}; {new['run_id']})"], []
    return [], []


def check(h, metrics=("f1",), count_tol: int = 0, metric_tol: float = 0.0, reference: str | None = None,
          window: int = 5, latency_tol: float = 0.25, min_ms: float = 1.0, **filters) -> list[Drift]:
    """Each configuration's newest run against the previous one (counts scan by scan within
    ``count_tol``, ``metrics`` within ``metric_tol`` absolute) and, with ``reference``, its
    latency ratio against the median of the last ``window`` earlier runs on the same machine
    (relative bound ``latency_tol``; configurations whose newest median latency is under
    ``min_ms`` milliseconds are not checked: timer noise)."""
    df = configs(h, **filters)
    out = []
    for (fk, dk), rows in df.groupby(["filter_key", "dataset_key"], sort=True):
        rows = rows.reset_index(drop=True)
        new = rows.iloc[-1]
        d = Drift(fk, dk, new["run_id"], rows.iloc[-2]["run_id"] if len(rows) > 1 else None)
        if len(rows) < 2:
            d.notes.append(f"{fk} on {dk}: one run only ({new['run_id']}); nothing to compare")
            out.append(d)
            continue
        base = rows.iloc[-2]
        if base["dataset_fingerprint"] != new["dataset_fingerprint"]:
            d.notes.append(f"{fk} on {dk}: the data changed (fingerprint {base['dataset_fingerprint']} -> {new['dataset_fingerprint']})")
        d.lines += _count_drifts(h, new, base, count_tol)
        d.lines += _metric_drifts(h, new, base, metrics, metric_tol)
        if reference:
            lines, notes = _latency_drift(h, rows, reference, window, latency_tol, min_ms)
            d.lines += lines
            d.notes += notes
        out.append(d)
    return out
