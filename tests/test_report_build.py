"""snowbench report on hand-made run directories: files, self-contained HTML, best marked,
unlabelled datasets shown as unavailable, machines flagged."""

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import reportkit

from snowbench.metrics import Counts, pooled
from snowbench.report import report_main
from snowbench.report.build import build_report
from snowbench.report.render import Col, Table


@pytest.fixture
def run(tmp_path):
    return reportkit.write_run(tmp_path / "run")


@pytest.mark.slow
def test_report_writes_all_files_and_html_is_self_contained(run, tmp_path):
    out = tmp_path / "rep"
    assert report_main([str(run), "--out", str(out), "--resamples", "200", "--quiet"]) == 0
    for name in ("report.md", "report.html", "tables/toy_per_frame.csv", "tables/toy_per_frame.tex",
                 "tables/toy_pooled.csv", "tables/toy_paired.csv", "tables/blind_per_frame.csv",
                 "figures/toy_pr_scatter.png", "figures/toy_f1_vs_hz.png", "figures/toy_range_bins.png",
                 "figures/toy_per_scan.png", "figures/toy_bev_scan0.png", "figures/toy_pr_curves.png",
                 "figures/blind_bev_scan0.png"):
        assert (out / name).is_file(), name
    html = (out / "report.html").read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)
    assert "http://" not in html and "https://" not in html
    imgs = re.findall(r'<img [^>]*src="([^"]+)"', html)
    assert imgs and all(s.startswith("data:image/png;base64,") for s in imgs)
    md = (out / "report.md").read_text()
    for link in re.findall(r"!\[[^]]*\]\(([^)]+)\)", md):
        assert (out / link).is_file(), link  # Markdown image links resolve relative to the report


@pytest.mark.slow
def test_default_output_dir_is_inside_the_first_run(run):
    res = build_report([run], n_resamples=50, quiet=True)
    assert res["dir"] == run / "report" and res["markdown"].is_file()


@pytest.mark.slow
def test_numbers_match_an_independent_computation_and_best_is_bold(run, tmp_path):
    res = build_report([run], tmp_path / "r", n_resamples=100, quiet=True)
    rec = pd.read_csv(run / "records.csv")
    toy = rec[rec.dataset_key == "toy"]
    expected = {}
    for fk, g in toy.groupby("filter_key"):
        c = [Counts(*map(int, r)) for r in g[["tp", "fp", "fn", "tn", "ignored"]].to_numpy()]
        expected[fk] = pooled(c)["f1"]
    summ = pd.read_csv(tmp_path / "r/tables/toy_summary.csv")
    for _, r in summ.iterrows():
        fk = r["method"].split("/")[1]
        assert r["f1_pooled"] == pytest.approx(expected[fk])
        assert r["f1_ci_lo"] <= r["f1_pooled"] <= r["f1_ci_hi"]
    best_fk = max(expected, key=lambda k: expected[k])
    best_label = reportkit.FILTERS[best_fk][1]
    pooled_csv = pd.read_csv(tmp_path / "r/tables/toy_pooled.csv", keep_default_na=False)
    f1col = [c for c in pooled_csv.columns if c.startswith("F1")][0]
    row = pooled_csv[pooled_csv["Method"] == best_label].iloc[0]
    assert f1col in row["best"].split(";")
    md = res["markdown"].read_text()
    f1_text = f"{expected[best_fk]:.3f}"
    assert re.search(rf"\| {re.escape(best_label)} \|.*\*\*{f1_text} \[", md)
    # Fastest filter (fixed latencies: "none" 0.5 ms) is bold in the ms column of the LaTeX table.
    tex = (tmp_path / "r/tables/toy_per_frame.tex").read_text()
    none_row = [ln for ln in tex.splitlines() if ln.startswith("None")][0]
    assert r"\textbf{0.51}" in none_row
    assert r"$\pm$" in tex


@pytest.mark.slow
def test_unlabelled_dataset_reports_unavailable_not_zero(run, tmp_path):
    build_report([run], tmp_path / "r", n_resamples=50, quiet=True)
    t = pd.read_csv(tmp_path / "r/tables/blind_per_frame.csv", keep_default_na=False)
    # issue 26: no columns of n/a; the label metrics are left out (and never shown as 0)
    assert list(t.columns) == ["Method", "Removed %", "ms", "Hz", "In-sample", "best"]
    rec = pd.read_csv(run / "records.csv")
    b = rec[(rec.dataset_key == "blind") & (rec["filter"] == "lowint")]
    assert float(t[t.Method == "LowInt"]["Removed %"].iloc[0]) == pytest.approx(
        100 * b.n_pred_snow.sum() / b.n_points.sum(), abs=0.006)
    assert t["ms"].astype(str).str.match(r"^\d").all()
    assert not (tmp_path / "r/tables/blind_pooled.csv").exists()
    md = (tmp_path / "r/report.md").read_text()
    assert "no labels" in md


