"""Seen-data provenance: the record, the pure overlap, transitive calibration, splits, and the
records the built-in filters, datasets and shipped weights declare."""

import math

import numpy as np
import pandas as pd
import pytest
from snowbench.datasets.wads import WADS_MINI_ALL, WADS_MINI_TRAIN, WADS_MINI_VAL

import snowbench
from snowbench.seen import (
    SeenData,
    expand_transitive,
    in_sample,
    marker_of,
    overlap_with,
)

VAL = list(WADS_MINI_VAL)


def test_record_roundtrip_and_validation():
    r = SeenData("wads", ["36/042231", "36/042232"], "labels", "selected", "a default", "abc")
    assert r.scan_ids == ("36/042231", "36/042232")
    assert SeenData.from_dict(r.to_dict()) == r
    with pytest.raises(ValueError, match="read must be one of"):
        SeenData("wads", (), "pixels", "trained")
    with pytest.raises(ValueError, match="role must be one of"):
        SeenData("wads", (), "points", "peeked")
    with pytest.raises(ValueError, match="not one string"):
        SeenData("wads", "36/042231", "points", "trained")
    with pytest.raises(ValueError, match="unknown field"):
        SeenData.from_dict({**r.to_dict(), "extra": 1})
    with pytest.raises(ValueError, match="missing field"):
        SeenData.from_dict({"dataset": "wads"})


def test_markers_by_role_and_read():
    assert marker_of(SeenData("d", (), "points", "trained")) == "†"
    assert marker_of(SeenData("d", (), "labels", "tuned")) == "†"
    assert marker_of(SeenData("d", (), "labels", "selected")) == "†"
    assert marker_of(SeenData("d", (), "label_statistics", "calibrated")) == "‡"
    assert marker_of(SeenData("d", (), "labels", "validated")) == ""


def test_overlap_counts_exact_scan_ids_of_the_same_dataset():
    recs = [SeenData("wads", WADS_MINI_TRAIN, "points", "trained", "weights"),
            SeenData("wads", ("36/042230", "36/042231"), "labels", "tuned", "k"),
            SeenData("cadc", VAL, "points", "trained")]  # another dataset: never overlaps
    o = overlap_with(recs, "wads", VAL)
    assert (o.n_overlap, o.kinds, o.marker) == (1, ("tuned with labels",), "†")
    assert "36/042231" in o.detail and "k" in o.detail
    # Brute force: the count is the size of the union of intersections.
    ids = set(WADS_MINI_TRAIN[-3:]) | set(VAL[:2])
    o = overlap_with(recs, "wads", sorted(ids))
    want = len(ids & (set(WADS_MINI_TRAIN) | {"36/042230", "36/042231"}))
    assert o.n_overlap == want == 4 and o.marker == "†"
    assert overlap_with(recs, "wads", ["37/000001"]).to_dict() == {"n_overlap": 0, "kinds": [], "marker": "", "detail": ""}


def test_validation_only_overlap_is_counted_but_unmarked():
    o = overlap_with([SeenData("wads", VAL, "labels", "validated", "scores reported")], "wads", VAL)
    assert o.n_overlap == 4 and o.marker == "" and o.kinds == ("validated with labels",)


def test_transitive_calibration_through_a_generator():
    gen = {"synth": (SeenData("wads", WADS_MINI_ALL, "labels", "tuned", "constants"),),
           "wads": ()}
    trained = SeenData("synth", ("synth/0",), "points", "trained", "w")
    recs = expand_transitive([trained], lambda name: gen.get(name, ()))
    assert recs[0] == trained
    inherited = recs[1]
    assert (inherited.dataset, inherited.read, inherited.role) == ("wads", "label_statistics", "calibrated")
    assert inherited.what == "via synth: constants"
    o = overlap_with(recs, "wads", VAL)
    assert o.marker == "‡" and o.n_overlap == 4
    # On the generated data itself: trained on those points.
    assert overlap_with(recs, "synth", ["synth/0"]).marker == "†"
    # Cycles terminate.
    loop = {"a": (SeenData("b", ("1",), "points", "trained"),), "b": (SeenData("a", ("1",), "points", "trained"),)}
    assert len(expand_transitive([SeenData("a", ("1",), "points", "trained")], lambda n: loop[n])) <= 6


