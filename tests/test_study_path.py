"""snowbench.nn.study: studies score through run_benchmark; the counts read back from the run
equal a direct numpy count of the same filter's masks."""

from __future__ import annotations

import json

import numpy as np
import pytest


def _direct_counts(f, ds):
    out = []
    for i in range(len(ds)):
        s = ds.load(i)
        m, y = f.predict_snow(s), s.label == 1
        out.append((int((m & y).sum()), int((m & ~y).sum()), int((~m & y).sum()), int((~m & ~y).sum())))
    return out


def test_scan_range_is_the_slice_of_its_dataset():
    import snowbench
    from snowbench.nn.study import ScanRange

    base = snowbench.create_dataset("toy", n_scans=5, seed=3)
    r = ScanRange(dataset="toy", params=json.dumps({"n_scans": 5, "seed": 3}), start=2, stop=4)
    assert r.scan_ids() == base.scan_ids()[2:4] and len(r) == 2
    for i in range(2):
        a, b = r.load(i), base.load(2 + i)
        assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.label, b.label)
    assert r.sequence_of(1) == base.sequence_of(3)


def test_scan_range_refuses_a_range_outside_the_dataset():
    from snowbench.dataset import DatasetError
    from snowbench.nn.study import ScanRange

    with pytest.raises(DatasetError, match="do not fit dataset 'toy' of 3 scans"):
        ScanRange(dataset="toy", params='{"n_scans": 3}', start=2, stop=5)


@pytest.mark.slow
def test_frame_counts_of_a_run_equal_a_direct_count(tmp_path):
    import snowbench
    from snowbench.nn.study import evaluate, frame_counts, register_scan_range
    from snowbench.runner import DatasetSpec, FilterSpec

    register_scan_range()
    specs = [FilterSpec.of("zero_intensity", max_range_m=30.0), FilterSpec.of("random", snow_probability=0.3)]
    ds_spec = DatasetSpec.of("scan-range", dataset="toy", params='{"n_scans": 4}', start=1, stop=4)
    run = evaluate(specs, ds_spec, run_dir=tmp_path / "run")
    assert (run / "manifest.json").is_file()
    got = frame_counts(run, specs)
    base = snowbench.create_dataset("toy", n_scans=4)
    from snowbench.nn.study import ScanRange

    ds = ScanRange(dataset="toy", params='{"n_scans": 4}', start=1, stop=4)
    assert len(ds) == 3 and ds.scan_ids() == base.scan_ids()[1:]
    for spec, counts in zip(specs, got, strict=True):
        assert [(c.tp, c.fp, c.fn, c.tn) for c in counts] == _direct_counts(spec.build(), ds)


@pytest.mark.slow
def test_frame_counts_pick_one_dataset_of_a_run_of_several(tmp_path):
    """benchmarks/lisnownet_wads.py scores one filter under several dataset specs in one run."""
    import snowbench
    from snowbench.nn.study import frame_counts
    from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

    spec = FilterSpec.of("zero_intensity", max_range_m=30.0)
    dss = [DatasetSpec.of("toy", n_scans=2, seed=1), DatasetSpec.of("toy", n_scans=3, seed=2)]
    run = run_benchmark([spec], dss, run_dir=tmp_path / "run", keep_arrays=0, warmup=0, scores=False)
    for d in dss:
        counts = frame_counts(run, [spec], d)[0]
        direct = _direct_counts(spec.build(), snowbench.create_dataset(d.name, **dict(d.params)))
        assert [(c.tp, c.fp, c.fn, c.tn) for c in counts] == direct


@pytest.mark.slow
@pytest.mark.torch
def test_liornet_study_scores_as_its_own_loop_did(tmp_path):
    """The study's liornet specs, run through run_benchmark, give the counts of the loop the
    study ran before: reference forward > 0.5, then post-processing at pp_range_m, ground
    -mounting height + 0.25 m."""
    pytest.importorskip("torch")
    import torch

    import snowbench
    from liornet.cli import _Study
    from liornet.filter import predict_points
    from liornet.model import LIORNetModule, load_model, make_arch
    from liornet.postprocess import postprocess
    from snowbench.metrics import confusion_counts
    from snowbench.nn.checkpoint import save_checkpoint
    from snowbench.nn.study import evaluate, frame_counts
    from snowbench.runner import DatasetSpec

    # A tiny random U-Net whose head is shifted so that about half the points score > 0.5.
    arch = make_arch("unet", 4, False)
    torch.manual_seed(0)
    module = LIORNetModule(arch)
    ds = snowbench.create_dataset("toy", n_scans=2)
    probs = np.concatenate([predict_points(module.net.eval(), ds.load(i)) for i in range(len(ds))])
    med = float(np.clip(np.median(probs), 1e-6, 1 - 1e-6))
    with torch.no_grad():
        module.net.heads[0].bias -= float(np.log(med / (1 - med)))
    weights = str(tmp_path / "half.pt")
    save_checkpoint(weights, module, arch=arch)
    args = type("A", (), {"threads": None, "pp_range_m": 12.0, "quiet": True})()
    study = _Study.__new__(_Study)
    study.args = args
    specs = [study.spec(weights, False), study.spec(weights, True)]
    run = evaluate(specs, DatasetSpec.of("toy", n_scans=2), run_dir=tmp_path / "run")
    got = frame_counts(run, specs)
    net, _ = load_model(weights)
    for pp, counts in zip((False, True), got, strict=True):
        want = []
        for i in range(len(ds)):
            s = ds.load(i)
            m = predict_points(net, s) > 0.5
            if pp:
                m = postprocess(m, s.range, s.xyz[:, 2], range_limit_m=12.0,
                                ground_z_m=-s.profile.mounting_height_m, ground_margin_m=0.25)
            want.append(confusion_counts(m, s.label))
        assert counts == want
    assert all(0 < c.tp + c.fp < c.tp + c.fp + c.fn + c.tn for c in got[0]), "masks all one value: a vacuous comparison"
    assert got[0] != got[1], "post-processing changed nothing: a vacuous comparison"


def test_the_study_module_imports_no_torch():
    """Studies of classical filters (benchmarks/accuracy_classical.py) run without torch."""
    import subprocess
    import sys

    code = "import sys, snowbench.nn.study; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
