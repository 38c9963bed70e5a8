"""One --resume convention for every trainer: ``--resume CKPT`` continues from CKPT, a bare
``--resume`` from --out when it exists; training goes on writing --out."""

import pytest

from snowbench.resume import resume_source


def test_resume_source(tmp_path):
    out = tmp_path / "out.pt"
    assert resume_source(None, out) is None
    assert resume_source("", out) is None          # bare --resume, nothing written yet: start afresh
    out.write_bytes(b"x")
    assert resume_source("", out) == out            # bare --resume: continue --out
    other = tmp_path / "other.pt"
    with pytest.raises(FileNotFoundError, match=r"--resume .*other.pt: no checkpoint file there"):
        resume_source(str(other), out)
    other.write_bytes(b"y")
    assert resume_source(str(other), out) == other


@pytest.mark.parametrize("module", ["snowbench.filters.lisnownet.train", "liornet.train"])
def test_both_trainers_parse_resume_alike(module):
    import importlib

    build = importlib.import_module(module).build_parser
    req = ["--out", "o.pt"]
    assert build().parse_args(req).resume is None
    assert build().parse_args([*req, "--resume"]).resume == ""
    assert build().parse_args([*req, "--resume", "c.pt"]).resume == "c.pt"
    assert "CKPT" in build().format_help()


def test_liornet_resume_from_another_checkpoint(tmp_path, capsys):
    pytest.importorskip("torch")
    from liornet.train import train_main
    from snowbench.nn.checkpoint import load_checkpoint

    base = ["--dataset", "toy", "--dataset-param", "n_scans=2", "--base-channels", "4", "--crop-width", "64",
            "--threads", "1", "--no-ds", "--backbone", "unet", "--quiet"]
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    assert train_main([*base, "--epochs", "2", "--stop-after-epochs", "1", "--out", str(a)]) == 0
    before = a.read_bytes()
    assert train_main([*base, "--epochs", "2", "--out", str(b), "--resume", str(a)]) == 0
    assert a.read_bytes() == before                  # CKPT is read, not written
    ck = load_checkpoint(b)
    assert [h["epoch"] for h in ck.extra["history"]] == [1, 2]
    capsys.readouterr()
    assert train_main([*base, "--epochs", "2", "--out", str(b), "--resume", str(tmp_path / "nope.pt")]) == 2
    assert "no checkpoint file there" in capsys.readouterr().err


@pytest.mark.slow
def test_liornet_refuses_to_resume_with_other_settings(tmp_path, capsys):
    """The trainers share one resume check (snowbench.nn.trainer.resume_into): LIORNet, like
    LiSnowNet, names the setting that differs and exits 2 before training."""
    pytest.importorskip("torch")
    from liornet.train import train_main

    base = ["--dataset", "toy", "--dataset-param", "n_scans=2", "--base-channels", "4", "--threads", "1",
            "--no-ds", "--backbone", "unet", "--quiet", "--epochs", "2"]
    a = tmp_path / "a.pt"
    assert train_main([*base, "--crop-width", "64", "--stop-after-epochs", "1", "--out", str(a)]) == 0
    capsys.readouterr()
    assert train_main([*base, "--crop-width", "128", "--out", str(tmp_path / "b.pt"), "--resume", str(a)]) == 2
    err = capsys.readouterr().err
    assert "crop_width=64, now 128" in err and "resume with the same settings" in err
    assert not (tmp_path / "b.pt").exists()
