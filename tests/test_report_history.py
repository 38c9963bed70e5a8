"""The History section of ``snowbench report`` (snowbench/report/history_section.py): runs of the
report's configurations from a DuckDB run history, found as ``snowbench history`` finds it."""

from __future__ import annotations

import re

import pandas as pd
import pytest
import reportkit

from snowbench.report import report_main
from snowbench.report.build import build_report

pytest.importorskip("duckdb")

REF = "none"  # reference filter of the latency ratio in these tests


def _tweak(fk, dkey, i, rec):
    """The second run's LowInt finds one fewer snow point on scan 0 (a changed code path)."""
    if fk == "lowint-11111111" and dkey == "toy" and i == 0 and rec["tp"]:
        rec.update(tp=rec["tp"] - 1, fn=rec["fn"] + 1, n_pred_snow=rec["n_pred_snow"] - 1)


@pytest.fixture
def two_runs(tmp_path):
    """Two hand-made runs, recorded in that order in a fresh history file."""
    from snowbench.history import record_run

    a = reportkit.write_run(tmp_path / "a", run_id="20261213T0800Z-aaaaaa", unlabelled=False)
    b = reportkit.write_run(tmp_path / "b", run_id="20261214T0800Z-bbbbbb", unlabelled=False, tweak=_tweak)
    hist = tmp_path / "h.duckdb"
    for d in (a, b):
        record_run(d, hist)
    return a, b, hist


def _expected(run_dir, fk):
    """Pooled F1 and the latency ratio to REF, from records.csv (independent of the history)."""
    r = pd.read_csv(run_dir / "records.csv")
    r = r[r["dataset_key"] == "toy"]
    g = r[r["filter_key"] == fk]
    tp, fp, fn = g["tp"].sum(), g["fp"].sum(), g["fn"].sum()
    ratio = g["latency_ms"].median() / r[r["filter"] == REF]["latency_ms"].median()
    return 2 * tp / (2 * tp + fp + fn), ratio


def _history_rows(md: str) -> list[str]:
    """The Markdown table rows of the History section."""
    section = md.split("## History", 1)[1]
    return [line for line in section.splitlines() if line.startswith("| ") and "---" not in line]


@pytest.mark.slow
def test_report_with_a_two_run_history_has_the_section_with_both_runs(two_runs, tmp_path):
    a, b, hist = two_runs
    res = build_report([b], tmp_path / "rep", n_resamples=50, quiet=True, history=hist, history_reference=REF)
    md = res["markdown"].read_text()
    assert "## History" in md
    rows = _history_rows(md)
    fk = "lowint-11111111"
    mine = [row for row in rows if row.startswith(f"| {fk} ")]
    assert len(mine) == 2
    # commit order (same commit: recording order), the report's own run marked
    assert "20261213T0800Z-aaaaaa" in mine[0] and "20261214T0800Z-bbbbbb" in mine[1]
    assert mine[1].rstrip(" |").endswith("yes") and not mine[0].rstrip(" |").endswith("yes")
    for row, run_dir in zip(mine, (a, b), strict=True):
        f1, ratio = _expected(run_dir, fk)
        cells = [c.strip().strip("*") for c in row.strip("|").split("|")]
        assert float(cells[4]) == pytest.approx(f1, abs=5e-5)
        assert float(cells[5]) == pytest.approx(ratio, abs=5e-4)
    assert _expected(a, fk)[0] != _expected(b, fk)[0]  # the two runs really differ
    png = tmp_path / "rep" / "figures" / "toy_history.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png in res["figures"]
    html = res["html"].read_text()
    assert re.search(r"<h2[^>]*>History</h2>", html) and "20261213T0800Z-aaaaaa" in html


@pytest.mark.slow
def test_report_without_history_has_no_section(two_runs, tmp_path, monkeypatch):
    a, b, hist = two_runs
    md = build_report([b], tmp_path / "none", n_resamples=50, quiet=True, history=None)["markdown"].read_text()
    assert "History" not in md and "20261213T0800Z-aaaaaa" not in md
    missing = build_report([b], tmp_path / "missing", n_resamples=50, quiet=True, history=tmp_path / "no.duckdb")
    assert "History" not in missing["markdown"].read_text()
    # the CLI finds the file as `snowbench history` does: $SNOWBENCH_HISTORY; --no-history opts out
    monkeypatch.setenv("SNOWBENCH_HISTORY", str(hist))
    assert report_main([str(b), "--out", str(tmp_path / "env"), "--resamples", "50", "--quiet", "--no-html"]) == 0
    assert "## History" in (tmp_path / "env" / "report.md").read_text()
    assert report_main([str(b), "--out", str(tmp_path / "off"), "--resamples", "50", "--quiet", "--no-html",
                        "--no-history"]) == 0
    assert "History" not in (tmp_path / "off" / "report.md").read_text()


@pytest.mark.slow
def test_one_run_only_is_a_note_and_a_corrupt_history_a_warning(tmp_path, capsys):
    from snowbench.history import record_run

    a = reportkit.write_run(tmp_path / "a", unlabelled=False)
    hist = tmp_path / "h.duckdb"
    record_run(a, hist)
    md = build_report([a], tmp_path / "one", n_resamples=50, quiet=True, history=hist)["markdown"].read_text()
    assert "## History" not in md and "no filter of this report has two recorded runs on a labelled dataset" in md
    bad = tmp_path / "bad.duckdb"
    bad.write_bytes(b"not a database" * 100)
    capsys.readouterr()
    assert report_main([str(a), "--out", str(tmp_path / "bad"), "--resamples", "50", "--quiet", "--no-html",
                        "--history", str(bad)]) == 0
    assert "warning: no history section" in capsys.readouterr().err
    assert "History" not in (tmp_path / "bad" / "report.md").read_text()
