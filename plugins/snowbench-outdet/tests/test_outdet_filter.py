"""The outdet filter: official counts, checkpoint errors, conformance, provenance."""

import numpy as np
import pytest

import snowbench
from snowbench.seen import in_sample

torch = pytest.importorskip("torch")

#: Pooled counts of the official eval_wads.py on wads-mini (models README of the published weights).
OFFICIAL = {"outdet.pt": (114_195, 3_943, 2_486, 1_365_817), "penalized_outdet.pt": (109_580, 4_355, 7_101, 1_365_405)}


@pytest.mark.slow
@pytest.mark.data
@pytest.mark.torch
def test_pooled_counts_are_the_official_evaluations(outdet_wads_root):
    ds = snowbench.create_dataset("wads", root=outdet_wads_root)
    scans = [ds.load(i) for i in range(len(ds))]
    for name, want in OFFICIAL.items():
        f = snowbench.create_filter("outdet", weights=name)
        tp = fp = fn = tn = 0
        for s in scans:
            m, lab = f.predict_snow(s), s.label == snowbench.SNOW
            tp += int((m & lab).sum())
            fp += int((m & ~lab).sum())
            fn += int((~m & lab).sum())
            tn += int((~m & ~lab).sum())
        assert (tp, fp, fn, tn) == want, name


@pytest.mark.torch
def test_fast_forward_equals_the_reference_modules(monkeypatch):
    """The filter's forward (fast.logits and fast.margins, 1 and 2 threads) against the torch modules (eval mode) on a toy scan."""
    from snowbench_outdet import fast
    from snowbench_outdet.filter import features

    f = snowbench.create_filter("outdet")
    f.prepare()
    s = snowbench.create_dataset("toy").load(0)
    x, d, i = features(s.xyz, s.intensity_as("raw255"))
    with torch.no_grad():
        ref = f.net_(torch.from_numpy(x), torch.from_numpy(d), torch.from_numpy(i)).numpy()
    got = fast.logits(f.eval_weights_, x, d, i)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
    monkeypatch.setattr(fast, "CHUNK", 97)  # many chunks, a short last one, shared by 2 threads
    assert len(x) > 3 * 97
    for threads in (1, 2):
        np.testing.assert_allclose(fast.logits(f.eval_weights_, x, d, i, threads=threads), ref, rtol=1e-5, atol=1e-4)
        # the one-channel decision head: logit 1 - logit 0 of the reference modules
        np.testing.assert_allclose(fast.margins(f.eval_weights_, x, d, i, threads=threads), ref[:, 1] - ref[:, 0], rtol=1e-5, atol=1e-4)
    assert np.array_equal(f.predict_snow(s), ref[:, 1] > ref[:, 0])


@pytest.mark.torch
def test_every_wads_scan_of_the_official_sequences_is_marked_trained_with_labels():
    f = snowbench.create_filter("outdet")
    f.prepare()
    o = in_sample(f.seen_data(), "wads", ["36/042223", "14/000001", "16/000002", "12/000003"])
    assert o.marker == "†" and o.n_overlap == 3
    assert o.kinds == ("trained with labels", "selected with labels")
    assert "sporsho/3D_OutDet 49c1a1a" in o.detail
    assert in_sample(f.seen_data(), "wads", ["12/000003", "76/000001"]).marker == ""  # official test sequences
    assert in_sample(f.seen_data(), "cadc", ["36/042223"]).marker == ""


def test_wrong_or_corrupt_weights_are_one_line_checkpoint_errors(tmp_path):
    pytest.importorskip("torch")
    from snowbench.nn import CheckpointError

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    other = tmp_path / "other.pt"
    torch.save({"w": torch.zeros(3)}, other)
    for path, what in ((bad, "cannot be read"), (other, "do not fit"), (tmp_path / "missing.pt", "not found")):
        with pytest.raises(CheckpointError) as e:
            snowbench.create_filter("outdet", weights=str(path)).prepare()
        assert what in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)


def test_a_tampered_shipped_file_fails_its_sha256(tmp_path, monkeypatch):
    import snowbench_outdet.filter as mod

    from snowbench.nn import CheckpointError

    (tmp_path / "outdet.pt").write_bytes((mod.WEIGHTS_DIR / "outdet.pt").read_bytes()[:-8] + b"\0" * 8)
    monkeypatch.setattr(mod, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(CheckpointError, match="sha256"):
        snowbench.create_filter("outdet").prepare()


@pytest.mark.torch
def test_conformance_kit_passes():
    from snowbench.testing import check_filter

    check_filter(snowbench.create_filter("outdet"))


def test_describe_lists_every_parameter():
    from snowbench.describe import describe

    text = describe("outdet")
    for p in ("weights", "threads"):
        assert p in text


@pytest.mark.torch
def test_forward_thread_pool_and_scratch_survive_a_fork_and_other_sizes():
    """fast.py keeps its thread pool and per-thread scratch arrays between calls: a forked child
    (whose copy of the pool has no threads) and a smaller cloud after a larger one still give
    the reference result."""
    import multiprocessing

    from snowbench_outdet import fast
    from snowbench_outdet.filter import features

    f = snowbench.create_filter("outdet")
    f.prepare()
    s = snowbench.create_dataset("toy").load(0)
    x, d, i = features(s.xyz, s.intensity_as("raw255"))
    ref = fast.margins(f.eval_weights_, x, d, i, threads=2)  # the parent's pool and scratch exist now
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=lambda: queue.put(fast.margins(f.eval_weights_, x, d, i, threads=2)))
    child.start()
    got = queue.get(timeout=120)
    child.join(60)
    assert child.exitcode == 0 and np.array_equal(got, ref)
    x2, d2, i2 = features(s.xyz[:500], s.intensity_as("raw255")[:500])  # a smaller cloud: views of the kept arrays
    with torch.no_grad():
        want = f.net_(torch.from_numpy(x2), torch.from_numpy(d2), torch.from_numpy(i2)).numpy()
    np.testing.assert_allclose(fast.margins(f.eval_weights_, x2, d2, i2, threads=2), want[:, 1] - want[:, 0], rtol=1e-5, atol=1e-4)
