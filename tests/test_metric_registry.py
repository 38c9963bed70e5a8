"""A count metric is one entry of snowbench.metrics.METRICS: register_metric() makes it appear
in summaries, run/show tables, the report, compare and as a sweep objective, with values
recomputed here independently (scikit-learn, numpy on the stored counts)."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pandas as pd
import pytest
from reportkit import write_run

from snowbench import metrics as M
from snowbench.cli import main
from snowbench.report import compare
from snowbench.report.build import build_report
from snowbench.results import load_run
from snowbench.sweep import format_frontier, frontier_table, parse_objective


@pytest.fixture
def added():
    """F2 (named f2, as `--metrics f2` always could) and a toy metric that needs tn: the
    negative predictive value tn / (tn + fn), printed as mean ± std per frame."""
    f2 = M.register_metric("f2", "F2", lambda tp, fp, fn, tn: (5 * tp, 5 * tp + 4 * fn + fp))
    npv = M.register_metric("npv", "NPV", lambda tp, fp, fn, tn: (tn, tn + fn), aliases=("negpv",), tolerance=0.002)
    yield f2, npv
    M.unregister_metric("npv")
    M.unregister_metric("f2")


def _labels_of(c):
    """(y_true, y_pred) bool arrays with the counts of records row/sum ``c``."""
    tp, fp, fn, tn = (int(c[k]) for k in ("tp", "fp", "fn", "tn"))
    y = np.r_[np.ones(tp), np.zeros(fp), np.ones(fn), np.zeros(tn)].astype(bool)
    p = np.r_[np.ones(tp + fp), np.zeros(fn + tn)].astype(bool)
    return y, p


def _expected(rec, fk):
    """Independent values of filter ``fk`` on the labelled toy dataset: sklearn's F2 and numpy's
    NPV, pooled, per-frame mean and std, and F2 of the mean P and mean R."""
    sk = pytest.importorskip("sklearn.metrics")
    g = rec[(rec["filter_key"] == fk) & (rec["dataset_key"] == "toy")]
    tot = g[["tp", "fp", "fn", "tn"]].sum()
    y, p = _labels_of(tot)
    npv = (g["tn"] / (g["tn"] + g["fn"])).to_numpy(float)
    prec = (g["tp"] / (g["tp"] + g["fp"])).to_numpy(float)
    rcl = (g["tp"] / (g["tp"] + g["fn"])).to_numpy(float)
    pm, rm = np.nanmean(prec), np.nanmean(rcl)
    return {"f2_pooled": sk.fbeta_score(y, p, beta=2), "npv_pooled": tot["tn"] / (tot["tn"] + tot["fn"]),
            "npv_mean": np.nanmean(npv), "npv_std": np.nanstd(npv, ddof=1), "f2_of_means": 5 * pm * rm / (4 * pm + rm)}


def _no_figures(monkeypatch, tmp_path) -> dict:
    """Skip drawing the report's figures (this test reads its tables); what each figure
    function was given is kept."""
    from snowbench.report import plots

    seen = {}
    for name in ("pr_scatter", "fbeta_vs_hz", "range_bin_plot", "per_scan_plot", "bev_plot", "pr_curve_plot"):
        def fake(*args, _name=name, **kw):
            seen.setdefault(_name, []).append(args)
            path = tmp_path / f"{_name}.png"
            path.write_bytes(b"")
            return path
        monkeypatch.setattr(plots, name, fake)
    return seen


def test_registered_metric_is_in_summary_tables_report_compare_and_sweep(added, tmp_path, capsys, monkeypatch):
    run = write_run(tmp_path / "run")
    rec = pd.read_csv(run / "records.csv")
    fk = "lowint-11111111"
    want = _expected(rec, fk)
    # summary.csv columns (the stored summary and show's) hold it
    summ = load_run(run).summary()
    row = summ[(summ["filter_key"] == fk) & (summ["dataset_key"] == "toy")].iloc[0]
    for k in ("f2_pooled", "npv_pooled", "npv_mean", "npv_std", "f2_of_means"):
        assert row[k] == pytest.approx(want[k]), k
    # `show`: default table columns, per-frame and pooled, by name and by alias
    assert main(["show", str(run)]) == 0
    text = capsys.readouterr().out
    assert "F2 of means" in text and "NPV ± std" in text
    assert main(["show", str(run), "--format", "csv", "--metrics", "negpv,f2", "--sort", "npv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    got = {r["view"]: r for r in rows if r["filter_key"] == fk and r["dataset_key"] == "toy"}
    assert float(got["per-frame"]["npv"]) == pytest.approx(want["npv_mean"])
    assert float(got["per-frame"]["npv_std"]) == pytest.approx(want["npv_std"])
    assert float(got["per-frame"]["f2"]) == pytest.approx(want["f2_of_means"])
    assert float(got["pooled"]["f2"]) == pytest.approx(want["f2_pooled"])
    # the report: per-frame and pooled tables, bootstrap CIs, paired differences
    figures = _no_figures(monkeypatch, tmp_path)
    res = build_report([run], tmp_path / "rep", html=False, n_resamples=20, quiet=True)
    assert {"npv", "f2"} <= set(figures["per_scan_plot"][0][1])  # panels of the labelled dataset's figure
    tab = tmp_path / "rep" / "tables"
    per_frame = (tab / "toy_per_frame.csv").read_text().splitlines()[0]
    pooled = (tab / "toy_pooled.csv").read_text().splitlines()[0]
    assert "F2 of means" in per_frame and "NPV ± std" in per_frame
    assert "F2 [95% CI]" in pooled and "NPV [95% CI]" in pooled
    summ = pd.read_csv(tab / "toy_summary.csv")
    assert {"f2_ci_lo", "npv_ci_hi"} <= set(summ.columns)
    assert "d_npv" in pd.read_csv(tab / "toy_paired.csv").columns
    assert "NPV [95% CI]" in res["markdown"].read_text()
    # compare: its checks, its tolerance, --tol takes it
    base = write_run(tmp_path / "base")
    moved = write_run(tmp_path / "moved", tweak=lambda f, d, i, r: r.update(tn=r["tn"] - 6, fp=r["fp"] + 6)
                      if f == "rand-22222222" and d == "toy" and r["tn"] is not None else None)
    checks = compare.compare_runs(base, moved, quiet=True)
    npv_rows = [c for c in checks if c.check == "npv" and c.filter == "rand"]
    assert npv_rows and all(c.tolerance == "±0.002" for c in npv_rows)
    assert any(c.check == "f2" for c in checks)
    assert compare._parse_tol(["npv=0.5"]) == {"npv": 0.5}
    # sweep: an objective; scores and the frontier from the stored counts
    obj = parse_objective("npv")
    assert obj.metric == "npv"
    spec = {"params": ["p"], "configs": [{}, {}, {}], "filter_keys": list(rec["filter_key"].unique()), "defaults": {},
            "default_index": 0, "filter": "x", "dataset": {"name": "toy"}, "tune_split": "t", "n_tune_scans": 4}
    df = frontier_table(write_run(tmp_path / "tune", unlabelled=False), spec, obj)
    tot = rec[rec["dataset_key"] == "toy"].groupby("filter_key")[["tn", "fn"]].sum()
    npv = tot["tn"] / (tot["tn"] + tot["fn"])
    assert dict(zip(df["filter_key"], df["objective"], strict=True)) == pytest.approx(npv.to_dict())
    assert df["filter_key"].iloc[0] == npv.idxmax()
    assert "NPV (objective)" in format_frontier(df, spec, obj, 0)
    assert parse_objective("f2").metric == "f2"


def test_registered_metric_reaches_run_and_help(added, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--filters", "none,random", "--dataset", "toy", "--executor", "serial", "--quiet",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "NPV ± std" in text and "F2 of means" in text
    assert {"npv_pooled", "npv_mean", "f2_of_means"} <= set(pd.read_csv(out / "summary.csv").columns)
    with pytest.raises(SystemExit):
        main(["show", "--help"])
    assert "fnr, npv, f<beta>" in " ".join(capsys.readouterr().out.split())
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    assert "f5, iou, f2, npv or f<beta>" in " ".join(capsys.readouterr().out.split())
    assert main(["show", str(out), "--format", "json"]) == 0
    assert "npv_pooled" in json.loads(capsys.readouterr().out)[0]


def test_unregistered_metric_is_gone_and_bad_entries_are_refused(capsys):
    m = M.register_metric("npv", "NPV", lambda tp, fp, fn, tn: (tn, tn + fn))
    assert "npv" in M.default_metrics() and "npv" in compare.label_metrics()
    M.unregister_metric(m.name)
    assert "npv" not in M.default_metrics()
    with pytest.raises(ValueError, match="unknown objective 'npv'"):
        parse_objective("npv")
    with pytest.raises(M.MetricError, match="is taken"):
        M.register_metric("precision", "P", lambda tp, fp, fn, tn: (tp, tp + fp))
    with pytest.raises(M.MetricError, match="is taken"):
        M.register_metric("ms", "ms", lambda tp, fp, fn, tn: (tp, tp + fp))
    with pytest.raises(M.MetricError, match="lower-is-better"):
        M.register_metric("fdr", "FDR", lambda tp, fp, fn, tn: (fp, fp + tp), higher_is_better=False,
                          shown_in=("objective",))
    with pytest.raises(M.MetricError, match="must return"):
        M.register_metric("bad", "Bad", lambda tp, fp, fn, tn: tp)
    # lower-is-better: every place but the sweep objective by default
    fdr = M.register_metric("fdr", "FDR", lambda tp, fp, fn, tn: (fp, fp + tp), higher_is_better=False)
    try:
        assert "objective" not in fdr.shown_in and "fdr" in compare.label_metrics()
    finally:
        M.unregister_metric("fdr")
