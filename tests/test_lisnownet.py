"""LiSnowNet: wavelets, padding, pre-fill, network, loss, training, filter, checkpoints."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from snowbench.datasets.toy import make_toy_scan
from snowbench.filters.lisnownet import LiSnowNet, default_tau, snow_rule

import snowbench
from snowbench.scan import Scan
from snowbench.sensors import VLP32C, WADS64


def test_import_snowbench_and_filter_module_do_not_import_torch():
    code = ("import sys, snowbench; import snowbench.filters.lisnownet as m; "
            "cls = snowbench.registry.filters.get('lisnownet'); f = cls(); f.get_params(); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_snow_rule_and_per_sensor_defaults():
    assert default_tau(WADS64) == 8e-3 and default_tau(VLP32C) == 1.2e-2
    score = np.array([0.1, 0.1, 0.1, 0.1, 0.0, 0.0])
    z = np.array([0.0, -2.0, 0.0, 0.0, 0.0, -5.0])
    inten = np.array([1 / 255, 1 / 255, 2 / 255, 1 / 255, 0.0, 0.9])
    rng = np.array([10.0, 10.0, 10.0, 10.0, 10.0, 2.0])
    got = snow_rule(score, z, inten, rng, tau=0.05)
    assert got.tolist() == [True, False, False, True, False, True]
    assert snow_rule(score, z, inten, rng, tau=0.2).tolist() == [False, False, False, False, False, True]


def test_filter_card_and_param_validation():
    c = LiSnowNet.card
    assert c.family == "learned" and c.requires_training and not c.permutation_equivariant
    assert c.training_datasets == ("wads",) and set(c.inputs) == {"intensity", "profile"}
    f = snowbench.create_filter("lisnownet", tau=0.01, device="cpu")
    assert type(f)(**f.get_params()).get_params() == f.get_params()
    for bad in ({"tau": "x"}, {"width": 100}, {"device": "tpu"}, {"collided": "first"}, {"intensity_max_unit": 3.0},
                {"near_range_m": -1.0}, {"threads": 0}):
        with pytest.raises(snowbench.FilterParamError, match="lisnownet: "):
            LiSnowNet(**bad).validate_params()


# ---------------------------------------------------------------------------------------------
torch = pytest.importorskip("torch")

from snowbench.filters.lisnownet import model as M  # noqa: E402

from snowbench.nn.checkpoint import CheckpointError, save_checkpoint  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread: the test machine is shared, and oversubscribed threads are far slower."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _np_haar(x):
    """Independent one-level 2-D Haar on numpy: returns LL and the three detail bands."""
    a, b = x[..., 0::2, 0::2], x[..., 0::2, 1::2]
    c, d = x[..., 1::2, 0::2], x[..., 1::2, 1::2]
    return (a + b + c + d) / 2, [(a + b - c - d) / 2, (a - b + c - d) / 2, (a - b - c + d) / 2]


def test_haar_matches_formula_and_reconstructs_perfectly():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 8, 12, generator=g, dtype=torch.float64)
    y = M.haar_dwt(x)
    assert y.shape == (2, 12, 4, 6)
    ll, det = _np_haar(x.numpy())
    assert np.allclose(y[:, :3].numpy(), ll)
    for s in range(3):
        assert np.allclose(y[:, 3 * (s + 1):3 * (s + 2)].numpy(), det[s])
    assert torch.allclose(M.haar_idwt(y), x, atol=1e-12)
    assert torch.allclose((y ** 2).sum(), (x ** 2).sum())  # orthonormal
    assert torch.allclose(M.haar_dwt(M.haar_idwt(y)), y, atol=1e-12)
    with pytest.raises(ValueError, match="must be even"):
        M.haar_dwt(torch.zeros(1, 1, 3, 4))


def test_padding_is_circular_in_azimuth_and_reflect_in_elevation():
    x = torch.arange(2 * 5 * 7, dtype=torch.float32).reshape(1, 2, 5, 7)
    got = M.pad_circular_reflect(x, 2, 1).numpy()
    expect = np.pad(np.pad(x.numpy(), ((0, 0), (0, 0), (0, 0), (2, 2)), mode="wrap"), ((0, 0), (0, 0), (1, 1), (0, 0)), mode="reflect")
    assert np.array_equal(got, expect)


def test_flip_cat_matches_brute_force():
    x = torch.randn(2, 2, 4, 6)
    got = M.flip_cat(x).numpy()
    n, c, h, w = x.shape
    xn = x.numpy()
    first = np.zeros((n, c, h, w // 2), np.float32)
    second = np.zeros_like(first)
    for i in range(h):
        odd = [j for j in range(w) if (i + j) % 2 == 1]
        even = [j for j in range(w) if (i + j) % 2 == 0]
        first[:, :, i] = xn[:, :, i, odd]
        second[:, :, i] = xn[:, :, i, even]
    assert np.array_equal(got, np.concatenate([first, second[:, :, ::-1]], axis=2))


def test_sparsity_terms_match_independent_numpy():
    g = torch.Generator().manual_seed(1)
    z = torch.randn(2, 2, 16, 32, generator=g, dtype=torch.float64)
    levels = 2  # floor(log2 16) - 2
    low, expect = z.numpy(), 0.0
    for k in range(levels):
        ll, det = _np_haar(low)
        expect += np.mean(np.abs(np.concatenate(det, axis=1))) / 4**k
        low = 0.5 * ll
    assert np.isclose(M.haar_sparsity(z).item(), expect)
    f = np.fft.rfft2(z.numpy(), norm="ortho")
    assert np.isclose(M.fourier_sparsity(z).item(), np.mean(np.concatenate([np.log1p(np.abs(f.real)), np.log1p(np.abs(f.imag))])))
    assert np.isclose(M.loss_weight_w1(5.5), 1 - 2 ** -5.5) and np.isclose(M.loss_weight_w1(5.0), 31 / 32)


def test_loss_combines_terms_with_w1_and_beta():
    g = torch.Generator().manual_seed(2)
    x = torch.rand(1, 2, 16, 64, generator=g)
    x[:, :, 3, 5:9] = -1
    valid = (x >= 0).any(1, keepdim=True)
    y = torch.rand(1, 2, 16, 64, generator=g)
    loss, parts = M.lisnownet_loss(x, y, valid, alpha=5.0, beta=0.3)
    w1 = 31 / 32
    z = M.flip_cat(M.row_centre(y))
    res = np.abs((y - x).numpy())[np.broadcast_to(valid.numpy(), y.shape)].mean()
    expect = w1 * (0.3 * M.haar_sparsity(z).item() + 0.7 * M.fourier_sparsity(z).item()) + (1 - w1) * res
    assert np.isclose(loss.item(), expect, rtol=1e-5) and np.isclose(parts["res"], res, rtol=1e-5)


def test_prefill_keeps_valid_pixels_and_fills_constant_scene_exactly():
    g = torch.Generator().manual_seed(3)
    x = torch.full((1, 2, 16, 64), 0.7)
    holes = torch.rand(1, 1, 16, 64, generator=g) < 0.4
    holes[0, 0, 5, 10:40] = True  # a long gap: needs the row mean + std step
    x = torch.where(holes.expand_as(x), torch.tensor(-1.0), x)
    y = M.prefill_empty(x, ~holes)
    assert torch.allclose(y, torch.full_like(y, 0.7), atol=1e-6)
    noisy = torch.rand(1, 2, 16, 64, generator=g)
    noisy = torch.where(holes.expand_as(noisy), torch.tensor(-1.0), noisy)
    out = M.prefill_empty(noisy, ~holes)
    assert torch.equal(out[(~holes).expand_as(out)], noisy[(~holes).expand_as(noisy)])
    assert bool(torch.isfinite(out).all()) and bool((out >= 0).all())


def _official_param_count(c0=8, in_ch=2):
    """Parameter count of the published LiSnowNet (umautobots/lisnownet tools/models.py), by formula."""
    def convbn(ci, co, k):
        return ci * co * k * k + 2 * co  # bias-free conv + BatchNorm weight and bias

    def rb(ci, co):
        return convbn(ci, co, 3) + convbn(co, co, 3) + (convbn(ci, co, 1) if ci != co else 0)

    c = c0
    enc = rb(in_ch + 1, c) + rb(c, c)
    enc += rb(4 * c, 2 * c) + rb(2 * c, 2 * c) + rb(8 * c, 4 * c) + rb(4 * c, 4 * c)
    enc += rb(16 * c, 8 * c) + rb(8 * c, 8 * c) + rb(32 * c, 16 * c) + rb(16 * c, 16 * c)
    dec = convbn(16 * c, 32 * c, 1)
    dec += rb(8 * c, 8 * c) + rb(8 * c, 16 * c) + rb(4 * c, 4 * c) + rb(4 * c, 8 * c) + rb(2 * c, 2 * c) + rb(2 * c, 4 * c)
    dec += rb(c, c) + rb(c, c) + (c * in_ch + in_ch)  # final 1x1 conv has a bias
    return enc + dec


def test_parameter_count_equals_official_wads_model():
    m = M.LiSnowNetModel(c0=8)
    n = sum(p.numel() for p in m.parameters())
    assert n == _official_param_count(8) == 1_462_450
    assert sum(p.numel() for p in M.LiSnowNetModel(c0=4).parameters()) == _official_param_count(4)


def test_shapes_gradient_flow_and_circular_equivariance():
    torch.manual_seed(0)
    m = M.LiSnowNetModel()
    g = torch.Generator().manual_seed(4)
    x = torch.rand(2, 2, 32, 128, generator=g)
    x[:, :, 4:6, 30:50] = -1
    valid, y = m(x)
    assert valid.shape == (2, 1, 32, 128) and y.shape == x.shape
    loss, _ = M.lisnownet_loss(x, y, valid)
    loss.backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    # eval mode: shifting the sweep by 16 columns shifts the output (circular padding everywhere)
    m.eval()
    with torch.no_grad():
        _, y0 = m(x)
        _, y1 = m(torch.roll(x, 16, dims=-1))
    assert torch.allclose(torch.roll(y0, 16, dims=-1), y1, atol=1e-5)
    with pytest.raises(ValueError, match="multiples of 16"):
        m(torch.zeros(1, 2, 32, 100))


def _toy_images(n=3, width=128):
    from snowbench.filters.lisnownet import FEATURE_CHANNELS

    from snowbench.nn.rangeimage import scan_to_range_image

    imgs = []
    for i in range(n):
        img, _ = scan_to_range_image(make_toy_scan(seed=i, n_surface=6000), FEATURE_CHANNELS)
        imgs.append(torch.from_numpy(img[:, :, :width]))
    return torch.stack(imgs)


@pytest.mark.slow
def test_loss_falls_on_a_few_scans():
    torch.manual_seed(0)
    m = M.LiSnowNetModel()
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    x = _toy_images(2, 64)
    losses = []
    for _ in range(15):
        valid, y = m(x)
        loss, _ = M.lisnownet_loss(x, y, valid)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3]), losses


# ---- filter, weights ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    m = M.LiSnowNetModel()
    return save_checkpoint(tmp_path_factory.mktemp("w") / "rand.pt", m, arch=m.arch(), extra={"dataset": "none"})


def _collided_scan():
    s = make_toy_scan(seed=5, n_surface=20000, n_snow=800)
    # Duplicate a slice of points slightly farther away: they must collide and still get decisions.
    extra = s.xyz[:3000] * np.float32(1.001)
    return Scan(xyz=np.vstack([s.xyz, extra]), intensity=np.concatenate([s.intensity, s.intensity[:3000]]),
                profile=WADS64, source_id="toy/collide")


@pytest.mark.slow
def test_filter_decides_every_point_including_collided(weights):
    s = _collided_scan()
    f = LiSnowNet(weights=str(weights), width=512)
    f.prepare()
    mask, score = f.predict_with_score(s)
    assert mask.shape == (len(s),) and mask.dtype == bool and score.shape == (len(s),)
    from snowbench.projection import project_scan

    proj = project_scan(s, width=512)
    coll = proj.collided()
    assert coll.sum() >= 2000
    owner = proj.pixel_index[proj.row, proj.col]
    assert np.array_equal(score[coll], score[owner[coll]])  # collided points carry their pixel's score
    assert np.all(mask[s.range < 2.5])
    assert np.array_equal(f.predict_snow(s), mask)
    # "pixel" variant: collided points copy the winner's decision
    pm = LiSnowNet(weights=str(weights), collided="pixel", width=512).predict_snow(s)
    assert np.array_equal(pm[coll], pm[owner[coll]])


def test_mask_is_monotone_in_tau(weights):
    s = make_toy_scan(seed=6, n_surface=20000, n_snow=800)
    taus = (-1.0, 0.0, 1e-6, 1e-4, 1e-2, 1.0)
    f = LiSnowNet(weights=str(weights), near_range_m=0.0, width=512)
    score = f.score_snow(s)
    masks = [f.set_params(tau=t).predict_snow(s) for t in taus[:2]]
    masks += [snow_rule(score, s.xyz[:, 2], s.intensity_as("unit"), s.range, tau=t, near_range_m=0.0) for t in taus[2:]]
    assert np.array_equal(masks[1], snow_rule(score, s.xyz[:, 2], s.intensity_as("unit"), s.range, tau=0.0, near_range_m=0.0))
    assert masks[0].sum() > masks[-1].sum()
    for lo, hi in zip(masks, masks[1:], strict=False):
        assert not np.any(hi & ~lo)  # larger tau -> subset


def test_filter_weight_errors_name_the_file(tmp_path, weights):
    s = make_toy_scan(seed=0)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="corrupt.pt: cannot be read"):
        LiSnowNet(weights=str(corrupt)).predict_snow(s)
    small = M.LiSnowNetModel(c0=4)
    lying = save_checkpoint(tmp_path / "lying.pt", small, arch=M.model_arch(c0=8))
    with pytest.raises(CheckpointError, match="lying.pt: weights do not fit LiSnowNetModel"):
        LiSnowNet(weights=str(lying)).prepare()
    other = save_checkpoint(tmp_path / "other.pt", small, arch={"model": "liornet"})
    with pytest.raises(CheckpointError, match="other.pt: architecture mismatch"):
        LiSnowNet(weights=str(other)).prepare()
    with pytest.raises(CheckpointError, match="missing.pt: file not found"):
        LiSnowNet(weights=str(tmp_path / "missing.pt")).prepare()


def test_shipped_weights_load_and_run():
    from snowbench.filters.lisnownet import DEFAULT_WEIGHTS

    assert DEFAULT_WEIGHTS.is_file(), f"shipped weights missing: {DEFAULT_WEIGHTS}"
    f = snowbench.create_filter("lisnownet")
    f.prepare()
    assert f.checkpoint_info_["dataset"] == "wads" and f.checkpoint_tau_ == {"wads64": 1e-3}
    assert f.resolved_tau(WADS64) == 1e-3 and f.resolved_tau(VLP32C) == 1.2e-2
    s = make_toy_scan(seed=1)
    assert f.predict_snow(s).shape == (len(s),)


def test_cadc_sized_image_runs(weights):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(5000, 3)).astype(np.float32) * np.float32(8)
    s = Scan(xyz=xyz, intensity=rng.random(5000).astype(np.float32), intensity_scale="unit", profile=VLP32C, source_id="c/0")
    f = LiSnowNet(weights=str(weights))
    assert f.predict_snow(s).shape == (5000,)


# ---- training command ----------------------------------------------------------------------
def _train(tmp_path, name, *more):
    from snowbench.filters.lisnownet.train import train_main

    out = tmp_path / name
    rc = train_main(["--dataset", "toy", "--dataset-param", "n_scans=2", "--epochs", "2", "--batch-size", "2",
                     "--crop-width", "128", "--seed", "3", "--quiet", "--threads", "1", "--out", str(out), *more])
    assert rc == 0
    return out


def _state(path):
    from snowbench.nn.checkpoint import load_checkpoint

    return load_checkpoint(path)


@pytest.mark.slow
def test_train_command_is_deterministic_resumable_and_label_free(tmp_path, monkeypatch):
    a = _state(_train(tmp_path, "a.pt"))
    b = _state(_train(tmp_path, "b.pt"))
    assert a.epoch == 2 and a.extra["labels_read"] is False and a.extra["alpha"] == 5.5
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k
    # resume: 1 epoch, then continue to 2 -> same weights as straight through
    from snowbench.filters.lisnownet.train import train_main

    part = _train(tmp_path, "p.pt", "--epochs", "1")
    rc = train_main(["--dataset", "toy", "--dataset-param", "n_scans=2", "--epochs", "2", "--crop-width", "128",
                     "--quiet", "--out", str(tmp_path / "p2.pt"), "--resume", str(part)])
    assert rc == 2  # the checkpoint was planned for 1 epoch (its lr schedule differs)
    # labels never matter: flip every label and train again -> identical weights
    from snowbench.datasets import toy

    orig = toy.make_toy_scan

    def flipped(*args, **kw):
        s = orig(*args, **kw)
        return s.with_(label=(1 - s.label).astype(np.int8))

    monkeypatch.setattr(toy, "make_toy_scan", flipped)
    c = _state(_train(tmp_path, "c.pt"))
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], c.state_dict[k]), k


@pytest.mark.slow
def test_train_resume_continues_to_same_weights(tmp_path):
    from snowbench.filters.lisnownet.train import train_main

    full = _state(_train(tmp_path, "full.pt"))
    part = tmp_path / "part.pt"
    args = ["--dataset", "toy", "--dataset-param", "n_scans=2", "--epochs", "2", "--batch-size", "2",
            "--crop-width", "128", "--seed", "3", "--quiet", "--threads", "1", "--out", str(part)]
    # stop after one epoch by training with a budget of 1, then resume with the same settings
    import snowbench.nn.training as T

    real = T.run_epochs

    def one_epoch(**kw):
        kw["epochs"] = 1
        return real(**kw)

    import snowbench.filters.lisnownet.train as LT  # noqa: F401  (run_epochs is imported inside train_main)

    T.run_epochs = one_epoch
    try:
        assert train_main(args) == 0
    finally:
        T.run_epochs = real
    assert _state(part).epoch == 1
    assert train_main(args + ["--resume", str(part)]) == 0
    res = _state(part)
    assert res.epoch == 2
    for k in full.state_dict:
        assert torch.equal(full.state_dict[k], res.state_dict[k]), k


def test_train_command_errors_are_one_line(tmp_path, capsys):
    from snowbench.filters.lisnownet.train import train_main

    assert train_main(["--dataset", "toy", "--crop-width", "100", "--out", str(tmp_path / "x.pt")]) == 2
    assert "multiple of 64" in capsys.readouterr().err
    assert train_main(["--dataset", "nosuchdataset", "--out", str(tmp_path / "x.pt"), "--quiet"]) == 2
    assert "nosuchdataset" in capsys.readouterr().err


def test_ring_count_not_multiple_of_16_is_padded(weights):
    from snowbench.sensors import SensorProfile

    prof = SensorProfile(name="r40", elevation_deg=tuple(np.linspace(-20, 10, 40)), azimuth_resolution_deg=0.2,
                         mounting_height_m=1.8, max_range_m=100.0, intensity_scale="raw255", range_image_width=512)
    s = make_toy_scan(seed=2).with_(profile=prof)
    mask, score = LiSnowNet(weights=str(weights)).predict_with_score(s)
    assert mask.shape == score.shape == (len(s),) and np.isfinite(score).all()


@pytest.mark.slow
def test_score_after_predict_reuses_the_forward_pass_only_for_the_same_scan(weights, monkeypatch):
    f = LiSnowNet(weights=str(weights), width=512)
    s = make_toy_scan(seed=3)
    calls = []
    real = f._residual_score
    monkeypatch.setattr(f, "_residual_score", lambda scan: calls.append(1) or real(scan))
    f.predict_snow(s)
    f.predict_snow(s)
    assert len(calls) == 2  # predictions are never cached (honest timings)
    sc = f.score_snow(s)
    assert len(calls) == 2
    f.set_params(tau=0.5)
    sc2 = f.score_snow(s)  # parameters changed -> recomputed
    assert len(calls) == 3 and np.array_equal(sc, sc2)
    f.score_snow(make_toy_scan(seed=3))  # an equal but different Scan object -> recomputed
    assert len(calls) == 4


# ---- checkpoints of the official train.py --------------------------------------------------
def _official_layout_names(c0=8):
    """Parameter/buffer names of the official MWCNN under nn.DataParallel, written from its layer list.

    Official tools/models.py: encK / decK are nn.Sequential; a ResidualBlock holds
    ``main_block`` = (ConvBN2d, ReLU, Dropout2d, ConvBN2d) and, when channels change, a
    ConvBN2d ``shortcut``; ConvBN2d = ``conv`` (no bias) + ``bn``.
    """
    def convbn(prefix):
        return [f"{prefix}.conv.weight"] + [f"{prefix}.bn.{b}" for b in
                                            ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")]

    def block(prefix, ci, co):
        names = convbn(f"{prefix}.main_block.0") + convbn(f"{prefix}.main_block.3")
        return names + (convbn(f"{prefix}.shortcut") if ci != co else [])

    ch = [c0 * 2**k for k in range(5)]
    names = block("enc0.0", 3, ch[0]) + block("enc0.1", ch[0], ch[0])
    for k in range(1, 5):  # index 0 is the parameter-free DWT2
        names += block(f"enc{k}.1", 4 * ch[k - 1], ch[k]) + block(f"enc{k}.2", ch[k], ch[k])
    names += convbn("dec4.0")
    for k in (3, 2, 1):
        names += block(f"dec{k}.0", ch[k], ch[k]) + block(f"dec{k}.1", ch[k], 4 * ch[k - 1])
    names += block("dec0.0", ch[0], ch[0]) + block("dec0.1", ch[0], ch[0]) + ["dec0.2.weight", "dec0.2.bias"]
    return ["module." + n for n in names]


def _official_state(model, c0=8):
    """Our model's tensors under the official names, matched by position (both follow the layer order)."""
    sd = model.state_dict()
    groups = [f"enc.{k}." for k in range(5)] + [f"dec.{k}." for k in (4, 3, 2, 1, 0)]  # official module order
    ours = [(k, v) for g in groups for k, v in sd.items() if k.startswith(g)]
    names = _official_layout_names(c0)
    assert len(names) == len(ours) == len(sd)
    out = {}
    for name, (k, v) in zip(names, ours, strict=True):
        assert k.split(".")[-1] == name.split(".")[-1], (k, name)
        out[name] = v.clone()
    return out


