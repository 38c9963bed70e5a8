"""Provenance of learned filters: shipped weights, checkpoints written by `snowbench train`,
in-sample marks of their runs, and LIORNet's label independence."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import snowbench  # noqa: E402
from snowbench.seen import WADS_MINI_ALL, WADS_MINI_TRAIN, WADS_MINI_VAL, in_sample  # noqa: E402

TINY = ["--epochs", "1", "--base-channels", "4", "--crop-width", "64", "--batch-size", "2", "--threads", "1", "--quiet"]
SYNTH_IDS = [f"synthetic-default/{k:02d}/{i:06d}" for k in range(3) for i in range(8)]


def test_shipped_weights_record_their_provenance_truthfully():
    from snowbench.datasets.synthetic import DEFAULT_SET_FINGERPRINT
    from snowbench.filters.lisnownet import DEFAULT_WEIGHTS as LISNOWNET_DEFAULT

    DEFAULT_WEIGHTS = LISNOWNET_DEFAULT.parent / "lisnownet-synthetic.pt"  # the earlier (synthetic) weights
    from snowbench.filters.lisnownet.train import shipped_provenance as lisnownet_prov

    from liornet.filter import SHIPPED_WEIGHTS
    from liornet.train import shipped_provenance as liornet_prov
    from snowbench.nn.checkpoint import load_checkpoint, state_dict_digest

    # Digests of the weights before the provenance was re-recorded (unchanged tensors).
    digests = {SHIPPED_WEIGHTS: "f60b2adde2f1931c0ad3911135a879227b1fb396cd5e5a4c6853c921b2828153",
               DEFAULT_WEIGHTS: "613461bf6eca9736d2d26ee1404639d09b0c13f5f001109d3a17d557340ac794"}
    for path, prov in ((SHIPPED_WEIGHTS, liornet_prov()), (DEFAULT_WEIGHTS, lisnownet_prov())):
        ck = load_checkpoint(path)
        assert state_dict_digest(ck.state_dict) == digests[path]
        assert ck.provenance == prov
        trained = [r for r in ck.seen_data() if r.role == "trained"]
        assert [(r.dataset, list(r.scan_ids)) for r in trained] == [("synthetic-default", SYNTH_IDS)]
        assert trained[0].fingerprint == DEFAULT_SET_FINGERPRINT  # the set both READMEs name
        calib = [r for r in ck.seen_data() if r.role == "calibrated"]
        assert [(r.dataset, r.scan_ids, r.read) for r in calib] == [("wads", WADS_MINI_ALL, "label_statistics")]


def test_shipped_liornet_marks():
    f = snowbench.create_filter("liornet")
    assert all(r.role != "trained" for r in f.seen_data())  # checkpoint not read yet
    f.prepare()
    on_synth = in_sample(f.seen_data(), "synthetic-default", SYNTH_IDS)
    assert "†" in on_synth.marker and "trained on points" in on_synth.kinds and on_synth.n_overlap == 24
    on_val = in_sample(f.seen_data(), "wads", WADS_MINI_VAL)
    assert on_val.marker == "†‡" and "calibrated from label statistics" in on_val.kinds
    assert "trained on points" not in on_val.kinds
    on_train = in_sample(f.seen_data(), "wads", WADS_MINI_TRAIN)
    assert "‡" in on_train.marker  # the generator saw these frames' label statistics too


def _train_liornet(tmp_path, wads_root, name, *extra):
    from liornet.train import train_main

    out = tmp_path / name
    rc = train_main(["--dataset", "wads", "--dataset-param", f"root={wads_root}", "--split", "train", "--scans", "1",
                     *TINY, "--out", str(out), *extra])
    assert rc == 0
    return out


@pytest.mark.slow
def test_user_checkpoint_marks_only_what_it_saw(tmp_path, wads_root):
    from snowbench.nn.checkpoint import load_checkpoint
    from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

    ckpt = _train_liornet(tmp_path, wads_root, "user.pt", "--no-second-pass-training")
    (trained,) = [r for r in load_checkpoint(ckpt).seen_data() if r.role == "trained"]
    assert (trained.dataset, trained.scan_ids, trained.read) == ("wads", ("36/042223",), "points")
    # Nothing else: wads has no generator behind it, and the recipe default was switched off.
    assert len(load_checkpoint(ckpt).seen_data()) == 1
    # Run it on the val split and on its own training scan; collision="pixel" drops the
    # default chosen on val labels, so the val row must carry no mark at all.
    fs = FilterSpec.of("liornet", weights=str(ckpt), collision="pixel", postprocess=False)
    run = run_benchmark([fs], [DatasetSpec.of("wads", root=str(wads_root), split="val"),
                               DatasetSpec.of("wads", root=str(wads_root), split="train")],
                        runs_dir=tmp_path / "runs", max_scans=1, keep_arrays=0, warmup=0, scores=False)
    man = json.loads((run / "manifest.json").read_text())
    (fkey,) = man["in_sample"]
    by_split = {man["datasets"][d]["params"]["split"]: v for d, v in man["in_sample"][fkey].items()}
    assert by_split["val"] == {"n_overlap": 0, "kinds": [], "marker": "", "detail": ""}
    assert by_split["train"]["marker"] == "†" and by_split["train"]["kinds"] == ["trained on points"]
    from snowbench.results import load_run
    from snowbench.tables import format_summary

    summary = load_run(run).summary()
    text = format_summary(summary)
    assert text.count("liornet†") == 2  # the train dataset's per-frame and pooled rows only
    assert "‡" not in text
    assert "† liornet: trained on points of 1 evaluated scan(s) (36/042223)" in text
    import pandas as pd

    csv = pd.read_csv(run / "summary.csv", keep_default_na=False)
    assert sorted(csv["in_sample_marker"]) == ["", "†"]
    assert set(csv["in_sample_scans"]) == {0, 1}


def test_user_checkpoint_with_recipe_defaults_is_marked_for_them(tmp_path, wads_root):
    """Default recipe (second-pass training, collision="second_pass"): both were chosen on the
    validation frames' labels, so a val row is marked for that -- never for training data."""
    from liornet.filter import LIORNetFilter

    ckpt = _train_liornet(tmp_path, wads_root, "recipe.pt")
    f = LIORNetFilter(weights=str(ckpt))
    f.prepare()
    o = in_sample(f.seen_data(), "wads", WADS_MINI_VAL)
    assert o.marker == "†" and o.kinds == ("selected with labels",)
    assert "second_pass_training" in o.detail and "collision='second_pass'" in o.detail


