"""The printed table: per-frame F from mean P and R (seed-paper convention), pooled from counts."""

import csv
import io
import json

import numpy as np
import pandas as pd
import pytest

import snowbench
from snowbench.results import summarize
from snowbench.tables import dataset_titles, filter_label, format_summary, parse_columns, row_labels


def _records():
    rows = []
    for i, (tp, fp, fn, tn) in enumerate([(8, 2, 2, 88), (3, 3, 1, 93), (5, 0, 5, 90)]):
        rows.append(dict(run_id="r", filter_key="f-1", filter="f", params_hash="1", dataset_key="d", dataset="d",
                         scan_index=i, scan_id=str(i), sequence="s", n_points=100, n_pred_snow=tp + fp,
                         n_label_snow=tp + fn, tp=tp, fp=fp, fn=fn, tn=tn, ignored=0, latency_ms=2.0 + i,
                         device="cpu", status="ok", error=""))
    return pd.DataFrame(rows)


def test_per_frame_and_pooled_views():
    summary = summarize(_records())
    text = format_summary(summary)
    p = np.mean([0.8, 0.5, 1.0])
    r = np.mean([0.8, 0.75, 0.5])
    f1_of_means = 2 * p * r / (p + r)
    per_frame, pooled = text.split("\n\n")
    row = [ln for ln in per_frame.splitlines() if ln.startswith("f ")][0].split()
    assert row[1] == f"{p:.3f}" and row[4] == f"{r:.3f}"
    assert row[7] == f"{f1_of_means:.3f}"
    tp, fp, fn = 16, 5, 8
    prow = [ln for ln in pooled.splitlines() if ln.startswith("f ")][0].split()
    assert prow[1] == f"{tp / (tp + fp):.3f}" and prow[3] == f"{2 * tp / (2 * tp + fp + fn):.3f}"
    assert prow[7] == "3.00"  # median ms over the three scans


def test_unlabelled_dataset_prints_runtime_and_removed_only():
    rec = _records()
    for c in ("tp", "fp", "fn", "tn", "ignored", "n_label_snow"):
        rec[c] = np.nan
    text = format_summary(summarize(rec))
    assert "no labels" in text and "pooled" not in text
    head = [ln for ln in text.splitlines() if ln.startswith("Method")][0].split()
    assert head == ["Method", "ms", "Hz", "removed"]
    row = [ln for ln in text.splitlines() if ln.startswith("f ")][0].split()
    assert "n/a" not in row and row[1] == "3.00" and row[3] == f"{(10 + 6 + 5) / 300:.3f}"


def _two_filter_records():
    """Filters a (3 scans) and b (same counts but 2 of them swapped), for sort and select."""
    a = _records()
    b = _records().assign(filter_key="g-2", filter="g", latency_ms=[9.0, 9.0, 9.0])
    b.loc[0, ["tp", "fp", "fn", "tn"]] = [10, 0, 0, 90]
    return pd.concat([a, b], ignore_index=True)


def test_metrics_columns_any_f_beta_fpr_fnr_against_counts():
    s = summarize(_records(), metrics=("precision", "recall", "f1", "f2", "iou", "fpr", "fnr"))
    text = format_summary(s, columns=parse_columns("p,f2,fpr,fnr,ms"))
    per_frame, pooled = text.split("\n\n")
    assert per_frame.splitlines()[1].split("  ")[0] == "Method"
    prow = [ln for ln in pooled.splitlines() if ln.startswith("f ")][0].split()
    tp, fp, fn, tn = 16, 5, 8, 271
    assert prow[1:] == [f"{tp / (tp + fp):.3f}", f"{5 * tp / (5 * tp + 4 * fn + fp):.3f}",
                        f"{fp / (fp + tn):.3f}", f"{fn / (fn + tp):.3f}", "3.00"]
    # per-frame FPR is the mean ± std over scans of fp / (fp + tn)
    fprs = [2 / 90, 3 / 96, 0 / 90]
    frow = [ln for ln in per_frame.splitlines() if ln.startswith("f ")][0]
    assert f"{np.mean(fprs):.3f} ± {np.std(fprs, ddof=1):.3f}" in frow
    assert parse_columns(None, beta=2)[-1] == "f2" and parse_columns("r,f0.5") == ["recall", "f0.5"]
    with pytest.raises(ValueError, match="unknown metric 'bogus'"):
        parse_columns("p,bogus")