@pytest.mark.slow
def test_official_train_checkpoint_loads_and_predicts_like_the_same_weights(tmp_path, weights):
    from collections import OrderedDict

    torch.manual_seed(11)
    m = M.LiSnowNetModel()
    with torch.no_grad():  # non-trivial BatchNorm statistics, so that a wrong mapping shows
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.1, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
    official = tmp_path / "0020.pth"
    torch.save(OrderedDict(_official_state(m)), official)  # what torch.save(model.state_dict()) writes
    ours = save_checkpoint(tmp_path / "ours.pt", m, arch=m.arch())
    s = make_toy_scan(seed=2, n_surface=15000, n_snow=600)
    a = LiSnowNet(weights=str(official), width=512)
    b = LiSnowNet(weights=str(ours), width=512)
    assert np.array_equal(a.score_snow(s), b.score_snow(s))
    assert a.checkpoint_info_["arch"] == M.model_arch(c0=8)
    assert not np.array_equal(a.score_snow(s), LiSnowNet(weights=str(weights), width=512).score_snow(s))
    # without the DataParallel prefix too
    bare = tmp_path / "bare.pth"
    torch.save({k.removeprefix("module."): v for k, v in _official_state(m).items()}, bare)
    assert np.array_equal(LiSnowNet(weights=str(bare), width=512).score_snow(s), a.score_snow(s))