def test_liornet_training_is_label_independent(tmp_path, monkeypatch):
    """Scrambled labels (and meta["semantic"]) give bit-identical weights, and no scan reaching
    the training code carries either."""
    from snowbench.datasets import toy

    import liornet.data
    from liornet.train import train_main
    from snowbench.nn.checkpoint import load_checkpoint

    reached = []
    real_prepare = liornet.data.prepare_sample

    def guarded(scan, *a, **kw):
        assert scan.label is None, f"labels reached LIORNet training ({scan.source_id})"
        assert "semantic" not in scan.meta, f"meta['semantic'] reached LIORNet training ({scan.source_id})"
        reached.append(scan.source_id)
        return real_prepare(scan, *a, **kw)

    monkeypatch.setattr(liornet.data, "prepare_sample", guarded)
    orig = toy.make_toy_scan

    def with_semantic(*args, **kw):
        s = orig(*args, **kw)
        return s.with_(meta={**s.meta, "semantic": np.where(s.label == 1, 110, 40).astype(np.uint16)})

    def scrambled(*args, **kw):
        s = with_semantic(*args, **kw)
        g = np.random.default_rng(99)
        return s.with_(label=g.integers(0, 2, len(s)).astype(np.int8),
                       meta={**s.meta, "semantic": g.permutation(s.meta["semantic"])})

    def run(name, make):
        monkeypatch.setattr(toy, "make_toy_scan", make)
        out = tmp_path / name
        assert train_main(["--dataset", "toy", "--dataset-param", "n_scans=2", *TINY, "--out", str(out)]) == 0
        return load_checkpoint(out)

    a, b = run("a.pt", with_semantic), run("b.pt", scrambled)
    assert reached and len(reached) == 4
    assert a.state_dict.keys() == b.state_dict.keys()
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k