def test_sort_and_select_rows():
    s = summarize(_two_filter_records())
    text = format_summary(s, sort="f1", columns=["f1"])
    order = [ln.split()[0] for ln in text.split("\n\n")[1].splitlines()[3:]]
    assert order == ["g", "f"]  # g's first scan is perfect: higher pooled F1
    text = format_summary(s, sort="ms", columns=["ms"])
    assert [ln.split()[0] for ln in text.split("\n\n")[1].splitlines()[3:]] == ["f", "g"]  # lower is better
    only = format_summary(s, select="g")
    assert "\ng " in only and "\nf " not in only
    with pytest.raises(ValueError, match="no row of this run is that filter"):
        format_summary(s, select="nope")


def test_formats_md_csv_latex_json():
    s = summarize(_records())
    md = format_summary(s, fmt="md", columns=["precision", "f1"])
    assert "| Method | Precision ± std | F1 of means |" in md and "|:--|--:|--:|" in md
    rows = list(csv.DictReader(io.StringIO(format_summary(s, fmt="csv", columns=["precision", "f1"]))))
    assert [r["view"] for r in rows] == ["per-frame", "pooled"]
    assert float(rows[1]["precision"]) == pytest.approx(16 / 21)
    assert float(rows[0]["precision"]) == pytest.approx(np.mean([0.8, 0.5, 1.0]))
    assert float(rows[0]["precision_std"]) == pytest.approx(np.std([0.8, 0.5, 1.0], ddof=1))
    tex = format_summary(s, fmt="latex")
    assert tex.count("\\begin{tabular}") == 2 and "\\pm" in tex
    js = json.loads(format_summary(s, fmt="json"))
    assert set(s.columns) <= set(js[0]) and js[0]["label"] == "f"


def test_row_labels_name_non_default_params_and_weight_files():
    meta = {"d-1": {"name": "dror", "params": {**snowbench.create_filter("dror").get_params(), "radius_multiplier": 2.5}},
            "d-2": {"name": "dror", "params": snowbench.create_filter("dror").get_params()},
            "l-1": {"name": "lisnownet", "params": {"weights": "/x/y/lisnownet-synthetic.pt"}}}
    assert filter_label(meta["d-1"]) == "dror (radius_multiplier=2.5)"
    assert filter_label(meta["d-2"]) == "dror"
    assert filter_label(meta["l-1"]).startswith("lisnownet (") and "weights=lisnownet-synthetic.pt" in filter_label(meta["l-1"])
    # the same label twice on one dataset is told apart by the filter key
    s = pd.DataFrame({"filter_key": ["d-2", "d-3"], "filter": ["dror", "dror"], "dataset_key": ["k", "k"]})
    labels = row_labels(s, {"d-2": meta["d-2"], "d-3": meta["d-2"]})
    assert len(set(labels.values())) == 2


def test_dataset_titles_use_the_roots_last_folder_never_the_key():
    ds = {"wads-aaaaaa": {"name": "wads", "params": {"root": "/data/x/wads-mini"}},
          "wads-bbbbbb": {"name": "wads", "params": {"root": "/other/wads-mini"}},
          "cadc-cccccc": {"name": "cadc", "params": {"root": "../shared/data/cadc-mini/"}}}
    t = dataset_titles(ds)
    assert t["cadc-cccccc"] == "cadc (cadc-mini)"
    assert t["wads-aaaaaa"] != t["wads-bbbbbb"] and "wads-mini" in t["wads-aaaaaa"]
    assert not any(k in v for k in ds for v in t.values())
