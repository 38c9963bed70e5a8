"""Learned filters' inference path (issue 13): one forward per scan in a run, the optimised path
against the reference path, the subset projection, the inference copies of the networks and
the thread policy. No timings here (speed figures: benchmarks/bench_learned.py)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from numerics import assert_masks_agree_off_threshold  # noqa: E402
from snowbench.datasets.toy import make_toy_scan  # noqa: E402

from snowbench.projection import project_scan, project_subset  # noqa: E402
from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark  # noqa: E402

# Optimised and reference paths reorder float operations (BatchNorm folded, other layouts):
# scores agree to rounding, measured <= 1.5e-6; decisions are compared exactly except within this
# bound of the threshold, where the kernels of another CPU may decide either way.
SCORE_ATOL = 1e-5


def _network_classes():
    from snowbench.filters.lisnownet.model import LiSnowNetModel

    from liornet.networks import UNet, UNetPP

    return (UNet, UNetPP, LiSnowNetModel)


@pytest.fixture
def count_forwards():
    """Every forward call of a learned network (trained module or inference copy): batch sizes."""
    classes = _network_classes()
    calls = []

    def hook(module, args, output):
        if isinstance(module, classes):
            calls.append(int(args[0].shape[0]))

    handle = torch.nn.modules.module.register_module_forward_hook(hook)
    yield calls
    handle.remove()


@pytest.fixture(scope="module")
def wads_scan(wads_root):
    import snowbench

    return snowbench.create_dataset("wads", root=str(wads_root)).load(0)


def _run(tmp_path, name, dataset, max_scans, **params):
    run_dir = run_benchmark([FilterSpec.of(name, threads=1, **params)], [dataset], runs_dir=tmp_path,
                            max_scans=max_scans, warmup=1, keep_arrays=0)
    return run_dir, json.loads((run_dir / "manifest.json").read_text())


@pytest.mark.parametrize("name", ["liornet", "lisnownet"])
@pytest.mark.slow
def test_run_does_one_forward_per_scan(tmp_path, count_forwards, name):
    run_dir, manifest = _run(tmp_path, name, DatasetSpec.of("toy", n_scans=3), 3)
    assert manifest["status"] == "complete" and manifest["n_errors"] == 0
    assert list(manifest["timing"]["timed_call"].values()) == ["predict_with_score"]
    # 3 timed scans + 1 warm-up call, each exactly one forward (mask and score from it)
    assert len(count_forwards) == 3 + 1
    assert (run_dir / "scores").is_dir()  # the score came out of the same call


@pytest.mark.data
@pytest.mark.parametrize("name", ["liornet", "lisnownet"])
@pytest.mark.slow
def test_run_on_wads_mini_does_one_forward_per_scan(tmp_path, wads_root, count_forwards, name):
    _, manifest = _run(tmp_path, name, DatasetSpec.of("wads", root=str(wads_root)), 2)
    assert manifest["status"] == "complete" and manifest["n_errors"] == 0
    assert len(count_forwards) == 2 + 1
    if name == "liornet":  # both passes (first and second-pass image) went through that one call
        assert count_forwards == [2, 2, 2]


def _liornet(**kw):
    from liornet.filter import SHIPPED_WEIGHTS, LIORNetFilter

    if not SHIPPED_WEIGHTS.is_file():
        pytest.skip(f"shipped weights not found: {SHIPPED_WEIGHTS}")
    return LIORNetFilter(threads=1, **kw)


def _lisnownet(**kw):
    from snowbench.filters.lisnownet import DEFAULT_WEIGHTS, LiSnowNet

    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip(f"shipped weights not found: {DEFAULT_WEIGHTS}")
    return LiSnowNet(threads=1, **kw)


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("weights", [None, "student"])  # the default weights, the distilled student
def test_liornet_masks_equal_the_reference_path_on_wads(wads_scan, count_forwards, weights):
    from liornet.filter import predict_points

    fast = _liornet(weights=weights)
    mask, score = fast.predict_with_score(wads_scan)
    assert count_forwards == [2]
    # Reference computed here from the trained network as loaded, one projection and forward per pass.
    prob = predict_points(fast.net_, wads_scan)
    assert len(count_forwards) == 3  # the reference path ran its two forwards
    keep = fast._pp_keep(wads_scan)
    ref_score = np.where(keep, prob, 0.0).astype(np.float32)
    np.testing.assert_allclose(score, ref_score, atol=SCORE_ATOL)
    assert_masks_agree_off_threshold(mask, ref_score > 0.5, ref_score, 0.5, SCORE_ATOL)
    ref = _liornet(backend="torch-reference", weights=weights)
    assert_masks_agree_off_threshold(ref.predict_snow(wads_scan), mask, ref_score, 0.5, SCORE_ATOL)


@pytest.mark.data
@pytest.mark.slow
def test_liornet_bf16_backend_stays_within_the_accuracy_bound(wads_scan):
    # The bf16 path itself (the filter refuses it on CPUs without bf16 instructions, where torch
    # emulates it slowly; the numbers are the same either way, so the bound is checked anywhere).
    from liornet import inference
    from snowbench.threads import torch_threads

    fast = _liornet()
    mask = fast.predict_snow(wads_scan)
    with torch_threads(1):
        prob = inference.predict_points(fast.infer_net_, wads_scan, backend="torch-bf16")
    bf16 = (prob > fast.threshold) & fast._pp_keep(wads_scan)
    assert np.count_nonzero(bf16 != mask) <= 0.0005 * len(mask)  # <= 0.05 % of points


@pytest.mark.parametrize("native", [False, True])
def test_liornet_bf16_is_refused_where_the_cpu_would_emulate_it(monkeypatch, native):
    import liornet.filter as lf
    from snowbench.base import FilterParamError

    monkeypatch.setattr(lf, "native_bf16", lambda: native)
    f = lf.LIORNetFilter(backend="torch-bf16")
    if native:
        f.validate_params()
    else:
        with pytest.raises(FilterParamError, match="bfloat16 instructions"):
            f.validate_params()
    lf.LIORNetFilter(backend="torch-bf16", device="cuda").validate_params()  # a GPU's bf16 is its own


@pytest.mark.data
@pytest.mark.slow
def test_lisnownet_masks_equal_the_reference_path_on_wads(wads_scan):
    from snowbench.filters.lisnownet import FEATURE_CHANNELS, snow_rule
    from snowbench.filters.lisnownet.model import residual_image

    from snowbench.nn.rangeimage import scan_to_range_image

    fast = _lisnownet()
    mask, score = fast.predict_with_score(wads_scan)
    # Reference from the trained model as loaded (no inference copy).
    img, proj = scan_to_range_image(wads_scan, FEATURE_CHANNELS)
    res = residual_image(fast.model_, img)
    ref_score = proj.back_project(res[0] * res[1] ** 3)
    np.testing.assert_allclose(score, ref_score, atol=SCORE_ATOL)
    tau = fast.resolved_tau(wads_scan.profile)
    ref_mask = snow_rule(ref_score, wads_scan.xyz[:, 2], wads_scan.intensity_as("unit"), wads_scan.range,
                         tau=tau, z_min_m=fast.z_min_m,
                         intensity_max_unit=fast.intensity_max_unit, near_range_m=fast.near_range_m)
    assert_masks_agree_off_threshold(mask, ref_mask, ref_score, tau, SCORE_ATOL)
    ref_path = _lisnownet(backend="torch-reference").predict_snow(wads_scan)
    assert_masks_agree_off_threshold(ref_path, mask, ref_score, tau, SCORE_ATOL)


@pytest.mark.slow
def test_toy_masks_equal_the_reference_path():
    s = make_toy_scan(seed=4)
    for make in (_liornet, _lisnownet):
        ref_mask, ref_score = make(backend="torch-reference").predict_with_score(s)
        f = make()
        thr = f.threshold if make is _liornet else f.resolved_tau(s.profile)
        assert_masks_agree_off_threshold(f.predict_snow(s), ref_mask, ref_score, thr, SCORE_ATOL)


def _assert_same_projection(a, b):
    assert (a.height, a.width) == (b.height, b.width)
    assert np.array_equal(a.row, b.row) and np.array_equal(a.col, b.col)
    assert np.array_equal(a.pixel_index, b.pixel_index)


@pytest.mark.parametrize("seed", [0, 1])
def test_project_subset_equals_projecting_the_subset_scan(seed):
    s = make_toy_scan(seed=seed)
    full = project_scan(s)
    g = np.random.default_rng(seed)
    for idx in (np.sort(g.choice(len(s), len(s) // 3, replace=False)), g.permutation(len(s))[: len(s) // 2],
                np.flatnonzero(full.collided())):
        _assert_same_projection(project_subset(full, s.xyz, idx), project_scan(s.subset(idx)))
    with pytest.raises(ValueError, match="xyz must have shape"):
        project_subset(full, s.xyz[:-1], [0])


def test_liornet_pass_images_match_per_pass_projection():
    from liornet.data import second_pass_points
    from liornet.inference import build_pass_images

    s = make_toy_scan(seed=5)
    images, passes = build_pass_images(s, max_passes=3)
    proj0, members0, decided0 = passes[0]
    later = second_pass_points(project_scan(s), s.range)
    assert np.array_equal(decided0, ~later)
    if len(passes) > 1:
        sub = s.subset(np.flatnonzero(later))
        _assert_same_projection(passes[1][0], project_scan(sub))
        assert np.array_equal(passes[1][1], np.flatnonzero(later))
    assert passes[-1][2].all()  # the last pass decides all its points
    decided = np.concatenate([m[d] for _, m, d in passes])
    assert np.array_equal(np.sort(decided), np.arange(len(s)))  # every point decided exactly once
    assert images.shape == (len(passes), 4, *proj0.shape)


@pytest.mark.parametrize("backbone,deep", [("unet", False), ("unet", True), ("unetpp", False), ("unetpp", True)])
@pytest.mark.slow
def test_liornet_inference_network_computes_the_main_head(backbone, deep):
    from liornet.inference import inference_network
    from liornet.networks import build_network

    torch.manual_seed(0)
    net = build_network(backbone, 4, 4, deep)
    for m in net.modules():  # non-trivial BatchNorm statistics, so folding is exercised
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    net.eval()
    x = torch.rand(2, 4, 24, 80)
    inf = inference_network(net)
    with torch.inference_mode():
        ref = net(x)[-1]
        out = inf(x.contiguous(memory_format=torch.channels_last), main_only=True)
        assert len(out) == 1 and len(net(x, main_only=True)) == 1
        torch.testing.assert_close(out[0], ref, atol=1e-5, rtol=1e-5)
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())  # original untouched
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in inf.modules())


@pytest.mark.slow
def test_lisnownet_inference_model_and_single_copy_padding():
    from snowbench.filters.lisnownet.model import (
        LiSnowNetModel,
        inference_model,
        pad_circular_reflect,
        pad_circular_reflect_once,
    )

    x = torch.randn(2, 3, 8, 32)
    for p in (1, 2):
        assert torch.equal(pad_circular_reflect_once(x, p), pad_circular_reflect(x, p, p))
        xcl = x.contiguous(memory_format=torch.channels_last)
        assert torch.equal(pad_circular_reflect_once(xcl, p), pad_circular_reflect(x, p, p))
    torch.manual_seed(1)
    model = LiSnowNetModel(c0=4)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    model.eval()
    img = torch.rand(1, 2, 32, 64)
    img[:, :, 3:5, 10:20] = -1.0
    inf = inference_model(model)
    with torch.inference_mode():
        v0, y0 = model(img)
        v1, y1 = inf(img)
    assert torch.equal(v0, v1)
    torch.testing.assert_close(y1, y0, atol=1e-5, rtol=1e-5)
    assert not any(isinstance(m, (torch.nn.BatchNorm2d, torch.nn.Dropout2d)) for m in inf.modules())


# ---- thread policy --------------------------------------------------------------------------
def test_thread_policy_divides_usable_cores_by_workers(monkeypatch):
    from snowbench import threads

    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4, 5}, raising=False)
    monkeypatch.delenv(threads.WORKERS_ENV, raising=False)
    assert threads.usable_cores() == 6 and threads.concurrent_workers() == 1 and threads.default_threads() == 6
    monkeypatch.setenv(threads.WORKERS_ENV, "4")
    assert threads.default_threads() == 1  # 6 // 4
    monkeypatch.setenv(threads.WORKERS_ENV, "8")
    assert threads.default_threads() == 1  # never 0
    assert threads.resolve_threads(3) == 3  # an explicit parameter wins
    info = threads.policy_info()
    assert info["workers"] == 8 and info["workers_source"] == threads.WORKERS_ENV and info["usable_cores"] == 6
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv(threads.WORKERS_ENV, bad)
        with pytest.raises(ValueError, match=threads.WORKERS_ENV):
            threads.concurrent_workers()


@pytest.mark.parametrize("make", [_liornet, _lisnownet])
@pytest.mark.slow
def test_filters_run_with_policy_threads_and_restore_torch(monkeypatch, make):
    from snowbench import threads

    seen = []
    classes = _network_classes()
    handle = torch.nn.modules.module.register_module_forward_hook(
        lambda m, a, o: seen.append(torch.get_num_threads()) if isinstance(m, classes) else None)
    old = torch.get_num_threads()
    try:
        monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
        monkeypatch.setenv(threads.WORKERS_ENV, "2")
        f = make()
        f.set_params(threads=None)
        f.predict_snow(make_toy_scan(seed=0))
        f.set_params(threads=3)
        f.predict_snow(make_toy_scan(seed=0))
    finally:
        handle.remove()
    assert seen == [2, 3]  # 4 cores // 2 workers, then the explicit parameter
    assert torch.get_num_threads() == old


@pytest.mark.slow
def test_manifest_records_the_thread_policy(tmp_path, monkeypatch):
    from snowbench.threads import WORKERS_ENV

    monkeypatch.setenv(WORKERS_ENV, "2")  # the serial executor sets 1 for the code it runs
    seen = []
    handle = torch.nn.modules.module.register_module_forward_hook(lambda m, a, o: seen.append(torch.get_num_threads()))
    try:
        run_dir = run_benchmark([FilterSpec.of("lisnownet")], [DatasetSpec.of("toy", n_scans=1)], runs_dir=tmp_path,
                                max_scans=1, warmup=0, keep_arrays=0)
    finally:
        handle.remove()
    manifest = json.loads((run_dir / "manifest.json").read_text())
    pol = manifest["threads"]["policy"]
    cores = len(os.sched_getaffinity(0))
    assert pol["workers"] == 1 and pol["workers_source"].startswith("executor jobs")
    assert pol["learned_filter_default_threads"] == cores and pol["usable_cores"] == cores
    assert seen and set(seen) == {cores}  # what the filter actually used


def test_bad_backend_is_a_parameter_error():
    from snowbench.base import FilterParamError

    for make in (_liornet, _lisnownet):
        with pytest.raises(FilterParamError, match="backend"):
            make(backend="onnx").validate_params()


def test_policy_info_describes_process_executor_workers(monkeypatch):
    from snowbench import threads
    from snowbench.provenance import thread_info

    monkeypatch.delenv(threads.WORKERS_ENV, raising=False)
    monkeypatch.setattr(threads.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    info = thread_info(executor_jobs=2)["policy"]
    assert info["workers"] == 2 and info["learned_filter_default_threads"] == 2
    assert info["workers_source"].startswith("executor jobs")
    assert threads.policy_info(1)["workers"] == 1 and threads.policy_info(1)["learned_filter_default_threads"] == 4
    monkeypatch.setenv(threads.WORKERS_ENV, "3")
    assert threads.policy_info()["workers"] == 3 and threads.policy_info()["workers_source"] == threads.WORKERS_ENV
