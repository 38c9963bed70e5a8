"""Shared torch plumbing (snowbench.nn): checkpoints, training loop, range images."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from snowbench.nn.checkpoint import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from snowbench.nn.rangeimage import (  # noqa: E402
    back_project,
    point_channels,
    scan_to_range_image,
    scan_to_tensor,
)
from snowbench.nn.training import (  # noqa: E402
    collate_range_images,
    make_adam,
    make_exponential_decay,
    parse_key_values,
    random_crop_width,
    random_point_drop,
    random_sign_flip,
    resume_training,
    run_epochs,
    strip_labels,
)
from snowbench.scan import Scan  # noqa: E402
from snowbench.sensors import WADS64  # noqa: E402

pytestmark = pytest.mark.torch


def _tiny_model(hidden=4):
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, hidden), torch.nn.ReLU(), torch.nn.Dropout(0.5), torch.nn.Linear(hidden, 1))


def _scan(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)).astype(np.float32) * np.float32(10)
    return Scan(xyz=xyz, intensity=rng.integers(0, 256, n).astype(np.float32), label=rng.integers(0, 2, n).astype(np.int8),
                profile=WADS64, source_id="t/0")


# ---- checkpoints -------------------------------------------------------------------------
def test_checkpoint_roundtrip_with_optimizer(tmp_path):
    m = _tiny_model()
    opt = make_adam(m)
    sch = make_exponential_decay(opt, 4)
    m(torch.ones(2, 3)).sum().backward()
    opt.step()
    sch.step()
    p = save_checkpoint(tmp_path / "a.pt", m, arch={"hidden": 4, "dims": (3, 1)}, optimizer=opt, scheduler=sch,
                        epoch=3, extra={"seed": 7})
    assert not list(tmp_path.glob(".*tmp"))  # the temp file was moved into place
    m2 = _tiny_model()
    with torch.no_grad():
        for q in m2.parameters():
            q.zero_()
    ck = load_checkpoint(p, {"hidden": 4, "dims": [3, 1]}, model=m2)
    assert ck.epoch == 3 and ck.extra["seed"] == 7 and ck.optimizer is not None and ck.scheduler is not None
    for a, b in zip(m.state_dict().values(), m2.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_checkpoint_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match="nope.pt: file not found"):
        load_checkpoint(missing)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint at all" * 10)
    with pytest.raises(CheckpointError, match="garbage.pt: cannot be read"):
        load_checkpoint(garbage)
    good = save_checkpoint(tmp_path / "good.pt", _tiny_model(), arch={"hidden": 4})
    truncated = tmp_path / "trunc.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="trunc.pt: cannot be read"):
        load_checkpoint(truncated)
    with pytest.raises(CheckpointError, match=r"good.pt: architecture mismatch: hidden=4 in file, 8 expected"):
        load_checkpoint(good, {"hidden": 8})
    with pytest.raises(CheckpointError, match=r"good.pt: weights do not fit Sequential: .*shape mismatch"):
        load_checkpoint(good, model=_tiny_model(hidden=5))
    foreign = tmp_path / "foreign.pt"
    torch.save({"weight": torch.ones(2)}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt: not a snowbench checkpoint"):
        load_checkpoint(foreign)
    for err in (CheckpointError("x"),):
        assert isinstance(err, ValueError)


def test_checkpoint_refuses_pickled_code(tmp_path):
    """weights_only=True: a file that pickles an arbitrary object is rejected, not executed."""
    evil = tmp_path / "evil.pt"
    torch.save({"format": "snowbench-checkpoint/1", "arch": {}, "state_dict": {}, "epoch": 0, "obj": _Opaque()}, evil)
    with pytest.raises(CheckpointError, match="evil.pt: cannot be read"):
        load_checkpoint(evil)


class _Opaque:
    pass


# ---- training loop -----------------------------------------------------------------------
def _train(tmp_path, epochs, name, resume_from=None):
    m = _tiny_model()
    opt = make_adam(m, lr=1e-2)
    sch = make_exponential_decay(opt, 4)
    start, hist = 0, []
    if resume_from is not None:
        start, hist, _ = resume_training(resume_from, model=m, optimizer=opt, scheduler=sch, expected_arch={"h": 4})
    target = torch.tensor([[1.0]])

    def batches(epoch, rng):
        for _ in range(3):
            yield torch.from_numpy(rng.normal(size=(8, 3)).astype(np.float32))

    def step(x):
        return ((m(x) - target) ** 2).mean()

    hist = run_epochs(model=m, optimizer=opt, scheduler=sch, epochs=epochs, batches=batches, step=step, seed=5,
                      start_epoch=start, history=hist, checkpoint_path=tmp_path / name, arch={"h": 4}, quiet=True)
    return m, hist


def test_resume_gives_same_weights_as_uninterrupted(tmp_path):
    full, hist_full = _train(tmp_path, 4, "full.pt")
    _train(tmp_path, 2, "part.pt")
    resumed, hist_res = _train(tmp_path, 4, "part.pt", resume_from=tmp_path / "part.pt")
    assert [h["epoch"] for h in hist_res] == [1, 2, 3, 4]
    for a, b in zip(full.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert [h["loss"] for h in hist_full] == [h["loss"] for h in hist_res]
    # lr decays by 0.1^(1/4) per epoch
    lrs = [h["lr"] for h in hist_full]
    assert np.allclose(lrs, [1e-2 * 0.1 ** (k / 4) for k in range(4)])


def test_resume_without_optimizer_state_is_refused(tmp_path):
    p = save_checkpoint(tmp_path / "w.pt", _tiny_model(), arch={"h": 4})
    m = _tiny_model()
    opt = make_adam(m)
    with pytest.raises(CheckpointError, match="w.pt: holds no optimizer state"):
        resume_training(p, model=m, optimizer=opt, scheduler=None)


def test_random_crop_and_collate():
    img = torch.arange(2 * 3 * 10, dtype=torch.float32).reshape(2, 3, 10)
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(50):
        c = random_crop_width(img, 4, rng)
        assert c.shape == (2, 3, 4)
        start = int(c[0, 0, 0].item())
        seen.add(start)
        # consecutive columns modulo W (circular)
        expect = torch.stack([img[..., (start + k) % 10] for k in range(4)], dim=-1)
        assert torch.equal(c, expect)
    assert len(seen) > 5
    assert random_crop_width(img, 20, rng) is img
    b = collate_range_images([img, img[..., :6]])
    assert b.shape == (2, 2, 3, 10)
    assert torch.equal(b[1, ..., :6], img[..., :6]) and bool((b[1, ..., 6:] == -1).all())
    with pytest.raises(ValueError, match="equal C and H"):
        collate_range_images([img, img[:1]])


def test_augmentations_and_label_stripping():
    s = _scan()
    rng = np.random.default_rng(1)
    d = random_point_drop(s, rng)
    assert 0.85 * len(s) < len(d) <= len(s)
    f = random_sign_flip(s, np.random.default_rng(3))
    assert np.allclose(np.abs(f.xyz[:, :2]), np.abs(s.xyz[:, :2])) and np.array_equal(f.xyz[:, 2], s.xyz[:, 2])
    assert strip_labels(s).label is None and s.label is not None


def test_parse_key_values():
    got = parse_key_values(["root=/data/x", "frames=042223,042224", "n=3", "p=0.5", "flag=true", "id=042223"])
    assert got == {"root": "/data/x", "frames": "042223,042224", "n": 3, "p": 0.5, "flag": True, "id": "042223"}
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        parse_key_values(["oops"])
    with pytest.raises(ValueError, match="given twice"):
        parse_key_values(["a=1", "a=2"])


# ---- range images ------------------------------------------------------------------------
def test_range_image_and_back_projection_cover_every_point():
    s = _scan(n=20000)
    img, proj = scan_to_range_image(s, ["range_cbrt", "intensity_cbrt", "z"])
    assert img.shape == (3, 64, 2048) and img.dtype == np.float32
    valid = proj.valid()
    assert np.all(img[:, ~valid] == -1)
    # chosen pixels hold their point's own features (independent recomputation)
    r, c = np.nonzero(valid)
    idx = proj.pixel_index[r, c]
    assert np.allclose(img[0, r, c], np.cbrt(np.linalg.norm(s.xyz[idx], axis=1)), rtol=1e-5)
    assert np.allclose(img[1, r, c], np.cbrt(s.intensity[idx] / 255.0), rtol=1e-5)
    # back-projection gives every point (collided included) its own pixel's value
    pix = np.arange(64 * 2048, dtype=np.float64).reshape(64, 2048)
    per_point = back_project(proj, torch.from_numpy(pix))
    assert per_point.shape == (len(s),)
    assert np.array_equal(per_point, proj.row.astype(np.int64) * 2048 + proj.col)
    assert proj.collided().any()  # the test exercises collisions
    t, _ = scan_to_tensor(s, ["range"], projection=proj)
    assert t.shape == (1, 64, 2048) and t.dtype == torch.float32
    with pytest.raises(ValueError, match="unknown range-image channel 'rnge'"):
        point_channels(s, ["rnge"])


def test_run_epochs_stops_on_non_finite_loss():
    m = _tiny_model()
    opt = make_adam(m)

    def batches(epoch, rng):
        yield torch.ones(2, 3)

    with pytest.raises(FloatingPointError, match="loss is nan at epoch 1, batch 1"):
        run_epochs(model=m, optimizer=opt, scheduler=None, epochs=1, batches=batches,
                   step=lambda x: m(x).sum() * float("nan"), seed=0, quiet=True)


def test_non_circular_crop_stays_inside():
    img = torch.arange(10, dtype=torch.float32).reshape(1, 1, 10)
    rng = np.random.default_rng(0)
    for _ in range(30):
        c = random_crop_width(img, 4, rng, circular=False)
        start = int(c[0, 0, 0])
        assert start <= 6 and torch.equal(c, img[..., start:start + 4])


def test_missing_intensity_channel_names_the_scan():
    from snowbench.scan import ScanError

    s = _scan().without("intensity")
    with pytest.raises(ScanError, match="'t/0' has no intensity"):
        scan_to_range_image(s, ["intensity_cbrt"])