def test_official_checkpoint_errors_are_one_line(tmp_path):
    m = M.LiSnowNetModel()
    state = _official_state(m)
    trunc = tmp_path / "trunc.pth"
    torch.save(state, trunc)
    trunc.write_bytes(trunc.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="trunc.pth: cannot be read"):
        LiSnowNet(weights=str(trunc)).prepare()
    missing = dict(state)
    missing.pop("module.dec0.2.bias")
    torch.save(missing, tmp_path / "miss.pth")
    with pytest.raises(CheckpointError, match="miss.pth: weights do not fit LiSnowNetModel: 1 missing"):
        LiSnowNet(weights=str(tmp_path / "miss.pth")).prepare()
    wide = dict(state)
    wide["module.enc0.0.main_block.0.conv.weight"] = torch.zeros(8, 4, 3, 3)
    torch.save(wide, tmp_path / "wide.pth")
    with pytest.raises(CheckpointError, match="wide.pth: official LiSnowNet layout but"):
        LiSnowNet(weights=str(tmp_path / "wide.pth")).prepare()
    torch.save({"conv.weight": torch.zeros(3)}, tmp_path / "foreign.pth")
    with pytest.raises(CheckpointError, match="foreign.pth: not a snowbench checkpoint"):
        LiSnowNet(weights=str(tmp_path / "foreign.pth")).prepare()
    for e in (CheckpointError,):
        try:
            LiSnowNet(weights=str(tmp_path / "miss.pth")).prepare()
        except e as exc:
            assert "\n" not in str(exc)


