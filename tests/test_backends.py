"""ONNX Runtime and OpenVINO backends of the learned filters (snowbench.nn.backends): export
cache, a missing runtime, and masks against the torch path on the 12 wads-mini frames. No
timings here (speed: benchmarks/bench_learned.py, docs/learned-speed.md)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from numerics import assert_masks_agree_off_threshold  # noqa: E402

from snowbench.errors import MissingDependencyError  # noqa: E402
from snowbench.nn import backends  # noqa: E402

# The runtimes' float32 kernels order the arithmetic differently from torch's: scores agree to
# rounding (measured <= 1.1e-6 on wads-mini), decisions exactly except within this of the threshold.
SCORE_ATOL = 1e-5



def _installed(backend: str) -> bool:
    from importlib.util import find_spec

    return all(find_spec(m) is not None for m in (backends.EXPORTED_BACKENDS[backend][0], "onnx", "onnxscript"))


RUNTIMES = [pytest.param(b, marks=pytest.mark.skipif(not _installed(b), reason=f"{b} not installed (pip install 'snowbench[{e}]')"))
            for b, (_, e) in backends.EXPORTED_BACKENDS.items()]
CASES = [pytest.param("liornet", "onnxruntime", marks=RUNTIMES[0].marks, id="liornet-onnxruntime"),
         pytest.param("liornet", "openvino", marks=RUNTIMES[1].marks, id="liornet-openvino"),
         pytest.param("lisnownet", "onnxruntime", marks=RUNTIMES[0].marks, id="lisnownet-onnxruntime")]


class _Tiny(torch.nn.Module):
    """Circular padding in width and reflection in height (as LiSnowNet's convolutions; OpenVINO
    reads no ONNX ``wrap`` padding, so for it zero padding as LIORNet's), a 2x pool."""

    def __init__(self, circular: bool):
        super().__init__()
        self.circular = circular
        self.conv = torch.nn.Conv2d(2, 3, 3, padding=0 if circular else 1)
        torch.nn.init.normal_(self.conv.weight, generator=torch.Generator().manual_seed(1))

    def forward(self, x):
        if self.circular:
            x = torch.nn.functional.pad(x, (1, 1, 0, 0), mode="circular")
            x = torch.nn.functional.pad(x, (0, 0, 1, 1), mode="reflect")
        return torch.nn.functional.avg_pool2d(torch.relu(self.conv(x)), 2)


@pytest.mark.parametrize("backend", RUNTIMES)
@pytest.mark.slow
def test_export_is_cached_by_weights_digest_and_has_dynamic_shapes(backend, tmp_path, monkeypatch):
    monkeypatch.setenv("SNOWBENCH_CACHE", str(tmp_path))
    mod = _Tiny(circular=backend == "onnxruntime").eval()
    ex = torch.rand(2, 2, 8, 16)
    path = backends.export_onnx(mod, ex, "tiny", "ab" * 32)
    assert path.parent == tmp_path / "exports-v1" and "abababab" in path.name
    stamp = path.stat().st_mtime_ns
    assert backends.export_onnx(mod, ex, "tiny", "ab" * 32) == path and path.stat().st_mtime_ns == stamp  # reused
    assert backends.export_onnx(mod, ex, "tiny", "cd" * 32) != path  # other weights: another file
    net = backends.ExportedNet(backend, path)
    for shape in [(1, 2, 8, 16), (3, 2, 4, 32)]:  # batch, height and width other than the example's
        x = torch.rand(shape, generator=torch.Generator().manual_seed(sum(shape)))
        with torch.no_grad():
            want = mod(x).numpy()
        got = net(x.numpy(), threads=1)
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, atol=1e-5)
    if backend != "onnxruntime":  # OpenVINO's compiled network was cached on disk
        assert any(backends.ov_cache_dir().iterdir())
    copy = pickle.loads(pickle.dumps(net))  # sessions are not pickled; the copy compiles its own
    assert copy._sessions == {} and copy.onnx_path == path
    np.testing.assert_allclose(copy(x.numpy(), threads=1), want, atol=1e-5)