def test_generator_declares_its_calibration():
    for name in ("synthetic", "synthetic-default"):
        (rec,) = snowbench.dataset_registry.get(name).card.seen_data
        assert (rec.dataset, rec.read, rec.role) == ("wads", "label_statistics", "calibrated")
        assert rec.scan_ids == WADS_MINI_ALL and len(rec.scan_ids) == 12


def test_wads_mini_constants_live_with_the_dataset():
    import snowbench.datasets.wads as wads

    import snowbench.seen as seen

    assert WADS_MINI_TRAIN == tuple(f"36/{i:06d}" for i in range(42223, 42231))
    assert WADS_MINI_VAL == tuple(f"36/{i:06d}" for i in range(42231, 42235))
    assert WADS_MINI_ALL == WADS_MINI_TRAIN + WADS_MINI_VAL
    assert wads.wads_frames("36", 42223, 42225) == ("36/042223", "36/042224", "36/042225")
    # seen.py holds the seen-data model only, and still answers the moved names for older imports
    for name in ("WADS_MINI_TRAIN", "WADS_MINI_VAL", "WADS_MINI_ALL", "WADS_MINI_FINGERPRINT", "wads_frames"):
        assert name not in seen.__all__ and name not in vars(seen)
        assert getattr(seen, name) is getattr(wads, name)
    with pytest.raises(AttributeError, match="no attribute 'WADS_MINI_TEST'"):
        seen.WADS_MINI_TEST  # noqa: B018


@pytest.mark.data
def test_wads_mini_fingerprint_is_the_datasets(wads_root):
    from snowbench.datasets.wads import WADS_MINI_FINGERPRINT

    assert snowbench.create_dataset("wads", root=str(wads_root)).fingerprint() == WADS_MINI_FINGERPRINT


def test_named_splits_select_the_wads_mini_frames(wads_root):
    from snowbench.datasets.wads import WADS_ROLE_SPLITS

    train = snowbench.create_dataset("wads", root=str(wads_root), split="train")
    val = snowbench.create_dataset("wads", root=str(wads_root), split="val")
    assert tuple(train.scan_ids()) == WADS_MINI_TRAIN and tuple(val.scan_ids()) == WADS_MINI_VAL
    assert set(WADS_ROLE_SPLITS) == {"train", "val"}  # no test split: a test set is what a user brings
    assert val.protocol()["split"] == "val" and val.protocol()["subset"] is None
    with pytest.raises(snowbench.DatasetError, match="either split= or frames="):
        snowbench.create_dataset("wads", root=str(wads_root), split="val", frames="042231")
    with pytest.raises(snowbench.DatasetError, match="unknown split 'test'"):
        snowbench.create_dataset("wads", root=str(wads_root), split="test")


def test_named_split_needs_every_frame(tmp_path, wads_root):
    seq = tmp_path / "sequences" / "36"
    for sub, ext in (("velodyne", ".bin"), ("labels", ".label")):
        (seq / sub).mkdir(parents=True)
        for f in ("042231", "042232"):
            (seq / sub / f"{f}{ext}").write_bytes((wads_root / "sequences" / "36" / sub / f"{f}{ext}").read_bytes())
    with pytest.raises(snowbench.DatasetError, match="needs all 4 wads-mini frames"):
        snowbench.create_dataset("wads", root=str(tmp_path), split="val")


def test_dlior_records_follow_its_defaults():
    f = snowbench.create_filter("dlior")
    kinds = {(r.role, r.what.split(" ")[0]) for r in f.seen_data()}
    assert ("tuned", "sample_isolation_factor") in kinds and ("selected", "ris_radius_mode='range'") in kinds
    assert overlap_with(f.seen_data(), "wads", VAL).marker == "†"
    # Override both label-justified defaults: what remains is the validation-only record.
    g = snowbench.create_filter("dlior", sample_isolation_factor=4.0, ris_radius_mode="fixed")
    o = overlap_with(g.seen_data(), "wads", VAL)
    assert o.marker == "" and o.kinds == ("validated with labels",)


