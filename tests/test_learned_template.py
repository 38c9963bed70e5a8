"""docs/learned-methods.md, walked through: a toy learned plugin written from the template
(tests/toylearned/) passes the filter conformance kit and trains through the shared trainer
skeleton of snowbench.nn.trainer (resume check, validation, export-best, provenance)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.torch
torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("package", ["tests/toylearned", "filters/lisnownet", "liornet"])
def test_every_learned_method_has_the_template_modules(package):
    from toylearned import MODULES

    assert sorted(p.stem for p in (ROOT / package).glob("*.py") if p.stem in MODULES) == sorted(MODULES)


def _toy(n, seed):
    import snowbench

    return snowbench.create_dataset("toy", n_scans=n, seed=seed)


@pytest.mark.slow
def test_toy_plugin_trains_and_passes_the_conformance_kit(tmp_path):
    from toylearned.filter import ToyLearned
    from toylearned.train import TrainConfig, train

    from snowbench.testing import check_filter

    res = train(_toy(3, 0), TrainConfig(epochs=3), out=tmp_path / "ckpt.pt", val_dataset=_toy(2, 7),
                export=tmp_path / "best.pt")
    assert [h["epoch"] for h in res.history] == [1, 2, 3]
    report = check_filter(ToyLearned(weights=str(tmp_path / "best.pt")))
    assert all(v is None for v in report.results.values()), report.results


def test_validation_figures_are_the_pooled_counts(tmp_path):
    """Each epoch's val_precision/val_recall equal a numpy recount of the epoch's masks."""
    from toylearned.inference import probabilities
    from toylearned.model import load_model
    from toylearned.train import TrainConfig, train

    val = _toy(2, 7)
    train(_toy(3, 0), TrainConfig(epochs=1), out=tmp_path / "ckpt.pt", val_dataset=val)
    net, ckpt = load_model(tmp_path / "ckpt.pt")
    tp = fp = fn = 0
    for i in range(len(val)):
        s = val.load(i)
        m, y = probabilities(net, s) > 0.5, s.label == 1
        tp, fp, fn = tp + int((m & y).sum()), fp + int((m & ~y).sum()), fn + int((~m & y).sum())
    rec = ckpt.extra["history"][-1]
    assert rec["val_precision"] == pytest.approx(tp / (tp + fp), abs=1e-6)
    assert rec["val_recall"] == pytest.approx(tp / (tp + fn), abs=1e-6)


def test_export_best_is_the_earliest_epoch_of_the_highest_figure(tmp_path):
    from toylearned.train import TrainConfig, train

    from snowbench.nn.checkpoint import load_checkpoint

    res = train(_toy(3, 0), TrainConfig(epochs=4, lr=0.2), out=tmp_path / "ckpt.pt", val_dataset=_toy(2, 7),
                export=tmp_path / "best.pt")
    f1 = [h["val_f1"] for h in res.history]
    want = int(np.argmax(f1)) + 1  # argmax: the first of equal maxima
    assert load_checkpoint(tmp_path / "best.pt").epoch == want


@pytest.mark.slow
def test_resume_is_bit_identical_and_checks_settings(tmp_path):
    from toylearned.train import TrainConfig, train

    from snowbench.nn.checkpoint import CheckpointError, load_checkpoint
    from snowbench.nn.trainer import ResumeSettingsError

    cfg = TrainConfig(epochs=3)
    train(_toy(3, 0), cfg, out=tmp_path / "straight.pt")
    train(_toy(3, 0), cfg, out=tmp_path / "part.pt", stop_after_epochs=1)
    with pytest.raises(ResumeSettingsError, match="epochs=3, now 5"):
        train(_toy(3, 0), TrainConfig(epochs=5), out=tmp_path / "other.pt", resume=tmp_path / "part.pt")
    with pytest.raises(CheckpointError, match="part.pt"):
        train(_toy(3, 0), TrainConfig(epochs=3, hidden=5), out=tmp_path / "other.pt", resume=tmp_path / "part.pt")
    train(_toy(3, 0), cfg, out=tmp_path / "part.pt", resume=True)
    a, b = load_checkpoint(tmp_path / "straight.pt"), load_checkpoint(tmp_path / "part.pt")
    assert a.epoch == b.epoch == 3
    assert a.state_dict.keys() == b.state_dict.keys()
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)


def test_best_epoch_rules():
    from snowbench.nn.trainer import BestEpoch

    b = BestEpoch("f", [{"f": 0.2}, {"f": float("nan")}, {}])
    assert b.value == 0.2
    assert not b.offer(float("nan")) and not b.offer(0.2) and b.offer(0.3) and b.value == 0.3
    late = BestEpoch("f", ties="latest")
    assert late.offer(0.5) and late.offer(0.5) and not late.offer(0.4)
