"""LIORNet networks, training (loss falls, uncertainty weights move, resume), checkpoints and
the inference filter on small scans. Each training run takes a few seconds on a CPU."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from snowbench.datasets.toy import make_toy_scan  # noqa: E402

from liornet.filter import LIORNetFilter, load_model  # noqa: E402
from liornet.networks import build_network  # noqa: E402
from liornet.train import TrainConfig, train, train_main  # noqa: E402
from snowbench.nn.checkpoint import CheckpointError, save_checkpoint  # noqa: E402

TINY = dict(base_channels=4, crop_width=64, batch_size=2, threads=1)


@pytest.fixture(scope="module")
def scans():
    return [make_toy_scan(seed=i, source_id=f"toy/{i}") for i in range(2)]


# A list of Scans written to a checkpoint must say what it is (the toy dataset's ids).
PROV = {"seen": [{"dataset": "toy", "scan_ids": ["toy/0", "toy/1"], "read": "points", "role": "trained",
                  "what": "test scans", "fingerprint": None}]}


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory, scans):
    out = tmp_path_factory.mktemp("liornet") / "tiny.pt"
    train(scans, TrainConfig(epochs=2, **TINY), out=out, provenance=PROV)
    return out


@pytest.mark.parametrize("backbone", ["unet", "unetpp"])
@pytest.mark.parametrize("ds", [False, True])
def test_network_shapes(backbone, ds):
    net = build_network(backbone, in_channels=4, base_channels=4, deep_supervision=ds)
    x = torch.randn(1, 4, 20, 40)  # not divisible by 16: heads still come back at full size
    outs = net(x)
    assert len(outs) == (4 if ds else 1)
    assert all(o.shape == (1, 1, 20, 40) for o in outs)
    with pytest.raises(ValueError, match="backbone"):
        build_network("resnet")


@pytest.mark.slow
def test_training_loss_falls(scans):
    res = train(scans, TrainConfig(epochs=8, crops_per_scan=2, lr=3e-3, **TINY))
    first, last = res.history[0], res.history[-1]
    assert last["intensity"] < 0.8 * first["intensity"], [h["intensity"] for h in res.history]
    assert last["loss"] < first["loss"]
    # fixed weights: log sigma never moves
    assert all(h["log_sigma_intensity"] == 0.0 for h in res.history)


@pytest.mark.slow
def test_uncertainty_weights_move(scans):
    res = train(scans, TrainConfig(epochs=3, uw="all", lr=1e-2, **TINY))
    sig = np.array([[h[f"log_sigma_{t}"] for t in ("intensity", "reflectivity", "edge", "sparsity", "threshold")]
                    for h in res.history])
    assert np.abs(sig[-1]).max() > 1e-3 and not np.allclose(sig[0], sig[-1])
    # the sparsity term's log sigma learns although the term gives the network no gradient
    assert abs(sig[-1, 3]) > 0
    # last20: UW only in the last 20 % of the epochs
    cfg = TrainConfig(epochs=5, uw="last20", **TINY)
    assert [cfg.uses_uncertainty(e) for e in range(5)] == [False, False, False, False, True]


@pytest.mark.slow
def test_resume_equals_uninterrupted(tmp_path, scans):
    cfg3 = TrainConfig(epochs=3, **TINY)
    out = tmp_path / "r.pt"
    first = train(scans, cfg3, out=out, stop_after_epochs=2, provenance=PROV)  # an interrupted run
    assert len(first.history) == 2
    resumed = train(scans, cfg3, out=out, resume=True, provenance=PROV)
    straight = train(scans, cfg3)
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3]
    a = resumed.model.state_dict()
    b = straight.model.state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], msg=k)


def test_checkpoint_errors(tmp_path, tiny_ckpt):
    net, ck = load_model(tiny_ckpt)
    assert ck.arch["backbone"] == "unetpp" and ck.arch["base_channels"] == 4
    assert "pseudo_config" in ck.extra and "train_config" in ck.extra
    with pytest.raises(CheckpointError, match="architecture mismatch"):
        load_model(tiny_ckpt, backbone="unet")
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match="corrupt.pt"):
        load_model(bad)
    with pytest.raises(CheckpointError, match="file not found"):
        load_model(tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    save_checkpoint(other, torch.nn.Linear(2, 2), arch={"model": "lisnownet"})
    with pytest.raises(CheckpointError, match="not a LIORNet checkpoint"):
        load_model(other)
    f = LIORNetFilter(weights=str(bad))
    with pytest.raises(CheckpointError, match="corrupt.pt"):
        f.predict_snow(make_toy_scan())


@pytest.mark.slow
def test_filter_on_small_scan(tiny_ckpt):
    from snowbench.projection import project_scan

    scan = make_toy_scan(seed=5)
    f = LIORNetFilter(weights=str(tiny_ckpt), postprocess=False)
    mask, score = f.predict_with_score(scan)
    assert mask.dtype == bool and mask.shape == (len(scan),)
    assert score.dtype == np.float32 and ((score >= 0) & (score <= 1)).all()
    np.testing.assert_array_equal(mask, score > 0.5)
    np.testing.assert_array_equal(f.score_snow(scan), score)
    # per-point back-projection: with collision="pixel" points sharing a pixel share its score;
    # with the default second pass, chosen points keep exactly their pixel's first-pass value.
    # That is a property of the code (the same forward's image, indexed): compared exactly.
    from liornet import inference
    from snowbench.threads import resolve_threads, torch_threads

    proj = project_scan(scan)
    pix = proj.row.astype(np.int64) * proj.width + proj.col
    images, _ = inference.build_pass_images(scan, reflectivity=f.reflectivity, collision=f.collision)
    with torch_threads(resolve_threads(f.threads)):  # the filter's thread count: blocking depends on it
        first = inference.forward_probabilities(f.infer_net_, images)[0]  # (H, W), same batch of 2 as the filter
    chosen = proj.chosen()
    np.testing.assert_array_equal(score[chosen], first[proj.row, proj.col][chosen])
    fp = LIORNetFilter(weights=str(tiny_ckpt), postprocess=False, collision="pixel")
    sp = fp.score_snow(scan)
    for p in np.unique(pix[proj.collided()])[:20]:
        same = pix == p
        assert np.unique(sp[same]).size == 1
    # "pixel" runs a batch of 1, the second pass a batch of 2: the convolution kernels may block
    # them differently, so on some CPUs (AVX2 AMD EPYC: 43 of 4,054 points, 1 ulp) the two agree
    # only to rounding. A property of the kernels, not of the code: a stated bound.
    np.testing.assert_allclose(score[chosen], sp[chosen], rtol=0, atol=1e-6)
    # post-processing: nothing beyond the range limit or at/below the ground stays snow
    g = LIORNetFilter(weights=str(tiny_ckpt), postprocess=True, pp_range_m=5.0, threshold=0.0)
    m2, s2 = g.predict_with_score(scan)
    out = (scan.range > 5.0) | (scan.xyz[:, 2] <= -scan.profile.mounting_height_m + 0.25)
    assert not m2[out].any() and (s2[out] == 0).all()
    np.testing.assert_array_equal(m2[~out], score[~out] > 0.0)
    assert type(f)(**f.get_params()).get_params() == f.get_params()


def test_train_main_cli(tmp_path, capsys):
    out = tmp_path / "cli.pt"
    rc = train_main(["--dataset", "toy", "--dataset-param", "n_scans=2", "--epochs", "1", "--base-channels", "4",
                     "--crop-width", "64", "--threads", "1", "--no-ds", "--backbone", "unet", "--out", str(out), "--quiet"])
    assert rc == 0 and out.is_file()
    net, ck = load_model(out)
    assert ck.arch["backbone"] == "unet" and ck.arch["deep_supervision"] is False
    assert ck.extra["dataset"]["name"] == "toy"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("epochs: 1\nbogus_option: 3\n")
    assert train_main(["--config", str(cfg), "--dataset", "toy", "--out", str(out)]) == 2
    assert "bogus_option" in capsys.readouterr().err


def test_import_liornet_does_not_import_torch():
    code = ("import sys, liornet, liornet.filter, liornet.pseudolabels, liornet.postprocess, snowbench; "
            "snowbench.list_filters(); assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_pseudolabels_cli_on_dataset_scan(tmp_path, capsys):
    from snowbench.datasets.toy import ToyDataset

    from liornet.cli import pseudolabels_main
    from liornet.pseudolabels import cascade

    fig = tmp_path / "pl.png"
    assert pseudolabels_main(["toy:1", "--figure", str(fig)]) == 0
    text = capsys.readouterr().out
    pl = cascade(ToyDataset()[1])
    for stage, m in pl.stage.items():
        assert f"{stage:<8} {int(m.sum()):>8}" in text  # printed counts = the cascade's
    assert "precision" in text and fig.is_file() and fig.stat().st_size > 1000
    assert pseudolabels_main(["nonsense", "--no-figure"]) == 2


def test_pseudolabels_cli_on_bin_with_labels(tmp_path, capsys):
    from liornet.cli import pseudolabels_main

    s = make_toy_scan(seed=2)
    (tmp_path / "velodyne").mkdir()
    (tmp_path / "labels").mkdir()
    pts = np.column_stack([s.xyz, s.intensity]).astype(np.float32)
    pts.tofile(tmp_path / "velodyne" / "000001.bin")
    np.where(s.label == 1, 110, 40).astype(np.uint32).tofile(tmp_path / "labels" / "000001.label")
    assert pseudolabels_main([str(tmp_path / "velodyne" / "000001.bin"), "--no-figure"]) == 0
    out = capsys.readouterr().out
    assert f"ground truth: {int((s.label == 1).sum())} snow points" in out


@pytest.mark.slow
def test_study_cli_prints_paper_tables(capsys, tmp_path):
    from liornet.cli import study_main
    from snowbench.results import load_run

    rc = study_main(["config", "--dataset", "toy", "--dataset-param", "n_scans=2", "--scans", "1", "--eval-scans", "1",
                     "--epochs", "1", "--base-channels", "4", "--crop-width", "32", "--crops-per-scan", "1",
                     "--threads", "1", "--quiet", "--out", str(tmp_path / "run")])
    assert rc == 0
    run = load_run(tmp_path / "run")  # the tables' counts are a run of the harness, with its manifest
    assert run.manifest["status"] == "complete" and len(run.manifest["filters"]) == 12
    assert len(list((tmp_path / "run-weights").glob("*.pt"))) == 6
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert [int(r.split("|")[1]) for r in rows] == list(range(1, 13))
    assert [r.split("|")[2].strip() for r in rows] == ["X"] * 4 + ["20%"] * 4 + ["100%"] * 4


class _NearIsSnow(torch.nn.Module):
    """Stand-in network: snow iff the pixel's range channel says 'near' (r < ~8 m)."""

    def forward(self, x):
        return [40.0 * (0.4 - x[:, :1]) * x[:, 3:4] - 20.0 * (1 - x[:, 3:4])]


