"""zero_intensity: the dataset-property reference row (issue 26). Its per-scan counts against an
independent numpy count, its CLI row labels next to a DROR with a changed parameter, and the
show/compare commands on that run."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

import snowbench
from snowbench.base import FilterParamError
from snowbench.scan import Scan


def _numpy_mask(xyz, intensity, max_intensity=0.0, max_range_m=10.0):
    """Intensity <= max_intensity and 3-D range < max_range_m, in float64, written from the rule."""
    r = np.sqrt((np.asarray(xyz, np.float64) ** 2).sum(axis=1))
    return (np.asarray(intensity, np.float64) <= max_intensity) & (r < max_range_m)


def test_mask_equals_numpy_rule_on_random_points_and_checks_parameters():
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-15, 15, (5000, 3)).astype(np.float32)
    inten = rng.integers(0, 4, 5000).astype(np.float32)
    scan = Scan(xyz=xyz, intensity=inten, source_id="r/0")
    for kw in ({}, {"max_intensity": 2.0, "max_range_m": 12.5}):
        got = snowbench.create_filter("zero_intensity", **kw).predict_snow(scan)
        assert np.array_equal(got, _numpy_mask(xyz, inten, **kw))
    with pytest.raises(FilterParamError, match="max_range_m"):
        snowbench.create_filter("zero_intensity", max_range_m=0).predict_snow(scan)
    f = snowbench.create_filter("zero_intensity")
    assert f.card.family == "baseline" and "not a method" in f.card.notes
    assert snowbench.create_filter("zero_intensity", max_range_m=12.0).seen_data() != f.seen_data()


@pytest.mark.data
@pytest.mark.slow
def test_cli_rows_and_counts_on_wads_mini(wads_root, tmp_path):
    """The issue's command: rows read `zero_intensity` and `dror (radius_multiplier=2.5)`, and
    zero_intensity's per-scan counts equal numpy's on the de-duplicated labelled points."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "snowbench.cli", "run", "--filters", "zero_intensity,dror",
           "--set", "dror.radius_multiplier=2.5", "--dataset", "wads", "--data-root", str(wads_root),
           "--max-scans", "2", "--keep-arrays", "0", "--no-scores", "--executor", "serial", "--quiet", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rows = [ln.split("  ")[0].rstrip("‡†") for ln in proc.stdout.splitlines() if ln.startswith(("zero_intensity", "dror"))]
    assert set(rows) == {"zero_intensity", "dror (radius_multiplier=2.5)"}, proc.stdout
    rec = pd.read_csv(out / "records.csv")
    rec = rec[rec["filter"] == "zero_intensity"].sort_values("scan_index")
    files = sorted((wads_root / "sequences" / "36" / "velodyne").glob("*.bin"))[:2]
    for (_, r), f in zip(rec.iterrows(), files, strict=True):
        raw = np.fromfile(f, np.float32).reshape(-1, 4)
        lab = np.fromfile(f.with_suffix(".label").as_posix().replace("velodyne", "labels"), np.uint32) & 0xFFFF
        pts, first = np.unique(raw, axis=0, return_index=True)  # the protocol's de-duplication
        snow = lab[first] == 110
        pred = _numpy_mask(pts[:, :3], pts[:, 3])
        assert (r["n_points"], r["n_pred_snow"]) == (len(pts), int(pred.sum()))
        assert (r["tp"], r["fp"], r["fn"]) == (int((pred & snow).sum()), int((pred & ~snow).sum()), int((~pred & snow).sum()))

    # show: json carries every summary.csv field; csv/md/latex, --metrics, --sort, --filters
    def show(*a):
        p = subprocess.run([sys.executable, "-m", "snowbench.cli", "show", str(out), *a], capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        return p.stdout
    js = json.loads(show("--format", "json"))
    assert set(pd.read_csv(out / "summary.csv").columns) <= set(js[0])
    assert {d["label"] for d in js} == {"zero_intensity", "dror (radius_multiplier=2.5)"}
    csv_text = show("--format", "csv", "--metrics", "p,r,f2", "--sort", "f2", "--filters", "dror")
    assert csv_text.splitlines()[0].endswith("precision,precision_std,recall,recall_std,f2") and "zero_intensity" not in csv_text
    assert "| Method |" in show("--format", "md") and "\\begin{tabular}" in show("--format", "latex")
    bad = subprocess.run([sys.executable, "-m", "snowbench.cli", "show", str(out), "--metrics", "p,nope"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "nope" in bad.stderr


@pytest.mark.data
@pytest.mark.slow
def test_three_filter_run_compares_against_the_checked_in_baseline(wads_root, tmp_path):
    """Issue 26: `compare` of a 3-filter run against results/baselines/wads-mini passes on the
    common filters and names the others as not compared (--require-all: fails)."""
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    base = repo / "results" / "baselines" / "wads-mini"
    man = json.loads((base / "manifest.json").read_text())
    root = next(iter(man["datasets"].values()))["params"]["root"]  # the same root string: the same dataset key
    if not (repo / root).exists():
        pytest.skip(f"the baseline's data root {root} is not beside this checkout")
    out = tmp_path / "three"
    run = subprocess.run([sys.executable, "-m", "snowbench.cli", "run", "--filters", "none,zero_intensity,dsor",
                          "--dataset", "wads", "--data-root", root, "--max-scans", "3", "--keep-arrays", "0",
                          "--no-scores", "--executor", "serial", "--quiet", "--out", str(out)],
                         capture_output=True, text=True, cwd=repo)
    assert run.returncode == 0, run.stderr
    cmp = subprocess.run([sys.executable, "-m", "snowbench.cli", "compare", str(base), str(out), "-q"],
                         capture_output=True, text=True, cwd=repo)
    assert cmp.returncode == 0, cmp.stdout[-2000:]
    last = cmp.stdout.strip().splitlines()[-1]
    assert "compared 3 filter × dataset pair(s) on up to 3 scan(s) each" in last
    absent = set(last.split("not compared (baseline only): ")[1].split(": ", 1)[1].split(", "))
    assert absent == {f["name"] for f in man["filters"].values()} - {"none", "zero_intensity", "dsor"}
    strict = subprocess.run([sys.executable, "-m", "snowbench.cli", "compare", str(base), str(out), "-q", "--require-all"],
                            capture_output=True, text=True, cwd=repo)
    assert strict.returncode == 1