@pytest.mark.slow
def test_two_runs_on_different_machines_flag_timings(tmp_path):
    a = reportkit.write_run(tmp_path / "a", run_id="20261213T0800Z-aaaaaa", machine_id="m1", unlabelled=False)
    b = reportkit.write_run(tmp_path / "b", run_id="20261213T0900Z-bbbbbb", machine_id="m2", unlabelled=False)
    res = build_report([a, b], tmp_path / "r", n_resamples=50, quiet=True)
    md = res["markdown"].read_text()
    assert "not comparable" in md
    t = pd.read_csv(tmp_path / "r/tables/toy_per_frame.csv", keep_default_na=False)
    assert len(t) == 6 and t["Method"].is_unique  # same filters in two runs get run-id labels
    assert all("ms" not in b.split(";") and "Hz" not in b.split(";") for b in t["best"])
    assert t["ms"].str.endswith("§").all()


@pytest.mark.slow
def test_same_machine_timings_ranked(tmp_path):
    a = reportkit.write_run(tmp_path / "a", run_id="r1", machine_id="m1", unlabelled=False)
    b = reportkit.write_run(tmp_path / "b", run_id="r2", machine_id="m1", unlabelled=False)
    build_report([a, b], tmp_path / "r", n_resamples=50, quiet=True)
    t = pd.read_csv(tmp_path / "r/tables/toy_per_frame.csv", keep_default_na=False)
    assert sum("ms" in b.split(";") for b in t["best"]) == 2  # tie between the two "none" rows