# ---- streamed training: synthetic + real mix, validation ----------------------------------
_STREAM = ["--dataset", "toy", "--dataset-param", "n_scans=2", "--synthetic-scans", "2",
           "--synthetic-sensors", "wads64,vlp32c", "--shuffle-buffer", "3", "--val-dataset", "toy",
           "--val-param", "n_scans=2", "--val-param", "seed=9", "--val-split", "val", "--val-taus", "1e-3",
           "--epochs", "1", "--batch-size", "2", "--crop-width", "128", "--seed", "5", "--quiet", "--threads", "1",
           # a quarter-width network: the stream, validation and resume logic do not depend on the
           # width, and the full 64 x 2048 validation forwards dominate these tests' time
           "--c0", "2"]


def _stream(tmp_path, name, *more):
    from snowbench.filters.lisnownet.train import train_main

    out = tmp_path / name
    assert train_main([*_STREAM, "--out", str(out), *more]) == 0
    return _state(out)


def test_randomised_synthetic_scans_are_seeded_and_varied():
    from snowbench.filters.lisnownet.train import randomised_synthetic_scan

    a, b = randomised_synthetic_scan(1, ("wads64", "vlp32c")), randomised_synthetic_scan(1, ("wads64", "vlp32c"))
    assert np.array_equal(a.xyz, b.xyz) and np.array_equal(a.intensity, b.intensity) and a.label is None
    scans = [randomised_synthetic_scan(k, ("wads64", "vlp32c")) for k in range(6)]
    assert {s.profile.name for s in scans} == {"wads64", "vlp32c"}
    assert len({round(float(np.median(s.intensity)), 3) for s in scans}) > 1  # intensity distribution varies
    assert all("semantic" not in s.meta for s in scans)  # label words stripped with the labels


