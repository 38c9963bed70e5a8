"""snowbench compare: exact counts for deterministic filters, tolerances for learned ones,
timings only on the same machine, missing filters/scans fail."""

import json

import pandas as pd
import pytest
import reportkit

from snowbench.report.compare import FAIL, compare_main, compare_runs, default_tolerances


@pytest.fixture
def base(tmp_path):
    return reportkit.write_run(tmp_path / "base", unlabelled=False)


def _fails(checks):
    return [c for c in checks if c.result == FAIL]


def test_identical_rerun_passes(base, tmp_path, capsys):
    run = reportkit.write_run(tmp_path / "run", run_id="r2", unlabelled=False)
    assert compare_main([str(base), str(run), "-q"]) == 0
    assert "no drift" in capsys.readouterr().out


def test_one_changed_count_of_a_deterministic_filter_fails(base, tmp_path, capsys):
    def tweak(fk, dk, i, rec):
        if fk.startswith("lowint") and i == 2:
            rec["fp"] += 1
            rec["tn"] -= 1
    run = reportkit.write_run(tmp_path / "run", run_id="r2", unlabelled=False, tweak=tweak)
    fails = _fails(compare_runs(base, run))
    assert [(c.filter, c.check) for c in fails] == [("lowint", "per-scan counts")]
    assert "scan 2" in fails[0].detail and "fp" in fails[0].detail
    assert compare_main([str(base), str(run), "-q"]) == 1
    assert "lowint / toy / per-scan counts" in capsys.readouterr().out


def _learned_shift(k):
    """Move k snow points of every scan from TP to FN for the non-deterministic filter."""
    def tweak(fk, dk, i, rec):
        if fk.startswith("rand"):
            rec["tp"] -= k
            rec["fn"] += k
    return tweak


def _expected_recall_delta(base, run):
    b, r = pd.read_csv(base / "records.csv"), pd.read_csv(run / "records.csv")
    rb, rr = (x[x["filter"] == "rand"] for x in (b, r))
    return rr.tp.sum() / (rr.tp + rr.fn).sum() - rb.tp.sum() / (rb.tp + rb.fn).sum()


def test_learned_filter_passes_within_tolerance_and_fails_beyond(base, tmp_path):
    small = reportkit.write_run(tmp_path / "small", run_id="r2", unlabelled=False, tweak=_learned_shift(1))
    d = _expected_recall_delta(base, small)
    assert 0 < abs(d) < default_tolerances()["recall"]
    assert not _fails(compare_runs(base, small))  # a non-deterministic filter may move a little
    big = reportkit.write_run(tmp_path / "big", run_id="r3", unlabelled=False, tweak=_learned_shift(8))
    d = _expected_recall_delta(base, big)
    assert abs(d) > default_tolerances()["recall"]
    fails = _fails(compare_runs(base, big))
    assert {c.check for c in fails} >= {"recall"} and {c.filter for c in fails} == {"rand"}
    rec = [c for c in fails if c.check == "recall"][0]
    assert float(rec.delta) == pytest.approx(d, abs=1e-4)
    # A looser stated tolerance lets the same change pass.
    assert not _fails(compare_runs(base, big, {m: 0.2 for m in default_tolerances()}))


def test_timings_only_compared_on_the_same_machine(base, tmp_path):
    other = reportkit.write_run(tmp_path / "other", run_id="r2", machine_id="m2", unlabelled=False)
    ms = [c for c in compare_runs(base, other) if c.check == "ms_median"]
    assert ms and all(c.tolerance == "not comparable" and c.delta == "" for c in ms)
    assert not _fails(compare_runs(base, other, max_time_ratio=1.0001))

    slow = {k: (v[0], v[1], v[2], v[3] * 3, v[4], v[5]) for k, v in reportkit.FILTERS.items()}
    same = reportkit.write_run(tmp_path / "slow", run_id="r3", unlabelled=False, filters=slow)
    ms = [c for c in compare_runs(base, same) if c.check == "ms_median"]
    assert all(c.delta == "×3.00" for c in ms)
    assert not _fails(compare_runs(base, same))  # reported, not failed, unless asked
    assert {c.check for c in _fails(compare_runs(base, same, max_time_ratio=2.0))} == {"ms_median"}