@pytest.mark.parametrize("name,backend,missing", [("liornet", "onnxruntime", "onnxruntime"), ("liornet", "openvino", "openvino"),
                                                  ("lisnownet", "onnxruntime", "onnxruntime"),
                                                  ("liornet", "openvino-int8", "openvino"),
                                                  ("liornet", "openvino-int8", "onnxruntime")])  # int8: its quantiser
def test_missing_runtime_is_a_one_line_error_naming_the_extra(monkeypatch, name, backend, missing):
    import importlib

    real = importlib.import_module

    def fake(mod, *a, **k):
        if mod == missing:
            raise ImportError(f"No module named {mod!r}")
        return real(mod, *a, **k)

    monkeypatch.setattr(backends.importlib, "import_module", fake)
    f = _make(name, backend=backend)
    with pytest.raises(MissingDependencyError, match=rf"snowbench\[{backends.EXPORTED_BACKENDS[backend][1]}\]") as e:
        f.validate_params()
    assert "\n" not in str(e.value) and backend in str(e.value) and repr(missing) in str(e.value)


def test_exported_backends_refuse_a_gpu():
    from snowbench.base import FilterParamError

    with pytest.raises(FilterParamError, match="CPU only"):
        _make("liornet", backend="onnxruntime", device="cuda").validate_params()
    with pytest.raises(FilterParamError, match="CPU only"):
        _make("lisnownet", backend="onnxruntime", device="cuda").validate_params()
    with pytest.raises(FilterParamError, match="CPU only"):
        _make("liornet", backend="openvino-int8", device="cuda").validate_params()


def _make(name, **kw):
    if name == "liornet":
        from liornet.filter import LIORNetFilter

        return LIORNetFilter(threads=1, **kw)
    from snowbench.filters.lisnownet import LiSnowNet

    return LiSnowNet(threads=1, **kw)


@pytest.fixture(scope="module")
def wads_scans(wads_root):
    import snowbench

    ds = snowbench.create_dataset("wads", root=str(wads_root))
    return [ds.load(i) for i in range(len(ds))]


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("name,backend", CASES)
def test_masks_match_the_torch_path_on_wads_mini(wads_scans, name, backend):
    ref, fast = _make(name), _make(name, backend=backend)
    fast.prepare()
    assert isinstance(fast.infer_model_ if name == "lisnownet" else fast.infer_net_, backends.ExportedNet)
    assert len(wads_scans) == 12
    for scan in wads_scans:
        ref_mask, ref_score = ref.predict_with_score(scan)
        mask, score = fast.predict_with_score(scan)
        np.testing.assert_allclose(score, ref_score, atol=SCORE_ATOL, rtol=0)
        thr = ref.threshold if name == "liornet" else ref.resolved_tau(scan.profile)
        assert_masks_agree_off_threshold(mask, ref_mask, ref_score, thr, SCORE_ATOL)
    # another sensor's image size (32 rings, 1024 columns) through the same exported file
    exported = fast.infer_model_ if name == "lisnownet" else fast.infer_net_
    x = np.random.default_rng(0).uniform(-1, 1, (2, 2 if name == "lisnownet" else 4, 32, 1024)).astype(np.float32)
    if name == "lisnownet":
        from snowbench.filters.lisnownet.model import residual_image

        want = np.stack([residual_image(ref.infer_model_, xi) for xi in x])
    else:
        from liornet.inference import forward_probabilities

        want = forward_probabilities(ref.infer_net_, x)
    np.testing.assert_allclose(exported(x, threads=1), want, atol=1e-4, rtol=0)  # random inputs: larger values