@pytest.mark.slow
def test_streamed_mix_is_reproducible_validated_and_label_free(tmp_path, monkeypatch):
    a = _stream(tmp_path, "a.pt")
    b = _stream(tmp_path, "b.pt")
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k
    h = a.extra["history"][-1]
    assert h["scans_seen"] == 4 and a.extra["synthetic_scans_per_epoch"] == 2
    assert {"val_precision", "val_recall", "val_tau0.001_recall"} <= set(h)
    v = a.extra["validation"]
    assert v["dataset"] == "toy" and v["split"] == "val" and v["scan_ids"] == ["toy/000", "toy/001"]
    roles = {(s["role"], s["read"]) for s in a.extra["provenance"]["seen"]}
    assert roles == {("trained", "points"), ("validated", "labels")}
    assert a.extra["alpha"] == {"vlp32c": 5.0, "wads64": 5.5}
    # scramble every label (training and validation scans): identical weights, other val figures
    from snowbench.datasets import toy

    orig = toy.make_toy_scan

    def scrambled(*args, **kw):
        s = orig(*args, **kw)
        return s.with_(label=np.random.default_rng(0).permutation(1 - s.label).astype(np.int8))

    monkeypatch.setattr(toy, "make_toy_scan", scrambled)
    c = _stream(tmp_path, "c.pt")
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], c.state_dict[k]), k
    assert c.extra["history"][-1]["val_recall"] != h["val_recall"]