def test_shipped_lisnownet_wads_mini_weights_record_training_and_validation_frames():
    f = snowbench.create_filter("lisnownet")
    f.prepare()
    by_role = {r.role: r for r in f.seen_data()}
    assert by_role["trained"].dataset == "wads" and by_role["trained"].read == "points"
    assert list(by_role["trained"].scan_ids) == [f"36/0422{k}" for k in range(23, 31)]
    for role in ("validated", "selected", "calibrated"):
        assert by_role[role].read == "labels" and list(by_role[role].scan_ids) == [f"36/0422{k}" for k in range(31, 35)]


def test_shipped_student_is_distilled_from_the_shipped_weights_and_inherits_their_provenance():
    """liornet/weights/liornet-unet4-distilled.pt (weights="student"): a U-Net of base width 4
    whose record names the shipped teacher by its file digest, trained on the 24
    synthetic-default scans, and carrying every seen-data record of the teacher, so its rows
    are marked as the teacher's are."""
    from liornet.filter import SHIPPED_WEIGHTS, STUDENT_WEIGHTS, LIORNetFilter
    from snowbench.nn.backends import file_digest
    from snowbench.nn.checkpoint import load_checkpoint

    teacher, student = load_checkpoint(SHIPPED_WEIGHTS), load_checkpoint(STUDENT_WEIGHTS)
    assert (student.arch["backbone"], student.arch["base_channels"]) == ("unet", 4)
    assert student.extra["teacher"]["sha256"] == file_digest(SHIPPED_WEIGHTS)
    assert student.extra["train_config"]["teacher"] == "shipped"
    assert all(r in student.provenance["seen"] for r in teacher.provenance["seen"])
    trained = [r for r in student.seen_data() if r.role == "trained"]
    assert {(r.dataset, tuple(r.scan_ids)) for r in trained} == {("synthetic-default", tuple(SYNTH_IDS))}
    assert any("distilled" in r.what for r in trained)
    f = LIORNetFilter(weights="student")
    assert f.weights_path() == STUDENT_WEIGHTS
    f.prepare()
    t = snowbench.create_filter("liornet")
    t.prepare()
    for ids in (WADS_MINI_VAL, WADS_MINI_TRAIN):
        assert in_sample(f.seen_data(), "wads", ids).marker == in_sample(t.seen_data(), "wads", ids).marker


@pytest.mark.data
@pytest.mark.slow
def test_shipped_student_follows_its_teacher_on_the_val_frames(wads_root):
    """The student's masks on the 4 wads-mini val frames against the teacher's, and both
    against the labels (counts by numpy here): the student agrees with the teacher on at least
    98.5 % of the points (98.98 % measured over all 12 frames, liornet/weights/README.md) and
    keeps pooled F1 within 0.04 of the teacher's (0.9318 against 0.9574 measured)."""
    from liornet.filter import LIORNetFilter

    ds = snowbench.create_dataset("wads", root=str(wads_root), split="val")
    t, s = LIORNetFilter(), LIORNetFilter(weights="student")
    agree = n = 0
    counts = {"t": np.zeros(3, int), "s": np.zeros(3, int)}
    for i in range(len(ds)):
        scan = ds.load(i)
        mt, ms = t.predict_snow(scan), s.predict_snow(scan)
        agree, n = agree + int(np.sum(mt == ms)), n + len(mt)
        keep, y = scan.label >= 0, scan.label == 1
        for k, m in (("t", mt), ("s", ms)):
            counts[k] += [np.sum(m & y & keep), np.sum(m & ~y & keep), np.sum(~m & y & keep)]

    def f1(c):
        return 2 * c[0] / (2 * c[0] + c[1] + c[2])

    assert agree / n >= 0.985, agree / n
    assert f1(counts["t"]) - f1(counts["s"]) <= 0.04, (f1(counts["t"]), f1(counts["s"]))
