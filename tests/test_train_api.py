"""The two learned methods are trained the same way from Python: ``train(scans, cfg, ...)``.

LiSnowNet's function gives the weights its command gives (the command is a thin layer over
it); both return the shared ``TrainResult``; configuration errors are one line naming the
option; LIORNet's post-processing is an inference option, refused by its trainer.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def _toy(n=2, seed=0):
    import snowbench

    return snowbench.create_dataset("toy", n_scans=n, seed=seed)


def _weights(path):
    from snowbench.nn.checkpoint import load_checkpoint

    return load_checkpoint(path)


def test_both_trainers_have_the_same_function_api():
    from snowbench.filters.lisnownet import train as lisnownet_train

    from liornet import train as liornet_train

    for mod in (lisnownet_train, liornet_train):
        params = list(inspect.signature(mod.train).parameters)
        assert params[:2] == ["scans", "cfg"], mod.__name__
        for kw in ("out", "resume", "quiet", "provenance"):
            assert kw in params, (mod.__name__, kw)
        assert hasattr(mod.TrainConfig, "to_dict")


@pytest.mark.slow
def test_lisnownet_function_equals_the_command(tmp_path):
    from snowbench.filters.lisnownet.train import TrainConfig, train, train_main

    from snowbench.nn.training import TrainResult

    cli = tmp_path / "cli.pt"
    assert train_main(["--dataset", "toy", "--dataset-param", "n_scans=2", "--synthetic-scans", "1", "--epochs", "2",
                       "--batch-size", "2", "--crop-width", "128", "--seed", "3", "--threads", "1", "--quiet",
                       "--out", str(cli)]) == 0
    cfg = TrainConfig(epochs=2, batch_size=2, crop_width=128, seed=3, threads=1, synthetic_scans=1)
    res = train(_toy(), cfg, out=tmp_path / "fn.pt", name="toy")
    assert isinstance(res, TrainResult) and res.out == tmp_path / "fn.pt" and len(res.history) == 2
    a, b = _weights(cli), _weights(tmp_path / "fn.pt")
    assert a.state_dict.keys() == b.state_dict.keys()
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k
    assert b.extra["train_config"] == cfg.to_dict() and b.extra["labels_read"] is False
    assert [r["dataset"] for r in b.provenance["seen"] if r["role"] == "trained"] == ["toy"]
    # a plain list of Scans trains the same network as the dataset it came from (no file written)
    ds = _toy()
    res_list = train([ds.load(i) for i in range(len(ds))], cfg, name="toy")
    for k, v in res_list.model.state_dict().items():
        assert torch.equal(v, b.state_dict[k]), k


@pytest.mark.slow
def test_lisnownet_function_validates_and_exports_the_best_epoch(tmp_path):
    from snowbench.filters.lisnownet.train import TrainConfig, train

    res = train(_toy(), TrainConfig(epochs=2, batch_size=2, crop_width=128, threads=1), name="toy",
                val_scans=_toy(2, seed=9), val_name="toy", val_taus=(1e-3,), export=tmp_path / "best.pt",
                export_best="val_f1")
    best = _weights(tmp_path / "best.pt")
    f1 = [h["val_f1"] for h in res.history]
    assert best.extra["selected_on"]["epoch"] == int(np.nanargmax(f1)) + 1
    roles = {(r["role"], r["read"]) for r in best.provenance["seen"]}
    assert roles == {("trained", "points"), ("validated", "labels"), ("selected", "labels")}


@pytest.mark.parametrize("kw, msg", [
    ({"epochs": 0}, "epochs must be >= 1, got 0"),
    ({"crop_width": 100}, "crop_width must be 0 or a multiple of 64"),
    ({"synthetic_sensors": "wads64,hdl64"}, "unknown sensor 'hdl64'"),
    ({"min_keep": 0.0}, "min_keep must be in (0, 1]"),
])
def test_lisnownet_config_errors_are_one_line(kw, msg):
    from snowbench.filters.lisnownet.train import TrainConfig

    with pytest.raises(ValueError, match=None) as info:
        TrainConfig(**kw)
    assert msg in str(info.value) and "\n" not in str(info.value)


def test_lisnownet_command_names_the_flag(tmp_path, capsys):
    from snowbench.filters.lisnownet.train import train, train_main

    assert train_main(["--dataset", "toy", "--epochs", "0", "--out", str(tmp_path / "x.pt")]) == 2
    assert "--epochs must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no training scans"):
        train(None)
    with pytest.raises(ValueError, match="export_best needs export and validation scans"):
        train(_toy(1), export_best="val_f1")


def test_liornet_training_refuses_post_processing_options(tmp_path, capsys):
    from liornet.train import TrainConfig, train_main

    assert "pp" not in TrainConfig.__dataclass_fields__ and "pp_range_m" not in TrainConfig.__dataclass_fields__
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("epochs: 1\npp_range_m: 20\n")
    assert train_main(["--config", str(cfg), "--dataset", "toy", "--out", str(tmp_path / "x.pt")]) == 2
    err = capsys.readouterr().err
    assert "inference option" in err and "liornet.pp_range_m" in err and err.count("\n") == 1
    with pytest.raises(SystemExit):  # the flags are gone, not silently ignored
        train_main(["--no-pp", "--dataset", "toy", "--out", str(tmp_path / "x.pt")])


def test_liornet_resume_from_a_corrupt_checkpoint_is_one_line(tmp_path, capsys):
    from liornet.train import train_main

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    rc = train_main(["--dataset", "toy", "--dataset-param", "n_scans=1", "--epochs", "1", "--crop-width", "64",
                     "--base-channels", "4", "--quiet", "--out", str(tmp_path / "x.pt"), "--resume", str(bad)])
    err = capsys.readouterr().err
    assert rc == 2 and "bad.pt" in err and err.count("\n") == 1
    assert not (tmp_path / "x.pt").exists()


def test_a_checkpoint_of_a_list_of_scans_needs_provenance(tmp_path):
    """A list of Scans cannot say which dataset scans they are (WADS source ids are not its scan
    ids), so a checkpoint trained on one would miss its in-sample marker: refused without
    provenance=, for both trainers; a dataset records itself."""
    from snowbench.filters.lisnownet.train import TrainConfig, train

    from liornet.train import TrainConfig as LConfig
    from liornet.train import train as train_liornet

    ds = _toy(1)
    for fn, cfg in ((train, TrainConfig(epochs=1, crop_width=128, batch_size=1)),
                    (train_liornet, LConfig(epochs=1, base_channels=4, crop_width=64, batch_size=1))):
        with pytest.raises(ValueError, match="pass the dataset itself, or provenance="):
            fn([ds.load(0)], cfg, out=tmp_path / "x.pt")
        assert not (tmp_path / "x.pt").exists()
    with pytest.raises(ValueError, match="val_scans must be a dataset"):
        train(ds, TrainConfig(epochs=1, crop_width=128, batch_size=1), val_scans=[ds.load(0)])
    res = train(ds, TrainConfig(epochs=1, crop_width=128, batch_size=1, threads=1), out=tmp_path / "l.pt")
    assert res.extra["dataset"] == "toy"
    lres = train_liornet(ds, LConfig(epochs=1, base_channels=4, crop_width=64, batch_size=1, threads=1),
                         out=tmp_path / "r.pt")
    for path in (tmp_path / "l.pt", tmp_path / "r.pt"):
        trained = [r for r in _weights(path).provenance["seen"] if r["role"] == "trained"]
        assert [(r["dataset"], r["scan_ids"]) for r in trained] == [("toy", ["toy/000"])], path
    assert lres.out == tmp_path / "r.pt"


@pytest.mark.parametrize("trainer", ["lisnownet", "liornet"])
def test_resume_from_a_finished_checkpoint_still_writes_out(tmp_path, trainer, capsys):
    """--resume CKPT --out OTHER with nothing left to train: OTHER holds the continued run."""
    if trainer == "lisnownet":
        from snowbench.filters.lisnownet.train import train_main
    else:
        from liornet.train import train_main
    common = ["--dataset", "toy", "--dataset-param", "n_scans=1", "--epochs", "1", "--crop-width", "128",
              "--quiet", "--threads", "1"]
    if trainer == "liornet":
        common += ["--base-channels", "4"]
    assert train_main([*common, "--out", str(tmp_path / "a.pt")]) == 0
    assert train_main([*common, "--out", str(tmp_path / "b.pt"), "--resume", str(tmp_path / "a.pt")]) == 0
    a, b = _weights(tmp_path / "a.pt"), _weights(tmp_path / "b.pt")
    assert b.epoch == a.epoch == 1
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k


def test_resume_values_are_checked_before_any_work(tmp_path):
    from snowbench.filters.lisnownet.train import TrainConfig, train

    from liornet.train import TrainConfig as LConfig
    from liornet.train import train as train_liornet

    with pytest.raises(ValueError, match="resume=True .* needs out"):
        train(_toy(1), TrainConfig(epochs=1), resume=True)
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        train(_toy(1), TrainConfig(epochs=1), resume=tmp_path / "nope.pt", out=tmp_path / "x.pt")
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        train_liornet(None, LConfig(epochs=1), samples=[], resume=tmp_path / "nope.pt")


@pytest.mark.parametrize("kw, msg", [
    ({"threads": 0}, "threads must be >= 1"),
    ({"lr": 0.0}, "lr must be > 0"),
    ({"beta": 1.5}, "beta must be in [0, 1]"),
    ({"alpha": -1.0}, "alpha must be > 0"),
    ({"device": "tpu"}, "device must be 'cpu'"),
    ({"epochs": "20"}, "epochs must be an integer, got '20'"),
    ({"crop_width": -64}, "crop_width must be >= 0"),
])
def test_lisnownet_config_checks_every_hyperparameter(kw, msg):
    from snowbench.filters.lisnownet.train import TrainConfig

    with pytest.raises(ValueError) as info:
        TrainConfig(**kw)
    assert msg in str(info.value)


def test_cuda_without_cuda_is_one_line(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    from snowbench.filters.lisnownet.train import train_main

    assert train_main(["--dataset", "toy", "--device", "cuda", "--out", str(tmp_path / "x.pt"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "CUDA is not available" in err and err.count("\n") == 1


def test_unknown_synthetic_sensor_names_the_flag(tmp_path, capsys):
    from snowbench.filters.lisnownet.train import train_main

    assert train_main(["--synthetic-scans", "1", "--synthetic-sensors", "hdl64", "--out", str(tmp_path / "x.pt")]) == 2
    assert "--synthetic-sensors: unknown sensor 'hdl64'" in capsys.readouterr().err


def test_lisnownet_validation_keywords_are_checked():
    from snowbench.filters.lisnownet.train import Validation, train

    with pytest.raises(TypeError, match="unexpected keyword argument 'val_scan'"):
        train(_toy(1), val_scan=_toy(1))
    with pytest.raises(TypeError, match="not both"):
        train(_toy(1), validation=Validation(_toy(1)), val_scans=_toy(1))


@pytest.mark.slow
def test_lisnownet_validation_object_equals_the_keywords(tmp_path):
    """validation=Validation(...) and the earlier val_* keywords train and record the same."""
    from snowbench.filters.lisnownet.train import TrainConfig, Validation, train

    cfg = TrainConfig(epochs=1, batch_size=2, crop_width=128, threads=1)
    a = train(_toy(), cfg, name="toy", out=tmp_path / "a.pt", val_scans=_toy(2, seed=9), val_name="toy", val_taus=(1e-3,))
    b = train(_toy(), cfg, name="toy", out=tmp_path / "b.pt",
              validation=Validation(_toy(2, seed=9), name="toy", taus=(1e-3,)))
    assert [{k: v for k, v in h.items() if k != "seconds"} for h in a.history] == \
           [{k: v for k, v in h.items() if k != "seconds"} for h in b.history]
    wa, wb = _weights(tmp_path / "a.pt"), _weights(tmp_path / "b.pt")
    assert all(torch.equal(wa.state_dict[k], wb.state_dict[k]) for k in wa.state_dict)
    assert wa.provenance == wb.provenance and "val_tau0.001_f1" in b.history[-1]
