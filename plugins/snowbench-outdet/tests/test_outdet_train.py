"""snowbench train outdet, short: labels are read (and recorded), resume is bit-identical."""

import numpy as np
import pytest

import snowbench
from snowbench.seen import in_sample

torch = pytest.importorskip("torch")


def _tiny(tmp_path, name, epochs, resume=False, label_seed=None):
    from snowbench_outdet.train import TrainConfig, train

    ds = snowbench.create_dataset("toy", n_scans=2)
    val = snowbench.create_dataset("toy", n_scans=1, seed=7)
    if label_seed is not None:  # same points, scrambled labels
        g = np.random.default_rng(label_seed)
        scans = [ds.load(i) for i in range(len(ds))]
        scans = [s.with_(label=g.integers(0, 2, len(s)).astype(np.int8)) for s in scans]
        from snowbench.seen import provenance_of

        return train(scans, TrainConfig(epochs=epochs), out=tmp_path / name, val_scans=val,
                     provenance=provenance_of(ds, read="labels"))
    return train(ds, TrainConfig(epochs=epochs), out=tmp_path / name, resume=resume, val_scans=val,
                 export=tmp_path / f"best-{name}")


@pytest.mark.torch
def test_resume_is_bit_identical_and_provenance_says_labels(tmp_path):
    from snowbench.nn import load_checkpoint

    full = _tiny(tmp_path, "a.pt", 2)
    _tiny(tmp_path, "b.pt", 1)
    again = _tiny(tmp_path, "b.pt", 2, resume=True)
    a, b = load_checkpoint(tmp_path / "a.pt"), load_checkpoint(tmp_path / "b.pt")
    assert a.epoch == b.epoch == 2 and len(again.history) == 2
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k
    assert "val_iou" in full.history[-1]
    ids = snowbench.create_dataset("toy", n_scans=2).scan_ids()
    o = in_sample(a.seen_data(), "toy", ids)
    assert o.marker == "†" and "trained with labels" in o.kinds
    f = snowbench.create_filter("outdet", weights=str(tmp_path / "best-a.pt"))
    f.prepare()
    val_ids = snowbench.create_dataset("toy", n_scans=1, seed=7).scan_ids()
    assert "selected with labels" in in_sample(f.seen_data(), "toy", val_ids).kinds


@pytest.mark.torch
def test_training_reads_the_labels(tmp_path):
    """The opposite of the self-supervised trainers' label-independence: other labels, other weights."""
    a = _tiny(tmp_path, "x.pt", 1, label_seed=1).model.state_dict()
    b = _tiny(tmp_path, "y.pt", 1, label_seed=2).model.state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a if a[k].is_floating_point())


def test_class_weights_follow_the_official_formula():
    from snowbench_outdet.train import OFFICIAL_ALL_POINTS, OFFICIAL_SNOW_POINTS, class_weights

    f = OFFICIAL_SNOW_POINTS / OFFICIAL_ALL_POINTS
    assert class_weights() == pytest.approx((1 / (1 - f + 1e-3), 1 / (f + 1e-3)))
