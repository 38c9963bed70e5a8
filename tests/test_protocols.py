"""Evaluation protocols: the official LiSnowNet eval.py reproduced on a hand-built scan.

The reference below re-implements the official formulas the way the official code runs them
(images written with numpy fancy assignment -- whose last write wins -- then the valid pixels
read back and counted as ``benchmark()`` does); snowbench's implementation picks the last
write with ``np.unique`` on the reversed write sequence instead.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import interp1d

import snowbench
from snowbench.metrics import Counts, confusion_counts
from snowbench.projection import project_scan
from snowbench.protocols import official_per_frame, official_pixel_winners, scored_view
from snowbench.scan import Scan
from snowbench.sensors import get_profile

WADS64 = get_profile("wads64")
REPO = Path(__file__).resolve().parents[1]


def official_reference(points_raw255: np.ndarray, labels_i32: np.ndarray, pred: np.ndarray):
    """tp, fp, fn of the official evaluation, computed on images like tools/datasets/base.py + eval.py.

    ``points_raw255`` (N, 4) float32 de-duplicated points with raw intensities, ``labels_i32``
    (N,) int32 label words, ``pred`` (N,) bool per-point decision (the pixel's decision is its
    winner's). Also returns the (H, W) image of winning point indices.
    """
    inc = np.deg2rad(np.array(WADS64.elevation_table()))
    h, w = inc.size, 2048
    pts = points_raw255.copy()
    pts[:, -1] /= 255
    labels = labels_i32.copy()
    labels[(pts[:, 3] > 1 / 255) & (labels == 110)] = 255
    depth = np.linalg.norm(pts[:, :3], axis=-1)
    order = np.argsort(depth)[::-1]
    ns = h * 4
    order = np.hstack([order[k::ns] for k in range(ns)])
    p, lab, pr, d = pts[order], labels[order], pred[order], depth[order]
    ring = interp1d(inc, np.arange(h), kind="quadratic", fill_value="extrapolate")(np.arcsin(p[:, 2] / d)).round().astype(np.int32)
    i0 = (h - 1) - ring
    i1 = np.floor((1 - 0.5 * (np.arctan2(p[:, 1], p[:, 0]) / np.pi + 1)) * w).astype(np.int32)
    ok = (i0 >= 0) & (i0 < h) & (i1 >= 0) & (i1 < w)
    rng_img = np.full((h, w), -1.0, np.float32)
    rng_img[i0[ok], i1[ok]] = np.cbrt(d[ok])
    lbl_img = np.full((h, w), -1, np.int32)
    lbl_img[i0[ok], i1[ok]] = lab[ok]
    pr_img = np.zeros((h, w), bool)
    pr_img[i0[ok], i1[ok]] = pr[ok]
    who = np.full((h, w), -1, np.int64)
    who[i0[ok], i1[ok]] = order[ok]
    valid = rng_img >= 0
    gt, prv = (lbl_img == 110)[valid], pr_img[valid]
    return int((prv & gt).sum()), int((prv & ~gt).sum()), int((~prv & gt).sum()), who


def hand_built_scan(seed: int = 3):
    """A WADS-like de-duplicated scan with collisions, instance bits, bright 110 points and strays."""
    g = np.random.default_rng(seed)
    elev = np.asarray(WADS64.elevation_table())
    rows = []
    # 1200 points on ring directions: 600 pixels, each hit twice at independent ranges (so the
    # interleaved write order -- not the nearest point -- decides about half of them).
    ring = g.integers(0, 64, 600)
    az = (g.integers(0, 2048, 600) + 0.5) / 2048 * 2 * np.pi - np.pi
    for _ in range(2):
        rows.append((ring, g.uniform(3, 40, 600), az))
    pts = []
    for ring_k, r, a in rows:
        e = np.deg2rad(elev[ring_k])
        pts.append(np.c_[r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)])
    xyz = np.vstack(pts)
    # strays: one far below the lowest ring (no row), one at azimuth exactly -pi (column W, dropped)
    xyz = np.vstack([xyz, [[5.0, 0.0, -10.0]], [[-7.0, -0.0, 0.1]]])
    n = xyz.shape[0]
    inten = g.integers(0, 4, n).astype(np.float32)  # 0..3 raw: 2 and 3 are "bright" for the relabel
    sem = np.where(g.random(n) < 0.4, 110, 40).astype(np.uint32)
    inst = np.where(g.random(n) < 0.2, 7, 0).astype(np.uint32)
    word = (inst << 16) | sem
    pts4 = np.unique(np.c_[xyz.astype(np.float32), inten], axis=0)  # de-duplicated, np.unique order
    # labels follow the rows through np.unique
    key = {tuple(r): i for i, r in enumerate(np.c_[xyz.astype(np.float32), inten])}
    word = word[[key[tuple(r)] for r in pts4]]
    label = np.where((word & 0xFFFF) == 110, 1, 0).astype(np.int8)
    scan = Scan(xyz=pts4[:, :3], intensity=pts4[:, 3], intensity_scale="raw255", label=label, profile=WADS64,
                source_id="hand/1", meta={"raw_label": word})
    return scan, pts4, word


def test_official_winner_differs_from_nearest_and_matches_reference():
    scan, pts4, word = hand_built_scan()
    who_ours = official_pixel_winners(scan.xyz, WADS64.elevation_table(), 2048)
    pred = np.random.default_rng(1).random(len(scan)) < 0.5
    tp, fp, fn, who_ref = official_reference(pts4, word.astype(np.int32), pred)
    assert np.array_equal(who_ours, who_ref)
    nearest = project_scan(scan).pixel_index
    both = (who_ours >= 0) & (nearest >= 0)
    assert (who_ours[both] != nearest[both]).sum() > 100  # the two winners differ on this scan
    v = scored_view("lisnownet_official", scan, pred)
    assert v.unit == "pixels" and len(v.pred) == int((who_ref >= 0).sum())
    c = confusion_counts(v.pred, v.label)
    assert (c.tp, c.fp, c.fn) == (tp, fp, fn)
    assert c.ignored == 0
    # the strays got no pixel: fewer pixels than points
    assert len(v.pred) < len(scan)


def test_official_labels_count_bright_110_and_instance_bits_as_negatives():
    scan, pts4, word = hand_built_scan()
    v = scored_view("lisnownet_official", scan, np.ones(len(scan), bool))
    who = official_pixel_winners(scan.xyz, WADS64.elevation_table(), 2048)
    pix = who[who >= 0]
    w, inten = word[pix], pts4[pix, 3]
    expect = (w == 110) & (inten <= 1)
    assert np.array_equal(v.label == 1, expect)
    # pixels whose winner is semantic 110 but bright or with instance bits are negatives, not ignored
    assert np.any(((w & 0xFFFF) == 110) & ~expect) and np.all(v.label[((w & 0xFFFF) == 110) & ~expect] == 0)


def test_pixels_nearest_scores_only_pixel_winners():
    scan, _, _ = hand_built_scan()
    pred = np.zeros(len(scan), bool)
    v = scored_view("pixels_nearest", scan, pred)
    idx = project_scan(scan).pixel_index
    assert int((v.label >= 0).sum()) == int((idx >= 0).sum())
    assert np.array_equal(scored_view("points", scan, pred).label, scan.label)


def test_official_per_frame_uses_population_std():
    counts = [Counts(tp=8, fp=2, fn=2), Counts(tp=3, fp=1, fn=6), Counts(tp=5, fp=5, fn=0)]
    out = official_per_frame(counts)
    p = np.array([0.8, 0.75, 0.5])
    assert out["precision"]["mean"] == pytest.approx(p.mean())
    assert out["precision"]["std"] == pytest.approx(np.sqrt(((p - p.mean()) ** 2).mean()))
    r = np.array([0.8, 3 / 9, 1.0])
    j = np.array([8 / 12, 3 / 10, 5 / 10])
    assert out["score"]["mean"] == pytest.approx((p * r * j).mean())


def test_wads_rejects_bad_protocol_combinations(tmp_path):
    root = _write_wads(tmp_path)
    with pytest.raises(ValueError, match="unknown eval_protocol"):
        snowbench.create_dataset("wads", root=str(root), eval_protocol="nope")
    with pytest.raises(ValueError, match="dedup=True"):
        snowbench.create_dataset("wads", root=str(root), eval_protocol="lisnownet_official", dedup=False)
    with pytest.raises(ValueError, match="lisnownet_relabel"):
        snowbench.create_dataset("wads", root=str(root), eval_protocol="lisnownet_official", lisnownet_relabel=True)


def _write_wads(tmp_path) -> Path:
    scan, pts4, word = hand_built_scan()
    seq = tmp_path / "sequences" / "15"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "labels").mkdir()
    # duplicate a few rows, as real WADS files have dual returns
    raw = np.vstack([pts4, pts4[:40]]).astype(np.float32)
    raw_word = np.concatenate([word, word[:40]]).astype(np.uint32)
    raw.tofile(seq / "velodyne" / "000001.bin")
    raw_word.tofile(seq / "labels" / "000001.label")
    return tmp_path


@pytest.mark.slow
def test_snowbench_run_scores_official_pixels_for_a_classical_filter(tmp_path):
    root = _write_wads(tmp_path)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "snowbench.cli", "run", "--filters", "dror", "--dataset", "wads", "--data-root", str(root),
           "--dataset-param", "eval_protocol=lisnownet_official", "--out", str(out), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    import pandas as pd

    rec = pd.read_csv(out / "records.csv").iloc[0]
    ds = snowbench.create_dataset("wads", root=str(root))
    scan = ds.load(0)
    mask = snowbench.create_filter("dror").predict_snow(scan)
    tp, fp, fn, _ = official_reference(np.c_[scan.xyz, scan.intensity].astype(np.float32),
                                       scan.meta["raw_label"].astype(np.int32), mask)
    assert (int(rec.tp), int(rec.fp), int(rec.fn)) == (tp, fp, fn)
    manifest = json.loads((out / "manifest.json").read_text())
    (dmeta,) = manifest["datasets"].values()
    assert dmeta["protocol"]["eval_protocol"] == "lisnownet_official"