def test_missing_filter_and_missing_scans_fail_with_require_all(base, tmp_path):
    fewer = {k: v for k, v in reportkit.FILTERS.items() if not k.startswith("lowint")}
    run = reportkit.write_run(tmp_path / "run", run_id="r2", unlabelled=False, filters=fewer)
    fails = _fails(compare_runs(base, run, require_all=True))
    assert any(c.filter == "lowint" and c.check == "present" for c in fails)
    short = reportkit.write_run(tmp_path / "short", run_id="r3", unlabelled=False, n_scans=3)
    fails = _fails(compare_runs(base, short, require_all=True))
    assert {c.check for c in fails} >= {"scans"}


def test_subset_run_compares_what_both_hold_and_names_the_rest(base, tmp_path, capsys):
    """Issue 26: a run of fewer filters (and scans) passes on what it shares with the baseline;
    the baseline's other filters are named as not compared. A drifted common filter still fails."""
    fewer = {k: v for k, v in reportkit.FILTERS.items() if not k.startswith("lowint")}
    run = reportkit.write_run(tmp_path / "run", run_id="r2", unlabelled=False, filters=fewer, n_scans=3)
    checks = compare_runs(base, run)
    assert not _fails(checks)
    compared = {c.filter for c in checks if c.check == "per-scan counts"}
    assert compared == {"none"}  # rand is not deterministic: compared within tolerances instead
    assert {c.filter for c in checks if c.check == "f1"} >= {"rand"}
    assert compare_main([str(base), str(run), "-q"]) == 0
    out = capsys.readouterr().out
    assert "not compared (baseline only): 1 filter(s): lowint" in out.splitlines()[-1]
    assert compare_main([str(base), str(run), "-q", "--require-all"]) == 1

    def drift(fk, dk, i, rec):
        if fk.startswith("none") and i == 0:
            rec.update(n_pred_snow=1, fp=(rec["fp"] or 0) + 1, tn=rec["tn"] - 1)
    bad = reportkit.write_run(tmp_path / "bad", run_id="r4", unlabelled=False, filters=fewer, tweak=drift)
    assert [c.check for c in _fails(compare_runs(base, bad))] == ["per-scan counts"]


def test_changed_parameter_is_matched_by_name_and_fails(base, tmp_path):
    changed = dict(reportkit.FILTERS)
    name, title, det, ms, _, sfun = changed.pop("lowint-11111111")
    import numpy as np
    changed["lowint-99999999"] = (name, title, det, ms, lambda s: np.asarray(s.intensity) < 5, sfun)
    run = reportkit.write_run(tmp_path / "run", run_id="r2", unlabelled=False, filters=changed)
    fails = _fails(compare_runs(base, run))
    checks = {c.check for c in fails if c.filter == "lowint"}
    assert "params" in checks and "per-scan counts" in checks
    assert "p: '1' -> '9'" in [c for c in fails if c.check == "params"][0].detail


def test_error_scans_and_json_output(base, tmp_path):
    def tweak(fk, dk, i, rec):
        if fk.startswith("none") and i == 1:
            rec.update(status="error", error="ValueError: boom", tp=None, fp=None, fn=None, tn=None)
    run = reportkit.write_run(tmp_path / "run", run_id="r2", unlabelled=False, tweak=tweak)
    out = tmp_path / "c.json"
    assert compare_main([str(base), str(run), "-q", "--json", str(out)]) == 1
    data = json.loads(out.read_text())
    err = [c for c in data if c["check"] == "errors"]
    assert err and "boom" in err[0]["detail"]


def test_bad_arguments(base, tmp_path, capsys):
    assert compare_main([str(base), str(tmp_path / "missing"), "-q"]) == 2
    assert "missing" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        compare_main([str(base), str(base), "--tol", "bogus=1"])