@pytest.mark.slow
def test_streamed_training_resumes_to_the_same_weights(tmp_path):
    from snowbench.filters.lisnownet.train import train_main

    full = _stream(tmp_path, "full.pt", "--epochs", "2")
    part = tmp_path / "part.pt"
    import snowbench.nn.training as T

    real = T.run_epochs
    T.run_epochs = lambda **kw: real(**{**kw, "epochs": 1})
    try:
        assert train_main([*_STREAM, "--epochs", "2", "--out", str(part)]) == 0
    finally:
        T.run_epochs = real
    assert _state(part).epoch == 1
    assert train_main([*_STREAM, "--epochs", "2", "--out", str(part), "--resume", str(part)]) == 0
    res = _state(part)
    assert res.epoch == 2 and [r["scans_seen"] for r in res.extra["history"]] == [4, 8]
    for k in full.state_dict:
        assert torch.equal(full.state_dict[k], res.state_dict[k]), k


def test_stream_errors_are_one_line(tmp_path, capsys):
    from snowbench.filters.lisnownet.train import train_main

    assert train_main(["--out", str(tmp_path / "x.pt"), "--quiet"]) == 2
    assert "no training scans" in capsys.readouterr().err
    assert train_main(["--dataset", "toy", "--val-dataset", "toy", "--out", str(tmp_path / "x.pt"), "--quiet"]) == 2
    assert "also a training scan" in capsys.readouterr().err
    assert train_main(["--synthetic-scans", "1", "--synthetic-sensors", "hdl64", "--out", str(tmp_path / "x.pt")]) == 2
    assert "unknown sensor 'hdl64'" in capsys.readouterr().err