def test_missing_run_is_one_clear_error(tmp_path, capsys):
    assert report_main([str(tmp_path / "nope"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "nope" in err and len(err.strip().splitlines()) == 1


def test_best_marks_ties_and_ignores_nan():
    t = Table([Col("M"), Col("P", "max"), Col("ms", "min")])
    t.add(["a", ("0.5", 0.5), ("2", 2.0)])
    t.add(["b", ("0.5", 0.5), ("n/a", np.nan)])
    t.add(["c", ("n/a", np.nan), ("3", 3.0)])
    assert t.best_mask() == [[False, True, True], [False, True, False], [False, False, False]]


@pytest.mark.slow
def test_selectable_beta_adds_its_column_and_figure(run, tmp_path):
    res = build_report([run], tmp_path / "r", beta=2, n_resamples=50, quiet=True)
    assert (tmp_path / "r/figures/toy_f2_vs_hz.png").is_file()
    pooled_csv = pd.read_csv(tmp_path / "r/tables/toy_pooled.csv", keep_default_na=False)
    assert any(c.startswith("F2 [") for c in pooled_csv.columns)
    summ = pd.read_csv(tmp_path / "r/tables/toy_summary.csv")
    rec = pd.read_csv(run / "records.csv")
    g = rec[(rec.dataset_key == "toy") & (rec["filter"] == "lowint")]
    tp, fp, fn = g.tp.sum(), g.fp.sum(), g.fn.sum()
    f2 = 5 * tp / (5 * tp + 4 * fn + fp)
    assert summ[summ.label == "LowInt"].f2_pooled.iloc[0] == pytest.approx(f2)
    assert "paired bootstrap, F2" in res["markdown"].read_text()


def test_same_filters_on_different_datasets_keep_plain_labels(tmp_path):
    """Runs on disjoint datasets need no run-id suffix; runs on the same dataset do."""
    from snowbench.report.data import _label_methods

    class R:
        def __init__(self, rid):
            self.manifest, self.path = {"run_id": rid}, tmp_path

    meta = {"name": "dror", "card": {"title": "DROR"}, "params": {"k": 3}}
    entries = [(R("a"), "dror-1", meta), (R("b"), "dror-1", meta)]
    assert _label_methods(entries, [{"synthetic"}, {"wads"}]) == ["DROR", "DROR"]
    assert _label_methods(entries, [{"wads"}, {"wads"}]) == ["DROR [a]", "DROR [b]"]
    other = dict(meta, params={"k": 4})
    assert _label_methods([(R("a"), "dror-1", meta), (R("a"), "dror-2", other)], [{"w"}, {"w"}]) == [
        "DROR (k=3)", "DROR (k=4)"]


@pytest.mark.slow
def test_run_given_by_id(tmp_path):
    reportkit.write_run(tmp_path / "runs" / "20261213T0800Z-aaaaaa", unlabelled=False)
    out = tmp_path / "rep"
    assert report_main(["20261213T0800Z-aaaaaa", "--runs-dir", str(tmp_path / "runs"), "--out", str(out),
                        "--resamples", "20", "-q", "--no-html"]) == 0
    assert (out / "report.md").is_file() and not (out / "report.html").exists()


def test_paired_bootstrap_only_pairs_the_same_scans(tmp_path):
    from snowbench.report.data import load_comparison

    a = reportkit.write_run(tmp_path / "a", run_id="r1", unlabelled=False)

    def other_scans(fk, dk, i, rec):
        if i >= 2:
            rec["scan_id"] = f"elsewhere/{i}"
    b = reportkit.write_run(tmp_path / "b", run_id="r2", unlabelled=False, tweak=other_scans)
    from snowbench.report.build import _paired

    comp = load_comparison([a, b])
    summ = comp.summary("toy", n_resamples=20)
    rows = _paired(comp, "toy", summ, 1.0, 0.95, 50, 0)
    cross = [r for r in rows if r["a"].endswith("[run 1]") and r["b"].endswith("[run 2]")]
    assert cross and all(r["n_scans"] == 2 for r in cross)
    same_run = [r for r in rows if r["a"].endswith("[run 1]") and r["b"].endswith("[run 1]")]
    assert all(r["n_scans"] == 4 for r in same_run)


@pytest.mark.slow
def test_in_sample_rows_marked_in_every_format(tmp_path):
    import json

    path = reportkit.write_run(tmp_path / "a", unlabelled=False)
    man = json.loads((path / "manifest.json").read_text())
    fkeys = list(man["filters"])
    man["in_sample"] = {fkeys[0]: {"toy": {"n_overlap": 2, "kinds": ["calibrated from label statistics"],
                                           "marker": "‡", "detail": "calibrated from label statistics of 2 scans"}}}
    (path / "manifest.json").write_text(json.dumps(man))
    res = build_report([path], tmp_path / "r", n_resamples=50, quiet=True, html=True)
    md = res["markdown"].read_text()
    summ = pd.read_csv(tmp_path / "r/tables/toy_summary.csv", keep_default_na=False)
    label = summ.loc[summ["method"].str.endswith(fkeys[0]), "label"].iloc[0]
    assert f"{label} ‡" in md and f"‡ **{label}**: calibrated from label statistics of 2 scans" in md
    assert "‡ = calibrated from the evaluated scans' label statistics" in md
    marked = summ.set_index("method")["in_sample_marker"]
    assert sorted(marked) == sorted(["‡"] + [""] * (len(marked) - 1))
    assert set(summ["in_sample_scans"]) == {0, 2}
    pf = pd.read_csv(tmp_path / "r/tables/toy_per_frame.csv", keep_default_na=False)
    assert (pf["In-sample"] == "‡ 2 scans").sum() == 1 and (pf["In-sample"] == "none").sum() == len(pf) - 1
    assert r"$^\ddagger$" in (tmp_path / "r/tables/toy_per_frame.tex").read_text()
    assert "‡" in (tmp_path / "r/report.html").read_text()


@pytest.mark.parametrize("relative_out", [True, False])
@pytest.mark.slow
def test_markdown_image_links_resolve_from_the_report_folder(run, tmp_path, monkeypatch, relative_out):
    """Links work when report.md is opened from its own folder, whatever the cwd was."""
    monkeypatch.chdir(tmp_path)
    out = Path("nested/r") if relative_out else tmp_path / "nested" / "r"
    res = build_report([run], out, n_resamples=50, quiet=True, html=False)
    md = Path(res["markdown"]).resolve()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md.read_text())
    assert links
    for link in links:
        assert not Path(link).is_absolute() and link.startswith("figures/"), link
        assert (md.parent / link).is_file(), link


def test_checked_in_example_report_links_resolve():
    md = Path(__file__).resolve().parents[1] / "results" / "examples" / "all-filters" / "report.md"
    if not md.exists():
        pytest.skip(f"{md} is not checked out")
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md.read_text())
    assert links and all((md.parent / link).is_file() for link in links), [
        link for link in links if not (md.parent / link).is_file()]
