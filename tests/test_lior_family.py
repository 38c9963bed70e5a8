"""LIOR, D-LIOR and DDIOR against brute-force references written from their definitions.

The references use numpy pairwise distances (float64) on small clouds, so they share no code
with the filters' kd-tree path; masks must be exactly equal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from snowbench.filters.ddior import DDIOR, ddior_alpha
from snowbench.filters.dlior import DLIOR, coordinate_sample, fit_envelope
from snowbench.filters.lior import LIOR

import snowbench
from snowbench import MissingInputError, Scan
from snowbench.base import FilterParamError
from snowbench.sensors import VLP32C, WADS64
from snowbench.testing import parametrize_with_checks

# ---------------------------------------------------------------------------------------------
# brute-force references


def pairwise(xyz):
    p = np.asarray(xyz, dtype=np.float64)  # (N, 3)
    return np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))  # (N, N) float64


def lior_reference(xyz, inten, *, th, comparison="lt", r_det=71.235, radius=0.1, k=3, count_self=True):
    """LIOR from its definition: candidate iff I < th(r) and r < R_det; a candidate with >= k
    points strictly within R (itself counted iff count_self) is restored."""
    xyz = np.asarray(xyz, dtype=np.float64)
    r = np.linalg.norm(xyz, axis=1)
    th = np.broadcast_to(np.asarray(th, dtype=np.float64), r.shape)
    below = inten < th if comparison == "lt" else inten <= th
    cand = below & (r < r_det)
    d = pairwise(xyz)
    within = d < np.asarray(radius, dtype=np.float64).reshape(-1, 1)  # scalar or one radius per point
    if not count_self:
        np.fill_diagonal(within, False)
    counts = within.sum(1)
    return cand & (counts < k)


def ddior_reference(xyz, inten_raw, k=5):
    """DDIOR as in docs/sources.md#ddior: d_i = mean distance to the k nearest other points; mu = mean d_i;
    alpha(r) from the table; inlier iff d_i < (alpha + 0.1 I) mu r."""
    xyz = np.asarray(xyz, dtype=np.float64)
    d = pairwise(xyz)
    np.fill_diagonal(d, np.inf)  # exclude the point itself (not a duplicate of it)
    di = np.sort(d, axis=1)[:, :k].mean(1)
    mu = di.mean()
    r = np.linalg.norm(xyz, axis=1)
    table = [0.016, 0.018, 0.020, 0.022, 0.024, 0.026, 0.028, 0.030, 0.032, 0.034]
    alpha = np.array([table[min(int(rr // 10), 9)] for rr in r])
    return ~(di < (alpha + 0.1 * np.asarray(inten_raw, dtype=np.float64)) * mu * r)


def random_scene(seed, n=400, box=4.0, centre=(5.0, 0.0, 0.0), imax=6, jitter=0.03):
    rng = np.random.default_rng(seed)
    xyz = (rng.random((n, 3)) - 0.5) * box + np.asarray(centre)
    # clusters so that some candidates have neighbours within 0.1 m
    xyz[: n // 4] = xyz[: n // 8].repeat(2, axis=0)[: n // 4] + rng.normal(0, jitter, (n // 4, 3))
    inten = rng.integers(0, imax, n).astype(np.float32)
    return xyz.astype(np.float32), inten


def wads_scan(wads_root, frame="042223"):
    seq = wads_root / "sequences" / "36"
    pts = np.fromfile(seq / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)
    lab = np.fromfile(seq / "labels" / f"{frame}.label", dtype=np.uint32) & 0xFFFF
    uniq, first = np.unique(pts, axis=0, return_index=True)
    return Scan(xyz=uniq[:, :3], intensity=uniq[:, 3], intensity_scale="raw255",
                label=(lab[first] == 110).astype(np.int8), profile=WADS64, source_id=f"wads/36/{frame}")


def wads_crop(wads_root):
    full = wads_scan(wads_root)
    x, y = full.xyz[:, 0], full.xyz[:, 1]
    sel = (x > 4.0) & (x < 10.0) & (y > -3.0) & (y < 0.0)  # ~960 points, about half snow
    crop = full.subset(np.flatnonzero(sel))
    assert 500 < len(crop) < 4000, len(crop)  # small enough for pairwise references
    return crop


# ---------------------------------------------------------------------------------------------
# LIOR


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("count_self", [True, False])
@pytest.mark.parametrize("comparison", ["lt", "le"])
def test_lior_matches_bruteforce_random(seed, count_self, comparison):
    xyz, inten = random_scene(seed)
    scan = Scan(xyz=xyz, intensity=inten, profile=WADS64)
    f = LIOR(ris_count_self=count_self, intensity_comparison=comparison)
    ref = lior_reference(xyz, inten, th=2.0, comparison=comparison, count_self=count_self)
    assert 0 < ref.sum() < len(ref)
    np.testing.assert_array_equal(f.predict_snow(scan), ref)


@pytest.mark.parametrize("seed", range(3))
def test_lior_physics_threshold_matches_bruteforce(seed):
    xyz, inten = random_scene(seed, centre=(30.0, 0.0, 0.0), box=20.0, imax=20)
    scan = Scan(xyz=xyz, intensity=inten, profile=WADS64)
    r = np.linalg.norm(xyz.astype(np.float64), axis=1)
    th = 0.0469 * 126455 / r ** 2  # 4DenoiseNet's instance of C * rho * cos(theta) / r^2
    ref = lior_reference(xyz, inten, th=th, r_det=40.0)
    f = LIOR(intensity_threshold_mode="physics", snow_detection_range_m=40.0)
    np.testing.assert_allclose(f.threshold(scan), th, rtol=1e-6)
    assert 0 < ref.sum()
    np.testing.assert_array_equal(f.predict_snow(scan), ref)


def test_lior_matches_bruteforce_on_real_wads_crop(wads_root):
    crop = wads_crop(wads_root)
    xyz, inten = np.asarray(crop.xyz), np.asarray(crop.intensity)
    for count_self in (True, False):
        ref = lior_reference(xyz, inten, th=2.0, count_self=count_self)
        got = LIOR(ris_count_self=count_self).predict_snow(crop)
        assert ref.sum() > 20
        np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("seed", range(3))
def test_lior_range_scaled_ris_matches_bruteforce(seed):
    rng = np.random.default_rng(50 + seed)
    centres = rng.uniform([15, -20, -2], [60, 20, 2], (100, 3))
    triplets = centres.repeat(3, axis=0) + rng.normal(0, 0.12, (300, 3))  # spacing ~0.2 m
    lone = rng.uniform([15, -20, -2], [60, 20, 2], (150, 3))
    xyz = np.vstack([triplets, lone]).astype(np.float32)
    inten = rng.integers(0, 4, len(xyz)).astype(np.float32)
    scan = Scan(xyz=xyz, intensity=inten, profile=WADS64)
    rxy = np.linalg.norm(xyz.astype(np.float64)[:, :2], axis=1)
    radius = np.maximum(0.1, 3.0 * rxy * math.radians(0.2)).astype(np.float32)  # float32 as the filter
    ref = lior_reference(xyz, inten, th=2.0, radius=radius)
    f = LIOR(ris_radius_mode="range")
    np.testing.assert_allclose(f.ris_radius(scan, np.arange(len(scan))), radius, rtol=1e-6)
    assert ref.sum() != lior_reference(xyz, inten, th=2.0).sum()  # the variant changes decisions here
    np.testing.assert_array_equal(f.predict_snow(scan), ref)
    with pytest.raises(MissingInputError, match="profile"):
        f.predict_snow(scan.with_(profile=None))
    np.testing.assert_array_equal(LIOR(ris_radius_mode="range", azimuth_resolution_deg=0.2)
                                  .predict_snow(scan.with_(profile=None)), ref)


def test_range_scaled_ris_restores_far_sparse_structure():
    # A low-intensity wall at 40 m sampled at the sensor's own spacing (0.2 deg -> 0.14 m):
    # a fixed 0.1 m RIS sees no neighbours and removes it; the range-scaled radius keeps it.
    step = 40.0 * math.radians(0.2)
    az = np.arange(-50, 50) * math.radians(0.2)
    rows = []
    for z in np.arange(0.0, 1.0, 0.2):
        rows.append(np.column_stack([40.0 * np.cos(az), 40.0 * np.sin(az), np.full(len(az), z)]))
    xyz = np.vstack(rows).astype(np.float32)
    scan = Scan(xyz=xyz, intensity=np.zeros(len(xyz), np.float32), profile=WADS64)
    assert step > 0.1
    assert LIOR().predict_snow(scan).all()
    assert not LIOR(ris_radius_mode="range").predict_snow(scan).any()
    assert not DLIOR().predict_snow(scan).any()


def test_lior_boundaries_exact():
    # Points exactly at the radius do not count (strictly within); exactly at R_det are not candidates;
    # exactly at I_th: candidate only with "le". Offsets of 0.5 m are exact in float32.
    base = np.array([10.0, 0.0, 0.0], np.float32)
    xyz = np.stack([base, base + [0.5, 0, 0], base + [0, 0.5, 0], base + [0, 0, 0.25],
                    [71.0, 0, 0], [64.0, 0.0, 0.0]]).astype(np.float32)
    inten = np.array([0, 9, 9, 9, 0, 2], np.float32)
    scan = Scan(xyz=xyz, intensity=inten)
    # radius 0.5: point 0 has itself + point 3 strictly inside, points 1 and 2 exactly on the sphere
    f = LIOR(ris_radius_m=0.5, ris_min_neighbors=3, snow_detection_range_m=71.0)
    m = f.predict_snow(scan)
    assert m[0] and not m[4]  # 2 < 3 within R -> snow; r == R_det -> not a candidate
    assert not m[5]  # I == 2 is not < 2
    assert LIOR(ris_radius_m=0.5, snow_detection_range_m=71.0, intensity_comparison="le").predict_snow(scan)[5]
    assert not LIOR(ris_radius_m=0.5001, snow_detection_range_m=71.0).predict_snow(scan)[0]  # now 4 within


def test_ris_restores_clusters_and_removes_isolated():
    rng = np.random.default_rng(7)
    g = np.arange(0.0, 1.0, 0.04)
    wall = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    wall = np.column_stack([np.full(len(wall), 6.0), wall[:, 0] - 0.5, wall[:, 1]])  # dense patch at 6 m
    flakes = np.column_stack([rng.uniform(2, 12, 60), rng.uniform(-8, 8, 60), rng.uniform(-1, 2, 60)])
    bright = flakes[:20] + [0.0, 0.0, 5.0]  # isolated but bright
    far = np.column_stack([np.full(10, 80.0), np.arange(10) * 2.0, np.zeros(10)])  # beyond R_det
    xyz = np.vstack([wall, flakes, bright, far]).astype(np.float32)
    inten = np.concatenate([np.zeros(len(wall)), np.zeros(60), np.full(20, 40.0), np.zeros(10)]).astype(np.float32)
    scan = Scan(xyz=xyz, intensity=inten, profile=WADS64)
    m = LIOR().predict_snow(scan)
    nw = len(wall)
    assert not m[:nw].any(), "RIS must restore the dense low-intensity patch"
    assert m[nw:nw + 60].all(), "isolated low-intensity points are snow"
    assert not m[nw + 60:].any(), "bright points and points beyond R_det are kept"
    # without RIS (k = 0 never... k large) the wall would be removed: RIS is what saves it
    assert LIOR(ris_min_neighbors=10_000).predict_snow(scan)[:nw].all()


def test_lior_score_is_consistent_with_mask(wads_root):
    scan = wads_crop(wads_root)
    f = LIOR()
    mask, score = f.predict_with_score(scan)
    np.testing.assert_array_equal(mask, score > 0)
    np.testing.assert_array_equal(f.score_snow(scan), score)
    # thresholding the score at t >= 0 equals LIOR with I_th lowered by t
    t = 1.0
    np.testing.assert_array_equal(score > t, LIOR(intensity_threshold=1.0).predict_snow(scan))


def test_cadc_unit_intensity_uses_unit_thresholds(cadc_root):
    path = sorted((cadc_root / "2019_02_27" / "0009" / "raw" / "lidar_points_corrected" / "data").glob("*.bin"))[0]
    p = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    p = np.unique(p, axis=0)
    unit = Scan(xyz=p[:, :3], intensity=p[:, 3], intensity_scale="unit", profile=VLP32C, source_id="cadc")
    assert float(unit.intensity.max()) <= 1.0
    raw = unit.with_(intensity=unit.intensity_as("raw255"), intensity_scale="raw255")
    f = LIOR()
    np.testing.assert_allclose(f.threshold(unit), 2.0 / 255.0)
    np.testing.assert_array_equal(f.predict_snow(unit), LIOR(intensity_threshold=2.0 / 255.0).predict_snow(unit))
    # the same return strength on either scale gives the same decisions
    np.testing.assert_array_equal(f.predict_snow(unit), f.predict_snow(raw))
    # the raw constant applied to unit data would flag far more points
    assert LIOR(intensity_threshold=2.0).predict_snow(unit).sum() > 2 * f.predict_snow(unit).sum()
    phys = LIOR(intensity_threshold_mode="physics")
    np.testing.assert_allclose(phys.threshold(unit), phys.threshold(raw) / 255.0, rtol=1e-6)
    # DDIOR's 0.1*I term is applied on the raw scale for both
    np.testing.assert_array_equal(DDIOR().predict_snow(unit), DDIOR().predict_snow(raw))
    d = DLIOR()
    np.testing.assert_array_equal(d.predict_snow(unit), DLIOR().predict_snow(raw))


# ---------------------------------------------------------------------------------------------
# DDIOR


def test_ddior_alpha_steps():
    r = np.array([0.0, 9.99, 10.0, 10.01, 19.99, 20.0, 45.0, 89.99, 90.0, 150.0])
    left = ddior_alpha(r)
    np.testing.assert_allclose(left, [0.016, 0.016, 0.018, 0.018, 0.018, 0.020, 0.024, 0.032, 0.034, 0.034])
    right = ddior_alpha(r, closed="right")
    np.testing.assert_allclose(right, [0.016, 0.016, 0.016, 0.018, 0.018, 0.018, 0.024, 0.032, 0.032, 0.034])


@pytest.mark.parametrize("seed", range(4))
def test_ddior_matches_bruteforce_random(seed):
    rng = np.random.default_rng(100 + seed)
    xyz = (rng.normal(0, 1, (300, 3)) * [15, 15, 1]).astype(np.float32)  # ranges 0..~50 m
    inten = rng.integers(0, 3, 300).astype(np.float32)
    scan = Scan(xyz=xyz, intensity=inten)
    ref = ddior_reference(xyz, inten)
    assert 0 < ref.sum() < len(ref)
    mask, score = DDIOR().predict_with_score(scan)
    np.testing.assert_array_equal(mask, ref)
    np.testing.assert_array_equal(mask, score >= 0)


def test_ddior_matches_bruteforce_on_real_wads_crop(wads_root):
    crop = wads_crop(wads_root)
    ref = ddior_reference(crop.xyz, crop.intensity)
    assert 0 < ref.sum() < len(ref)
    np.testing.assert_array_equal(DDIOR().predict_snow(crop), ref)


def test_ddior_intensity_term_scale():
    rng = np.random.default_rng(3)
    xyz = (rng.normal(0, 1, (200, 3)) * [10, 10, 1]).astype(np.float32)
    raw = rng.integers(0, 4, 200).astype(np.float32)
    s_raw = Scan(xyz=xyz, intensity=raw, intensity_scale="raw255")
    s_unit = Scan(xyz=xyz, intensity=raw / 255.0, intensity_scale="unit")
    np.testing.assert_array_equal(DDIOR().predict_snow(s_unit), DDIOR().predict_snow(s_raw))
    # "unit": 0.1 applied to unit intensity, i.e. the raw rule with the coefficient divided by 255
    np.testing.assert_array_equal(DDIOR(intensity_term_scale="unit").predict_snow(s_raw),
                                  DDIOR(intensity_coefficient=0.1 / 255.0).predict_snow(s_raw))


# ---------------------------------------------------------------------------------------------
# D-LIOR


def dlior_frame(seed, flake_intensity, n_flakes=300):
    """A frame with a bright dense wall and isolated flakes of a given raw intensity."""
    rng = np.random.default_rng(seed)
    g = np.arange(0.0, 4.0, 0.05)
    yy, zz = np.meshgrid(g - 2.0, g - 1.0)
    wall = np.column_stack([np.full(yy.size, 15.0), yy.ravel(), zz.ravel()])
    rr = np.exp(rng.uniform(np.log(2.0), np.log(12.0), n_flakes))
    az = rng.uniform(-np.pi, np.pi, n_flakes)
    flakes = np.column_stack([rr * np.cos(az), rr * np.sin(az), rng.uniform(-0.5, 0.5, n_flakes)])
    xyz = np.vstack([wall, flakes]).astype(np.float32)
    inten = np.concatenate([np.full(len(wall), 60.0),
                            np.clip(np.round(flake_intensity + rng.normal(0, 0.3, n_flakes)), 0, 255)])
    return Scan(xyz=xyz, intensity=inten.astype(np.float32), profile=WADS64, source_id=f"synthetic/{seed}")


def test_dlior_deterministic_and_reset_replays_identically(wads_root):
    frames = [wads_scan(wads_root, f) for f in ("042223", "042224", "042225")]
    f = snowbench.create_filter("dlior")
    f.reset()
    first = [f.predict_snow(s) for s in frames]
    state1 = (f.fit_intercept_, f.fit_slope_, f.frames_fitted_)
    assert state1[2] == 3
    f.reset()
    assert f.fit_intercept_ is None and f.frames_fitted_ == 0
    second = [f.predict_snow(s) for s in frames]
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)
    assert (f.fit_intercept_, f.fit_slope_, f.frames_fitted_) == state1
    # a brand-new instance (no reset called) behaves like a reset one
    fresh = DLIOR()
    np.testing.assert_array_equal(fresh.predict_snow(frames[0]), first[0])
    # recall/precision on real snow are those of a working filter, not a degenerate one
    lab = frames[0].label == 1
    tp = (first[0] & lab).sum()
    assert tp / lab.sum() > 0.6 and tp / first[0].sum() > 0.6


def test_dlior_threshold_adapts_across_frames_with_ema():
    f = DLIOR(smoothing=0.5)
    dark = [dlior_frame(i, 0.0) for i in range(3)]
    bright = [dlior_frame(10 + i, 20.0) for i in range(4)]
    probe = Scan(xyz=np.array([[6.0, 0, 0]], np.float32), intensity=np.zeros(1, np.float32), profile=WADS64)
    expected = None
    for s in dark:
        fit = DLIOR(smoothing=0.5).frame_fit(s)  # this frame's own fit, from a stateless copy
        assert fit is not None
        expected = fit if expected is None else tuple(0.5 * e + 0.5 * g for e, g in zip(expected, fit, strict=True))
        f.predict_snow(s)
        assert f.fit_intercept_ == pytest.approx(expected[0]) and f.fit_slope_ == pytest.approx(expected[1])
    t_dark = float(f.dynamic_threshold(probe)[0])
    assert t_dark < 1.0  # flakes of intensity ~0: only I = 0 stays below the threshold
    history = []
    for s in bright:
        f.predict_snow(s)
        history.append(float(f.dynamic_threshold(probe)[0]))
    assert all(b > a for a, b in zip([t_dark] + history[:-1], history, strict=True)), history  # rises frame by frame
    assert history[-1] > 20.0  # converges toward the brighter flakes' envelope
    # with the adapted threshold the bright flakes are snow, the bright wall is not
    s = bright[-1]
    m = f.predict_snow(s)  # same frame again: reuses its threshold, no second update
    assert f.frames_fitted_ == len(dark) + len(bright)
    nw = len(s) - 300
    assert not m[:nw].any() and m[nw:].mean() > 0.9
    # a fixed LIOR misses them
    assert LIOR().predict_snow(s)[nw:].mean() < 0.1


def test_dlior_causal_option_uses_previous_frames_only():
    a, b = dlior_frame(1, 0.0), dlior_frame(2, 20.0)
    causal = DLIOR(use_current_frame=False)
    m_first = causal.predict_snow(a)
    np.testing.assert_array_equal(m_first, LIOR().predict_snow(a))  # no fit yet: fixed fallback
    th_b = causal.dynamic_threshold(b)  # state after frame a only
    m_b = causal.predict_snow(b)
    np.testing.assert_array_equal(m_b, LIOR()._run(b, threshold=th_b)[0])


def test_dlior_mask_is_lior_with_its_threshold(wads_root):
    s = wads_crop(wads_root)
    f = DLIOR()
    m = f.predict_snow(s)
    th = f.dynamic_threshold(s)
    rxy = np.linalg.norm(np.asarray(s.xyz, np.float64)[:, :2], axis=1)
    radius = np.maximum(0.1, 3.0 * rxy * math.radians(0.2)).astype(np.float32)  # "range" RIS, WADS 0.2 deg
    assert (radius > 0.1).any()
    ref = lior_reference(s.xyz, s.intensity, th=th.astype(np.float64), radius=radius)
    np.testing.assert_array_equal(m, ref)


def test_fit_envelope_matches_weighted_polyfit():
    rng = np.random.default_rng(5)
    r = np.exp(rng.uniform(0.0, np.log(70.0), 5000))
    inten = np.maximum(0.0, 500.0 / r ** 2 * rng.lognormal(0, 0.3, 5000))
    edges = np.geomspace(1.0, 71.235, 9)
    a, b = fit_envelope(r, inten, 1.0, edges, 0.9, 5, -4.0, 0.0)
    xs, qs, ws = [], [], []
    for i in range(8):
        sel = (r >= edges[i]) & (r < edges[i + 1])
        if sel.sum() >= 5:
            xs.append(np.log(np.sqrt(edges[i] * edges[i + 1])))
            qs.append(np.quantile(np.log(inten[sel] + 1.0), 0.9))
            ws.append(sel.sum())
    slope, intercept = np.polyfit(xs, qs, 1, w=np.sqrt(ws))
    assert -4.0 < slope < 0.0
    assert (a, b) == (pytest.approx(intercept), pytest.approx(slope))
    # a positive trend is clamped to slope 0 and the intercept becomes the weighted mean
    a2, b2 = fit_envelope(r, r, 1.0, edges, 0.5, 5, -4.0, 0.0)
    assert b2 == 0.0


def test_coordinate_sample_is_order_independent():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 10, (5000, 3)).astype(np.float32)
    sel = coordinate_sample(pts, 4)
    perm = rng.permutation(len(pts))
    np.testing.assert_array_equal(coordinate_sample(pts[perm], 4), sel[perm])
    assert 0.2 < sel.mean() < 0.3


def test_dlior_needs_profile_or_azimuth():
    s = dlior_frame(0, 0.0).with_(profile=None)
    with pytest.raises(MissingInputError, match="profile"):
        DLIOR().predict_snow(s)
    assert DLIOR(azimuth_resolution_deg=0.2).predict_snow(s).shape == (len(s),)


# ---------------------------------------------------------------------------------------------
# shared bad-input behaviour


ALL = [LIOR, DLIOR, DDIOR]


@pytest.mark.parametrize("cls", ALL)
def test_missing_intensity_raises(cls):
    s = Scan(xyz=np.zeros((5, 3), np.float32), profile=WADS64, source_id="noint")
    with pytest.raises(MissingInputError, match="intensity"):
        cls().predict_snow(s)
    assert "intensity" in cls.card.inputs


@pytest.mark.parametrize("cls", ALL)
def test_empty_scan_gives_empty_mask(cls):
    s = Scan(xyz=np.zeros((0, 3), np.float32), intensity=np.zeros(0, np.float32), profile=WADS64)
    m = cls().predict_snow(s)
    assert m.dtype == bool and m.shape == (0,)
    mask, score = cls().predict_with_score(s)
    assert mask.shape == (0,) and score.shape == (0,)


@pytest.mark.parametrize("cls", ALL)
def test_scan_of_only_duplicates(cls):
    base = np.array([[3.0, 1.0, 0.0], [4.0, -1.0, 0.5]], np.float32)
    xyz = np.repeat(base, 10, axis=0)  # 20 points, 2 distinct
    s = Scan(xyz=xyz, intensity=np.zeros(20, np.float32), profile=WADS64)
    with np.errstate(all="raise"):  # no silent NaN / division warnings
        mask, score = cls().predict_with_score(s)
    assert mask.shape == (20,) and np.all(np.isfinite(score) | (score == np.finfo(np.float32).max))
    if cls is LIOR:  # 10 copies >= 3 within R: every point restored, as the definition says
        np.testing.assert_array_equal(mask, lior_reference(xyz, s.intensity, th=2.0))
        assert not mask.any()
    if cls is DDIOR:  # d_i = mu = 0 -> T_i = 0 -> never d_i < T_i: all snow, as the definition says
        assert mask.all()


def test_tiny_cloud_fewer_points_than_k():
    s = Scan(xyz=np.array([[1.0, 0, 0], [2.0, 0, 0]], np.float32), intensity=np.zeros(2, np.float32))
    assert DDIOR().predict_snow(s).all()  # no point has 5 other points: no d_i, snow
    assert LIOR().predict_snow(s).all()


@pytest.mark.parametrize("cls,bad", [
    (LIOR, {"intensity_threshold_mode": "magic"}), (LIOR, {"ris_radius_m": 0.0}),
    (LIOR, {"ris_min_neighbors": 2.5}), (LIOR, {"incidence_cos": 1.5}), (LIOR, {"intensity_comparison": "<"}),
    (LIOR, {"ris_radius_mode": "dynamic"}), (LIOR, {"azimuth_resolution_deg": 0.0}),
    (DDIOR, {"k_neighbors": 0}), (DDIOR, {"intensity_term_scale": "dB"}), (DDIOR, {"range_bin_m": -1}),
    (DLIOR, {"quantile": 1.0}), (DLIOR, {"smoothing": 0.0}), (DLIOR, {"headroom": 0.5}),
    (DLIOR, {"slope_min": 1.0, "slope_max": 0.0}), (DLIOR, {"sample_stride": 0}),
])
def test_bad_parameters_raise_one_clear_error(cls, bad):
    s = dlior_frame(0, 0.0)
    with pytest.raises(FilterParamError, match=next(iter(bad))):
        cls(**bad).predict_snow(s)


@pytest.mark.parametrize("name,cls", [("lior", LIOR), ("dlior", DLIOR), ("ddior", DDIOR)])
def test_registry_and_params_round_trip(name, cls):
    f = snowbench.create_filter(name)
    assert type(f) is cls and f.card.name == name
    g = cls(**f.get_params())
    assert g.get_params() == f.get_params()
    assert not any(k.endswith("_") for k in f.get_params())


def test_dlior_physics_cap_and_fallback_values():
    s = dlior_frame(0, 0.0)
    f = DLIOR()
    r = s.range.astype(np.float64)
    np.testing.assert_allclose(f.cap(s), 0.0469 * 126455 / r ** 2, rtol=1e-6)
    np.testing.assert_allclose(f.dynamic_threshold(s), 2.0)  # before any fit: LIOR's fixed value
    assert math.isclose(f._eps(s), 1.0)


@parametrize_with_checks([LIOR(), LIOR(intensity_threshold_mode="physics", ris_count_self=False),
                          LIOR(ris_radius_mode="range"), DLIOR(), DLIOR(ris_radius_mode="fixed"),
                          DLIOR(use_current_frame=False), DDIOR(), DDIOR(range_bin_closed="right")])
def test_conformance(filter, check):
    check(filter)