@pytest.mark.slow
def test_export_best_keeps_the_best_validation_epoch(tmp_path):
    full = _stream(tmp_path, "full.pt", "--epochs", "3", "--export", str(tmp_path / "best.pt"), "--export-best", "val_f1")
    best = _state(tmp_path / "best.pt")
    f1 = [h["val_f1"] for h in full.extra["history"]]
    sel = best.extra["selected_on"]
    assert sel["split"] == "val" and sel["metric"] == "val_f1" and sel["epoch"] == int(np.nanargmax(f1)) + 1
    assert best.optimizer is None and best.extra["history"][-1]["epoch"] == sel["epoch"]
    if sel["epoch"] == 3:
        for k in full.state_dict:
            assert torch.equal(full.state_dict[k], best.state_dict[k]), k
    from snowbench.filters.lisnownet.train import train_main

    assert train_main([*_STREAM, "--out", str(tmp_path / "x.pt"), "--export", str(tmp_path / "y.pt"),
                       "--export-best", "val_nope"]) == 2


@pytest.mark.slow
def test_short_variant_of_the_shipped_recipe_is_bit_for_bit_reproducible(tmp_path, wads_root):
    """The shipped command (docs/lisnownet.md) with 2 training frames, 1 epoch, 1 validation frame."""
    from snowbench.filters.lisnownet.train import train_main

    def run(name):
        args = ["--dataset", "wads", "--dataset-param", f"root={wads_root}", "--dataset-param", "frames=042223-042224",
                "--val-dataset", "wads", "--val-param", f"root={wads_root}", "--val-param", "frames=042231",
                "--val-split", "val", "--val-taus", "4e-3", "--epochs", "1", "--batch-size", "2", "--crop-width", "256",
                "--crops-per-scan", "2", "--threads", "1", "--seed", "0", "--quiet", "--out", str(tmp_path / f"{name}.pt"),
                "--export", str(tmp_path / f"{name}-best.pt"), "--export-best", "val_f1"]
        assert train_main(args) == 0
        return _state(tmp_path / f"{name}-best.pt")

    a, b = run("a"), run("b")
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k
    assert a.extra["validation"]["scan_ids"] == ["36/042231"] and a.extra["scan_ids"] == ["36/042223", "36/042224"]
    assert a.extra["history"][0]["val_f1"] == b.extra["history"][0]["val_f1"]