@pytest.mark.slow
def test_real_runner_output_round_trip(tmp_path):
    """A run written by the real runner compares clean against a rerun and fails on a
    changed seed of the (deterministic, seeded) random filter."""
    from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

    ds = [DatasetSpec.of("toy", n_scans=2)]
    a = run_benchmark([FilterSpec.of("none"), FilterSpec.of("random")], ds, run_dir=tmp_path / "a", command="t")
    b = run_benchmark([FilterSpec.of("none"), FilterSpec.of("random")], ds, run_dir=tmp_path / "b", command="t")
    c = run_benchmark([FilterSpec.of("none"), FilterSpec.of("random", seed=1)], ds, run_dir=tmp_path / "c", command="t")
    assert not _fails(compare_runs(a, b))
    fails = _fails(compare_runs(a, c))
    assert {(f.filter, f.check) for f in fails} == {("random", "params"), ("random", "per-scan counts")}
    from snowbench.report.build import build_report

    res = build_report([a, c], tmp_path / "rep", n_resamples=50, quiet=True)
    md = res["markdown"].read_text()
    # labels name the parameter that differs from the default (seed 0 is the default)
    assert "Random (seed=1)" in md and "Random (seed=0)" not in md and "| Random |" in md


def test_learned_filter_on_gpu_is_judged_by_tolerance(tmp_path):
    """A learned filter whose card claims determinism still gets tolerances on CUDA."""
    filters = dict(reportkit.FILTERS)

    def gpu(fk, dk, i, rec):
        if fk.startswith("lowint"):
            rec["device"] = "cuda:0"

    def gpu_moved(fk, dk, i, rec):
        gpu(fk, dk, i, rec)
        if fk.startswith("lowint") and i == 0:
            rec["fp"] += 1
            rec["tn"] -= 1

    a = reportkit.write_run(tmp_path / "a", unlabelled=False, filters=filters, tweak=gpu)
    b = reportkit.write_run(tmp_path / "b", run_id="r2", unlabelled=False, filters=filters, tweak=gpu_moved)
    man = json.loads((a / "manifest.json").read_text())
    assert man["filters"]["lowint-11111111"]["card"]["deterministic"] is True
    for p in (a, b):  # mark lowint as a learned filter in both manifests
        m = json.loads((p / "manifest.json").read_text())
        m["filters"]["lowint-11111111"]["card"]["family"] = "learned"
        (p / "manifest.json").write_text(json.dumps(m))
    assert not _fails(compare_runs(a, b))  # one flipped point on a GPU: within tolerance
    checks = [c for c in compare_runs(a, b) if c.filter == "lowint"]
    assert not any(c.check == "per-scan counts" for c in checks) and any(c.tolerance == "±0.01" for c in checks)


@pytest.mark.slow
def test_dispatch_through_the_snowbench_cli(base, tmp_path, capsys):
    from snowbench.cli import main

    run = reportkit.write_run(tmp_path / "run", run_id="r2", unlabelled=False)
    assert main(["compare", str(base), str(run), "-q"]) == 0
    assert main(["report", str(run), "--out", str(tmp_path / "rep"), "--resamples", "20", "-q", "--no-html"]) == 0
    assert (tmp_path / "rep" / "report.md").is_file()


def test_longer_run_says_which_scans_were_not_compared(tmp_path, capsys):
    """A 6-scan run against a 3-scan baseline: the 3 extra scans are named as not compared, and
    pooled metrics are computed on the 3 scans both have (equal to the baseline's exactly)."""
    base = reportkit.write_run(tmp_path / "base", n_scans=3, unlabelled=False)
    run = reportkit.write_run(tmp_path / "run", run_id="r2", n_scans=6, unlabelled=False)
    checks = compare_runs(base, run)
    assert not _fails(checks)
    extra = [c for c in checks if c.check == "scans"]
    assert extra and all("3 run scan(s) not in the baseline" in c.detail and "3 scan(s) both runs have" in c.detail
                         for c in extra)
    f1 = [c for c in checks if c.check == "f1"]
    assert f1 and all(c.delta == "0.0000" or float(c.delta) == 0.0 for c in f1)
    assert compare_main([str(base), str(run), "-q"]) == 0
    out = capsys.readouterr().out
    assert "not in the baseline" in out and "not compared" in out.splitlines()[-1]


def test_failures_only_prints_no_empty_table_marker(base, tmp_path, capsys):
    run = reportkit.write_run(tmp_path / "run", run_id="r2", unlabelled=False)
    assert compare_main([str(base), str(run), "-q", "--failures-only"]) == 0
    out = capsys.readouterr().out
    assert "nothing to compare" not in out
    assert out.strip().splitlines()[-1].startswith("compare: ok — ")
