"""snowbench sweep: search-space parsing, objectives against scikit-learn, split disjointness,
the wads-mini tune/eval sweep with its in-sample markers, and resume of an interrupted sweep."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from snowbench import metrics as M
from snowbench.cli import main
from snowbench.runner import DatasetSpec, RunError, RunInterrupted, SerialExecutor
from snowbench.sweep import (
    Objective,
    check_disjoint,
    grid_configs,
    parse_axes,
    parse_objective,
    parse_ranges,
    random_configs,
    run_sweep,
    search_space,
)

ROOT = Path(__file__).resolve().parents[1]
WADS = ROOT.parent / "shared" / "data" / "wads-mini"
needs_wads = pytest.mark.skipif(not WADS.is_dir(), reason=f"real WADS scans not found at {WADS}")
DROR_PARAMS = ["radius_multiplier", "min_neighbors", "azimuth_resolution_deg", "min_search_radius_m"]


def test_grid_axes_are_exact_decimal_ranges_and_lists():
    axes = parse_axes(["dror.radius_multiplier=2:4:0.5", "dror.min_neighbors=2,3,4"], "dror", DROR_PARAMS)
    assert axes == {"radius_multiplier": (2.0, 2.5, 3.0, 3.5, 4.0), "min_neighbors": (2, 3, 4)}
    assert parse_axes(["dror.min_search_radius_m=0.1:0.3:0.1"], "dror", DROR_PARAMS)["min_search_radius_m"] == (0.1, 0.2, 0.3)
    assert parse_axes(["dror.min_neighbors=2:6:2"], "dror", DROR_PARAMS)["min_neighbors"] == (2, 4, 6)
    assert len(grid_configs(axes)) == 15 and grid_configs(axes)[0] == {"radius_multiplier": 2.0, "min_neighbors": 2}
    for bad, needle in ((["dsor.k=1,2"], "sweep tunes 'dror'"), (["dror.radius=1,2"], "has no parameter 'radius'"),
                        (["dror.min_neighbors=4:2:1"], "START <= STOP"), (["dror.min_neighbors=2,2"], "repeated"),
                        (["dror.min_neighbors"], "malformed")):
        with pytest.raises(ValueError, match=needle):
            parse_axes(bad, "dror", DROR_PARAMS)


def test_random_configs_are_seeded_and_inside_their_ranges():
    ranges = parse_ranges(["dror.radius_multiplier=2:4", "dror.min_neighbors=2:5"], "dror", DROR_PARAMS,
                          defaults={"radius_multiplier": 3.0, "min_neighbors": 3})
    assert ranges == {"radius_multiplier": (2.0, 4.0), "min_neighbors": (2, 5)}
    a = random_configs(ranges, {}, 50, seed=7)
    assert a == random_configs(ranges, {}, 50, seed=7) and a != random_configs(ranges, {}, 50, seed=8)
    assert all(2 <= c["radius_multiplier"] < 4 and isinstance(c["min_neighbors"], int) and 2 <= c["min_neighbors"] <= 5
               for c in a)
    assert {c["min_neighbors"] for c in a} == {2, 3, 4, 5}


def test_search_space_builds_the_grid_or_the_draws_and_refuses_in_its_own_terms():
    configs, search = search_space("dror", grid=["dror.min_neighbors=2,3", "dror.radius_multiplier=2:3:1"])
    assert configs == [{"min_neighbors": n, "radius_multiplier": r} for n in (2, 3) for r in (2.0, 3.0)]
    assert search == {"kind": "grid", "axes": {"min_neighbors": [2, 3], "radius_multiplier": [2.0, 3.0]}}
    configs, search = search_space("dror", ranges=["dror.radius_multiplier=2:4"], trials=5, seed=3)
    assert len(configs) == 5 and all(2.0 <= c["radius_multiplier"] < 4.0 for c in configs)
    assert configs == search_space("dror", ranges=["dror.radius_multiplier=2:4"], trials=5, seed=3)[0]
    assert search["kind"] == "random" and search["ranges"] == {"radius_multiplier": [2.0, 4.0]}
    for kw, code in (({"ranges": ["dror.radius_multiplier=2:4"]}, "ranges_need_trials"), ({}, "empty")):
        with pytest.raises(ValueError) as info:
            search_space("dror", **kw)
        assert info.value.code == code and "--" not in str(info.value)
    with pytest.raises(ValueError, match=r"^ranges 'dror.x=1:2': dror has no parameter 'x'"):
        search_space("dror", ranges=["dror.x=1:2"], trials=1)
    with pytest.raises(ValueError, match=r"^--range 'dror.x=1:2'"):
        search_space("dror", ranges=["dror.x=1:2"], trials=1, options=("--grid", "--range"))
    assert main(["sweep", "dror", "--tune-split", "a", "--eval-split", "b", "--range", "dror.radius_multiplier=2:4"]) == 2


def test_objectives_match_scikit_learn():
    from sklearn.metrics import fbeta_score, jaccard_score, precision_score, recall_score

    rng = np.random.default_rng(0)
    counts, ys, ps = [], [], []
    for _ in range(5):
        y = (rng.random(2000) < 0.1).astype(np.int8)
        p = rng.random(2000) < np.where(y == 1, 0.7, 0.05)
        counts.append(M.confusion_counts(p, y))
        ys.append(y)
        ps.append(p)
    y, p = np.concatenate(ys), np.concatenate(ps)
    for name, ref in (("f1", fbeta_score(y, p, beta=1)), ("f2", fbeta_score(y, p, beta=2)),
                      ("f0.5", fbeta_score(y, p, beta=0.5)), ("iou", jaccard_score(y, p))):
        got = parse_objective(name).scores(counts)
        assert got["objective"] == pytest.approx(ref, abs=1e-12)
        assert got["precision"] == pytest.approx(precision_score(y, p)) and got["recall"] == pytest.approx(recall_score(y, p))
    per = parse_objective("f3", average="per-frame").scores(counts)
    mp = np.mean([precision_score(a, b) for a, b in zip(ys, ps, strict=True)])
    mr = np.mean([recall_score(a, b) for a, b in zip(ys, ps, strict=True)])
    assert per["objective"] == pytest.approx(10 * mp * mr / (9 * mp + mr))
    assert parse_objective("F-beta=2").metric == "f2" and parse_objective("fbeta:3").metric == "f3"
    for bad in ("auc", "f0", "f-x"):
        with pytest.raises(ValueError, match="unknown objective"):
            parse_objective(bad)
    with pytest.raises(ValueError, match="between 0 and 1"):
        parse_objective("f1", min_recall=1.5)


@needs_wads
def test_overlapping_splits_are_refused_by_scan_id(tmp_path, capsys):
    train = DatasetSpec.of("wads", root=str(WADS), split="train")
    other = DatasetSpec.of("wads", root=str(WADS), frames=["042230", "042231"])
    with pytest.raises(RunError, match=r"share 1 scan\(s\) \(36/042230\)"):
        check_disjoint(train, other)
    tune, ev = check_disjoint(train, DatasetSpec.of("wads", root=str(WADS), split="val"))
    assert len(tune) == 8 and len(ev) == 4 and not set(tune) & set(ev)
    base = ["sweep", "dror", "--dataset", "wads", "--data-root", str(WADS), "--grid", "dror.min_neighbors=3,4",
            "--out", str(tmp_path / "s")]
    assert main(base + ["--tune-split", "train", "--eval-split", "train"]) == 2
    assert "must be disjoint" in capsys.readouterr().err
    assert main(base + ["--tune-split", "train", "--eval-split", "val", "--dataset-param", "split=val"]) == 2
    assert "--tune-split and --eval-split" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()  # refused before anything was written


def _summary_markers(run_dir: Path) -> dict:
    from snowbench.results import load_run

    s = load_run(run_dir).summary()
    return dict(zip(s["filter_key"], s["in_sample_marker"], strict=True))


@needs_wads
@pytest.mark.slow
def test_wads_sweep_chooses_on_train_reports_on_val_and_marks_tuning_rows(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(["sweep", "dror", "--dataset", "wads", "--data-root", str(WADS), "--tune-split", "train",
                 "--eval-split", "val", "--grid", "dror.radius_multiplier=2:4:1", "--grid", "dror.min_neighbors=3,4",
                 "--max-scans", "3", "--executor", "serial", "--out", str(out), "--quiet"])
    text = capsys.readouterr().out
    assert code == 0, text
    spec = json.loads((out / "sweep.json").read_text())
    assert spec["status"] == "complete" and len(spec["configs"]) == 6  # the defaults (3.0, 3) are a grid point
    assert spec["configs"][spec["default_index"]] == {"radius_multiplier": 3.0, "min_neighbors": 3}
    # the objective and the choice, recomputed from the stored per-scan counts
    rec = pd.read_csv(out / "tune" / "records.csv")
    assert len(rec) == 6 * 3 and set(rec["scan_id"].astype(str)) == {"wads/36/042223", "wads/36/042224", "wads/36/042225"}
    sums = rec.groupby("filter_key")[["tp", "fp", "fn"]].sum()
    f1 = 2 * sums["tp"] / (2 * sums["tp"] + sums["fp"] + sums["fn"])
    frontier = pd.read_csv(out / "frontier.csv")
    assert dict(zip(frontier["filter_key"], frontier["objective"], strict=True)) == pytest.approx(f1.to_dict())
    assert spec["chosen"]["filter_key"] == f1.idxmax()
    assert "chosen: dror" in text and f"objective {f1.max():.3f}" in text and "held-out evaluation on split 'val'" in text
    # P/R frontier: exactly the configurations no other one dominates
    p, r = frontier["precision"].to_numpy(), frontier["recall"].to_numpy()
    brute = [not any((p[j] >= p[i]) and (r[j] >= r[i]) and (p[j] > p[i] or r[j] > r[i]) for j in range(len(p)))
             for i in range(len(p))]
    assert frontier["pareto"].tolist() == brute
    # in-sample markers: every tuning row is marked, the validation rows are not
    assert set(_summary_markers(out / "tune").values()) == {"†"}
    ev = _summary_markers(out / "eval")
    assert set(ev) == {spec["chosen"]["filter_key"], spec["filter_keys"][spec["default_index"]]} - {None}
    assert set(ev.values()) == {""}
    eval_ids = json.loads((out / "eval" / "manifest.json").read_text())["datasets"]
    assert [d["scan_ids"] for d in eval_ids.values()] == [["36/042231", "36/042232", "36/042233"]]
    seen = json.loads((out / "eval" / "manifest.json").read_text())["filters"][spec["chosen"]["filter_key"]]["seen_data"]
    assert any(s["role"] == "tuned" and s["scan_ids"][:3] == ["36/042223", "36/042224", "36/042225"] for s in seen)
    for name in ("pr_frontier.png", "objective_vs_radius_multiplier.png", "objective_vs_min_neighbors.png"):
        assert (out / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "dror-" in text and "†" not in text.split("held-out evaluation")[1]


@needs_wads
@pytest.mark.slow
def test_interrupted_sweep_resumes_to_the_uninterrupted_result(tmp_path, capsys):
    kw = dict(filter_name="dror", dataset=DatasetSpec.of("wads", root=str(WADS)), tune_split="train", eval_split="val",
              configs=[{"radius_multiplier": v} for v in (2.0, 2.5, 3.5)], objective=Objective("f3"), max_scans=2)

    def stop_after_one(it, total, desc):
        for i, res in enumerate(it):
            yield res
            if i == 0:
                raise KeyboardInterrupt

    with pytest.raises(RunInterrupted):
        run_sweep(out=tmp_path / "a", executor=SerialExecutor(), progress=stop_after_one, **kw)
    assert json.loads((tmp_path / "a" / "sweep.json").read_text())["status"] == "incomplete"
    assert main(["sweep", "--resume", str(tmp_path / "a"), "--executor", "serial", "--quiet"]) == 0
    with pytest.raises(RunError, match="already holds a sweep"):
        run_sweep(out=tmp_path / "a", executor=SerialExecutor(), **kw)
    run_sweep(out=tmp_path / "b", executor=SerialExecutor(), **kw)
    cols = ["filter_key", "scan_index", "tp", "fp", "fn", "tn", "status"]
    for phase in ("tune", "eval"):
        a = pd.read_csv(tmp_path / "a" / phase / "records.csv")[cols].sort_values(cols[:2]).reset_index(drop=True)
        b = pd.read_csv(tmp_path / "b" / phase / "records.csv")[cols].sort_values(cols[:2]).reset_index(drop=True)
        pd.testing.assert_frame_equal(a, b)
    sa, sb = (json.loads((tmp_path / x / "sweep.json").read_text()) for x in "ab")
    assert sa["chosen"] == sb["chosen"] and sa["status"] == "complete"
    assert main(["sweep", "--resume", str(tmp_path / "a"), "--grid", "dror.k=1"]) == 2
    assert "--resume continues a sweep as stored" in capsys.readouterr().err


@needs_wads
@pytest.mark.data
@pytest.mark.slow
def test_sweep_of_a_seeded_filter_marks_its_tuning_rows(tmp_path, capsys):
    # the run adds its seed to a filter that takes one, so the candidate's spec in the tuning
    # record (no seed) must still name the run's seeded spec
    out = tmp_path / "sweep"
    code = main(["sweep", "random", "--dataset", "wads", "--data-root", str(WADS), "--tune-split", "train",
                 "--eval-split", "val", "--grid", "random.snow_probability=0.1,0.2", "--max-scans", "1",
                 "--executor", "serial", "--out", str(out), "--quiet", "--no-history"])
    text = capsys.readouterr().out
    assert code == 0, text
    spec = json.loads((out / "sweep.json").read_text())
    assert set(_summary_markers(out / "tune").values()) == {"†"}
    man = json.loads((out / "eval" / "manifest.json").read_text())
    fentry = man["filters"][spec["chosen"]["filter_key"]]
    assert fentry["params"]["seed"] is not None
    assert any(s["role"] == "tuned" for s in fentry["seen_data"])
