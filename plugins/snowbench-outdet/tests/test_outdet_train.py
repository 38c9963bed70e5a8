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


@pytest.mark.slow
@pytest.mark.data
@pytest.mark.torch
def test_wads_mini_short_training_resumes_and_marks_what_it_saw(tmp_path, outdet_wads_root):
    """One train-split frame (36/042223), one val-split frame (36/042231), 2 epochs straight and
    1 + 1 resumed: the same weights bit for bit; rows are marked for exactly those two frames."""
    from snowbench_outdet.train import TrainConfig, train

    from snowbench.nn import load_checkpoint
    from snowbench.seen import WADS_MINI_TRAIN, WADS_MINI_VAL

    root = outdet_wads_root
    ds = snowbench.create_dataset("wads", root=root, frames=["042223"])
    val = snowbench.create_dataset("wads", root=root, frames=["042231"])
    assert ds.scan_ids()[0] in WADS_MINI_TRAIN and val.scan_ids()[0] in WADS_MINI_VAL

    def run(name, epochs, resume=False):
        return train(ds, TrainConfig(epochs=epochs, threads=2), out=tmp_path / name, resume=resume, val_scans=val,
                     export=tmp_path / f"best-{name}", quiet=True)

    full = run("a.pt", 2)
    run("b.pt", 1)
    run("b.pt", 2, resume=True)
    a, b = load_checkpoint(tmp_path / "a.pt"), load_checkpoint(tmp_path / "b.pt")
    assert a.epoch == b.epoch == 2
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k
    assert all("val_iou" in h for h in full.history)
    frames = ["36/042223", "36/042224", "36/042231", "36/042232"]
    # --out: trained on 042223 (†), validated on 042231 (reported, unmarked), nothing else
    o = in_sample(a.seen_data(), "wads", frames)
    assert (o.n_overlap, o.marker, o.kinds) == (2, "†", ("trained with labels", "validated with labels"))
    assert in_sample(a.seen_data(), "wads", ["36/042231"]).marker == ""
    # --export through the filter: the validation frame chose the epoch (†); the published
    # checkpoints' sequence-level records (every scan of sequence 36) do not apply to it
    f = snowbench.create_filter("outdet", weights=str(tmp_path / "best-a.pt"))
    f.prepare()
    assert in_sample(f.seen_data(), "wads", ["36/042231"]).kinds == ("selected with labels",)
    assert in_sample(f.seen_data(), "wads", ["36/042223"]).kinds == ("trained with labels",)
    assert in_sample(f.seen_data(), "wads", ["36/042224", "36/042232", "14/000001"]).n_overlap == 0