def test_collided_points_second_pass():
    from liornet.filter import predict_points
    from snowbench.scan import Scan
    from snowbench.sensors import WADS64

    # three points on one beam direction: a near flake at 2 m, a wall at 30 m behind it, and a
    # dual return of the flake 1 cm further (same surface); plus one lone wall point elsewhere
    d = np.array([1.0, 0.0, 0.0])
    xyz = np.array([2.0 * d, 30.0 * d, 2.01 * d, [0.0, 30.0, 0.0]], dtype=np.float32)
    s = Scan(xyz=xyz, intensity=np.zeros(4, np.float32), profile=WADS64)
    net = _NearIsSnow()
    pixel = predict_points(net, s, collision="pixel") > 0.5
    second = predict_points(net, s, collision="second_pass") > 0.5
    assert pixel.tolist() == [True, True, True, False]  # the wall inherits the flake's pixel
    assert second.tolist() == [True, False, True, False]  # its own pass says wall
    one = predict_points(net, s, collision="second_pass", max_passes=1) > 0.5
    np.testing.assert_array_equal(one, pixel)
    with pytest.raises(ValueError, match="collision"):
        predict_points(net, s, collision="bogus")


def test_second_pass_training_image():
    from liornet.data import prepare_sample, second_pass_points
    from snowbench.projection import project_scan
    from snowbench.scan import Scan
    from snowbench.sensors import WADS64

    base = make_toy_scan(seed=4)
    rng = np.random.default_rng(0)
    # put 200 wall points exactly behind 200 existing near points (same pixel, another surface)
    near = np.flatnonzero(base.range < 6)[:200]
    behind = base.xyz[near] * 4.0
    xyz = np.vstack([base.xyz, behind]).astype(np.float32)
    inten = np.concatenate([base.intensity, rng.integers(5, 40, len(near))]).astype(np.float32)
    s = Scan(xyz=xyz, intensity=inten, profile=WADS64)
    out = prepare_sample(s, second_pass=True)
    idx = np.flatnonzero(second_pass_points(project_scan(s), s.range))
    assert set(range(len(base), len(s))) <= set(idx.tolist())  # the hidden walls need a second image
    sec = out["second"]
    proj2 = sec["projection"]
    assert proj2.n_points == idx.size
    chosen2 = idx[proj2.pixel_index[proj2.valid()]]  # original index of each second-image pixel
    np.testing.assert_array_equal(sec["target"][0][proj2.valid()], out["pseudo"].final[chosen2].astype(np.float32))
    assert out["pseudo"].final[len(base):].sum() == 0  # bright walls are no snow