def test_classical_filters_without_records_are_unmarked():
    for name in ("dror", "dsor", "lior", "ddior"):
        assert snowbench.create_filter(name).seen_data() == ()


def test_zero_division_is_nan_in_f_of_means_and_tables():
    from snowbench.metrics import f_of_means
    from snowbench.results import summarize
    from snowbench.tables import format_summary

    assert math.isnan(f_of_means(0.0, 0.0)) and math.isnan(f_of_means(math.nan, 0.5))
    assert f_of_means(0.5, 0.5) == pytest.approx(0.5)
    # A filter that flags nothing on scans with snow: P undefined (NaN), R = 0.
    rows = [dict(run_id="r", filter_key="none-1", filter="none", params_hash="1", dataset_key="d", dataset="d",
                 scan_index=i, scan_id=str(i), sequence="s", n_points=10, n_pred_snow=0, n_label_snow=3,
                 tp=0, fp=0, fn=3, tn=7, ignored=0, latency_ms=1.0, device="cpu", status="ok", error="")
            for i in range(2)]
    summ = summarize(pd.DataFrame(rows))
    assert math.isnan(summ["f1_of_means"].iloc[0])
    assert summ["mean_f1"].iloc[0] == 0.0  # per-frame F1 is defined (tp + fn > 0) and 0
    assert "f1_mean" not in summ.columns
    row = [ln for ln in format_summary(summ).split("\n\n")[0].splitlines() if ln.startswith("none")][0]
    assert row.split()[5] == "n/a", row  # F1 of means
    assert "0.000 ± 0.000" in row  # mean F1


def test_mean_f1_and_f1_of_means_against_sklearn():
    from sklearn.metrics import f1_score, precision_score, recall_score

    from snowbench.metrics import Counts, f_of_means, mean_f
    from snowbench.results import summarize

    rng = np.random.default_rng(3)
    counts, f1s, ps, rs, rows = [], [], [], [], []
    for i in range(5):
        y = rng.random(200) < 0.3
        p = np.where(rng.random(200) < 0.8, y, ~y)
        tp, fp = int((p & y).sum()), int((p & ~y).sum())
        fn, tn = int((~p & y).sum()), int((~p & ~y).sum())
        counts.append(Counts(tp, fp, fn, tn))
        f1s.append(f1_score(y, p))
        ps.append(precision_score(y, p))
        rs.append(recall_score(y, p))
        rows.append(dict(run_id="r", filter_key="f-1", filter="f", params_hash="1", dataset_key="d", dataset="d",
                         scan_index=i, scan_id=str(i), sequence="s", n_points=200, n_pred_snow=tp + fp,
                         n_label_snow=tp + fn, tp=tp, fp=fp, fn=fn, tn=tn, ignored=0, latency_ms=1.0,
                         device="cpu", status="ok", error=""))
    assert mean_f(counts, 1.0) == pytest.approx(np.mean(f1s))
    p, r = np.mean(ps), np.mean(rs)
    assert f_of_means(p, r) == pytest.approx(2 * p * r / (p + r))
    summ = summarize(pd.DataFrame(rows)).iloc[0]
    assert summ["mean_f1"] == pytest.approx(np.mean(f1s)) and summ["f1_of_means"] == pytest.approx(2 * p * r / (p + r))
    assert summ["mean_f1"] != pytest.approx(summ["f1_of_means"], abs=1e-6)


def test_in_sample_resolves_datasets_from_the_registry():
    rec = SeenData("synthetic-default", ("synthetic-default/00/000000",), "points", "trained", "w")
    o = in_sample([rec], "wads", VAL)
    assert o.marker == "‡" and o.n_overlap == 4 and "via synthetic-default" in o.detail
    assert in_sample([rec], "synthetic-default", ["synthetic-default/00/000000"]).marker == "†"