@pytest.mark.skipif(not (_installed("openvino-int8") and _installed("onnxruntime")), reason="needs snowbench[onnx,openvino]")
@pytest.mark.slow
def test_int8_quantisation_is_cached_by_tag_and_close_to_float(tmp_path, monkeypatch):
    monkeypatch.setenv("SNOWBENCH_CACHE", str(tmp_path))
    mod = _Tiny(circular=False).eval()
    src = backends.export_onnx(mod, torch.rand(2, 2, 8, 16), "tiny", "ab" * 32)
    g = np.random.default_rng(0)
    batches = [g.uniform(-1, 1, (2, 2, 8, 16)).astype(np.float32) for _ in range(4)]
    calls = []

    def calibration():
        calls.append(1)
        return iter(batches)

    q = backends.quantize_onnx(src, calibration, "t1")
    assert q.parent == src.parent and q.name.startswith(src.stem) and "-int8-q1-t1-" in q.name and len(calls) == 1
    assert backends.quantize_onnx(src, calibration, "t1") == q and len(calls) == 1  # cached: not calibrated again
    assert backends.quantize_onnx(src, calibration, "t2") != q and len(calls) == 2  # other calibration: another file
    import onnx

    ops = {n.op_type for n in onnx.load(str(q)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops  # QDQ around the convolution
    x = batches[0]
    with torch.no_grad():
        want = mod(torch.from_numpy(x)).numpy()
    got = backends.ExportedNet("openvino-int8", q)(x, threads=1)
    # 8-bit activations and weights: errors of a few quantisation steps of the ranges, not float rounding
    err, scale = np.abs(got - want), np.abs(want).max()
    assert 1e-4 * scale < err.max() < 0.1 * scale and err.mean() < 0.02 * scale, (err.max(), err.mean(), scale)


def _pooled_f1(masks, scans) -> float:
    tp = fp = fn = 0
    for m, s in zip(masks, scans, strict=True):
        scored, snow = s.label >= 0, s.label == 1
        tp += int((m & snow & scored).sum())
        fp += int((m & ~snow & scored).sum())
        fn += int((~m & snow & scored).sum())
    return 2 * tp / (2 * tp + fp + fn)


# backend="openvino-int8" against the float32 default: pooled F1 on the wads-mini validation frames
# within 0.003 (the condition for an int8 backend); on all 12 frames, decisions differ only at
# points whose float32 score lies within INT8_NEAR of the threshold, at most INT8_MAX_FLIPS of a frame's
# points (measured: 27 to 53 per frame of 121,699 to 125,191, all within 0.201 of the threshold).
INT8_NEAR = 0.25
INT8_MAX_FLIPS = 1e-3


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.skipif(not (_installed("openvino-int8") and _installed("onnxruntime")), reason="needs snowbench[onnx,openvino]")
def test_int8_keeps_pooled_f1_on_wads_mini_val(wads_scans):
    from snowbench.seen import WADS_MINI_VAL

    assert len(wads_scans) == 12
    ref, q = _make("liornet"), _make("liornet", backend="openvino-int8")
    q.prepare()
    assert "-int8-q1-synthetic-default8-" in q.infer_net_.onnx_path.name
    ref_out = [ref.predict_with_score(s) for s in wads_scans]
    q_out = [q.predict_with_score(s) for s in wads_scans]
    for (rm, rs), (m, _) in zip(ref_out, q_out, strict=True):
        assert (m != rm).mean() <= INT8_MAX_FLIPS
        assert_masks_agree_off_threshold(m, rm, rs, ref.threshold, INT8_NEAR)
    val = [i for i, s in enumerate(wads_scans) if s.source_id.split("/", 1)[1] in WADS_MINI_VAL]
    assert len(val) == 4
    scans = [wads_scans[i] for i in val]
    f_ref = _pooled_f1([ref_out[i][0] for i in val], scans)
    f_q = _pooled_f1([q_out[i][0] for i in val], scans)
    assert abs(f_q - f_ref) <= 0.003, (f_q, f_ref)


def test_int8_calibration_tag_changes_with_the_images_it_names(monkeypatch):
    from snowbench.datasets import synthetic

    from liornet.inference import INT8_CALIBRATION_SCANS, calibration_tag

    kw = dict(width=None, reflectivity="auto", collision="second_pass", collision_tol_log=0.05, max_passes=2)
    tag = calibration_tag(**kw)
    assert tag == calibration_tag(**kw) and tag.startswith(f"synthetic-default{INT8_CALIBRATION_SCANS}-")
    assert calibration_tag(**{**kw, "width": 1024}) != tag
    assert calibration_tag(**{**kw, "max_passes": 1}) != tag
    assert calibration_tag(4, **kw) != tag
    monkeypatch.setattr(synthetic, "DEFAULT_SET", {**synthetic.DEFAULT_SET, "seed": synthetic.DEFAULT_SET["seed"] + 1})
    assert calibration_tag(**kw) != tag  # other synthetic scans: another int8 file
