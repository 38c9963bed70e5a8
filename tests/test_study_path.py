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