def test_select_tau_picks_highest_recall_at_the_precision_floor():
    from snowbench.filters.lisnownet.train import _select_tau

    rec = {"val_tau": 8e-3, "val_precision": 0.95, "val_recall": 0.5, "val_f1": 0.6, "val_iou": 0.4,
           "val_tau0.002_precision": 0.91, "val_tau0.002_recall": 0.8, "val_tau0.002_f1": 0.85, "val_tau0.002_iou": 0.7,
           "val_tau0.001_precision": 0.85, "val_tau0.001_recall": 0.9, "val_tau0.001_f1": 0.87, "val_tau0.001_iou": 0.8}
    sel = _select_tau(rec, (2e-3, 1e-3), 0.9)
    assert sel["val_sel_tau"] == 2e-3 and sel["val_sel_recall"] == 0.8 and sel["val_sel_precision"] == 0.91
    assert _select_tau(rec, (2e-3, 1e-3), 0.99)["val_sel_tau"] is None


@pytest.mark.slow
def test_checkpoint_tau_is_used_only_when_tau_is_none(tmp_path):
    m = M.LiSnowNetModel()
    ck = save_checkpoint(tmp_path / "t.pt", m, arch=m.arch(), extra={"tau_by_profile": {"wads64": 2e-3}})
    s = make_toy_scan(seed=4, n_surface=8000, n_snow=400)
    f = LiSnowNet(weights=str(ck), width=512)
    f.prepare()
    assert f.resolved_tau(WADS64) == 2e-3 and f.resolved_tau(VLP32C) == 1.2e-2
    assert LiSnowNet(weights=str(ck), tau=5e-3).resolved_tau(WADS64) == 5e-3
    score = f.score_snow(s)
    expect = snow_rule(score, s.xyz[:, 2], s.intensity_as("unit"), s.range, tau=2e-3)
    assert np.array_equal(f.predict_snow(s), expect)