# ---- distillation (--teacher): issue 24's smaller student --------------------------------------
def test_distillation_learns_the_teachers_probabilities_and_inherits_its_provenance(tmp_path, scans, tiny_ckpt):
    """A student trained on a teacher's outputs: its loss is the cross-entropy against them (the
    teacher's probability on every training image, computed independently here), it falls, and
    the checkpoint records the teacher and every seen-data record of the teacher's."""
    from liornet.data import IN_CHANNELS
    from liornet.pseudolabels import PseudoLabelConfig
    from liornet.train import distillation_loss, prepare_training_samples, with_teacher_probabilities
    from snowbench.nn.backends import file_digest

    samples, _ = prepare_training_samples(scans, PseudoLabelConfig())
    teacher, _ = load_model(tiny_ckpt)
    with_t = with_teacher_probabilities(samples, teacher)
    for s, t in zip(samples, with_t, strict=True):
        assert t.shape[0] == s.shape[0] + 1 and torch.equal(t[:-1], s)
        with torch.no_grad():
            want = torch.sigmoid(teacher(s[None, :IN_CHANNELS])[-1])[0]  # all heads: the main one is last
        torch.testing.assert_close(t[-1:], want, rtol=0, atol=1e-6)
    # the loss against a hand-computed masked BCE
    logits = torch.randn(1, 1, 4, 5)
    target = torch.rand(1, 1, 4, 5)
    valid = (torch.rand(1, 1, 4, 5) > 0.3).float()
    bce = -(target * torch.log(torch.sigmoid(logits)) + (1 - target) * torch.log(1 - torch.sigmoid(logits)))
    torch.testing.assert_close(distillation_loss([logits, logits], target, valid), (bce * valid).sum() / valid.sum())

    out = tmp_path / "student.pt"
    cfg = TrainConfig(epochs=4, backbone="unet", crops_per_scan=2, lr=3e-3, teacher=str(tiny_ckpt), **TINY)
    own = {"seen": [{"dataset": "toy", "scan_ids": ["toy/0"], "read": "points", "role": "trained",
                     "what": "the student's own record", "fingerprint": None}]}
    res = train(scans, cfg, out=out, provenance=own)
    assert res.history[-1]["distill"] < res.history[0]["distill"], [h["distill"] for h in res.history]
    _, ck = load_model(out)
    assert ck.arch["backbone"] == "unet"
    assert ck.extra["teacher"] == {"name": "tiny.pt", "sha256": file_digest(tiny_ckpt), "arch": load_model(tiny_ckpt)[1].arch}
    seen = ck.provenance["seen"]
    assert own["seen"][0] in seen and all(r in seen for r in load_model(tiny_ckpt)[1].provenance["seen"])


def test_distillation_cli_names_a_missing_or_corrupt_teacher(tmp_path, capsys):
    base = ["--dataset", "toy", "--dataset-param", "n_scans=1", "--epochs", "1", "--base-channels", "4",
            "--crop-width", "64", "--threads", "1", "--out", str(tmp_path / "s.pt"), "--quiet"]
    assert train_main(base + ["--teacher", str(tmp_path / "nope.pt")]) == 2
    assert "nope.pt" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage" * 20)
    assert train_main(base + ["--teacher", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.pt" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s.pt").exists()
