"""Metric formulas live in snowbench.metrics only: every other module's numbers equal
snowbench.metrics on the same counts, and sklearn agrees with the formulas themselves."""

import ast
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from snowbench import metrics as M
from snowbench.report import compare, stats
from snowbench.results import summarize

ROOT = Path(__file__).resolve().parents[1]
COUNT_NAMES = {"tp", "fp", "fn", "tn"}


def _random_counts(rng, n):
    out = []
    for _ in range(n):
        tp, fp, fn, tn = (int(v) for v in rng.integers(0, 40, 4))
        if rng.random() < 0.2:  # undefined cases: no prediction, no snow
            tp = fp = 0
        out.append(M.Counts(tp, fp, fn, tn))
    return out


def _same(a, b):
    return (math.isnan(a) and math.isnan(b)) or a == b


def test_scalar_and_vectorised_forms_are_identical():
    rng = np.random.default_rng(5)
    cs = _random_counts(rng, 200)
    arr = {f: np.array([getattr(c, f) for c in cs]) for f in ("tp", "fp", "fn", "tn")}
    for m in (*M.default_metrics(), "f2", "f0.5"):
        vec = M.metric_from_counts(m, arr["tp"], arr["fp"], arr["fn"], arr["tn"])
        for c, v in zip(cs, vec, strict=True):
            assert _same(M.metric_value(m, c), float(v)), (m, c)


def test_formulas_match_scikit_learn():
    sk = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(6)
    for _ in range(20):
        y = rng.random(300) < 0.3
        p = rng.random(300) < 0.4
        c = M.confusion_counts(p, y.astype(np.int8))
        assert M.precision(c) == pytest.approx(sk.precision_score(y, p))
        assert M.recall(c) == pytest.approx(sk.recall_score(y, p))
        assert M.f_beta(c, 3.0) == pytest.approx(sk.fbeta_score(y, p, beta=3.0))
        assert M.iou(c) == pytest.approx(sk.jaccard_score(y, p))


def _records(cs):
    rows = []
    for i, c in enumerate(cs):
        rows.append(dict(run_id="r", filter_key="f-1", filter="f", params_hash="1", dataset_key="d", dataset="d",
                         scan_index=i, scan_id=str(i), sequence="s", n_points=c.n_scored + 3,
                         n_pred_snow=c.tp + c.fp, n_label_snow=c.tp + c.fn, **c.as_dict(), latency_ms=1.0,
                         device="cpu", status="ok", error=""))
    return pd.DataFrame(rows)


def test_summary_report_and_compare_numbers_are_the_metrics_module():
    rng = np.random.default_rng(7)
    cs = _random_counts(rng, 9)
    rec = _records(cs)
    row = summarize(rec).iloc[0]
    pool = M.pooled(cs)
    frame = M.per_frame(cs)
    for m in M.default_metrics():
        assert _same(row[f"{m}_pooled"], pool[m]), m
        col = f"mean_{m}" if m in ("f1", "f3", "f5") else f"{m}_mean"
        assert _same(row[col], frame[m]["mean"]), m
    assert _same(row["f1_of_means"], M.f_of_means(frame["precision"]["mean"], frame["recall"]["mean"]))
    assert _same(row["mean_f1"], M.mean_f(cs))
    assert row["removed_fraction"] == M.removed_fraction(rec["n_pred_snow"].sum(), rec["n_points"].sum())
    # bootstrap point estimates (report) and compare's pooled values
    cdict = {f: rec[f].to_numpy() for f in ("tp", "fp", "fn", "tn")}
    cmp = compare._pooled(rec)
    for m in ("precision", "recall", "f1", "f3", "iou", "fpr"):
        assert _same(stats.bootstrap_metric(m, cdict, n_resamples=10).value, pool[m]), m
        if m in compare.label_metrics():
            assert _same(cmp[m], pool[m]), m


def _divides_counts(node) -> bool:
    names = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
    names |= {n.value for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    return len(names & COUNT_NAMES) >= 2


def test_no_other_core_module_divides_confusion_counts():
    """A guard against a formula creeping back: no ``a / b`` over two of tp/fp/fn/tn outside
    snowbench/metrics.py (the numeric tests above check the numbers themselves)."""
    offenders = []
    for path in sorted((ROOT / "snowbench").rglob("*.py")):
        if path.name == "metrics.py" and path.parent.name == "snowbench":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div) and _divides_counts(node):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not offenders, offenders
