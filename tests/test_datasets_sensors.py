"""Sensor profiles: ring tables checked against the real files, and the estimators of a generic profile."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from snowbench.sensors import (
    VLP32C,
    WADS64,
    estimate_azimuth_step,
    estimate_mounting_height,
    estimate_profile,
    estimate_ring_table,
    get_profile,
    ring_from_elevation,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
WADS_BIN = sorted((DATA / "wads-mini" / "sequences" / "36" / "velodyne").glob("*.bin"))
CADC_BIN = sorted((DATA / "cadc-mini").glob("*/*/raw/lidar_points_corrected/data/*.bin"))
needs_wads = pytest.mark.skipif(not WADS_BIN, reason=f"real WADS sample scans not found under {DATA}/wads-mini")
needs_cadc = pytest.mark.skipif(not CADC_BIN, reason=f"real CADC sample scans not found under {DATA}/cadc-mini")


def _read(path):
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)  # (N, 4) x, y, z, intensity


def _elevation(xyz):
    xyz = xyz.astype(np.float64)
    return np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))


@pytest.mark.data
@needs_wads
@pytest.mark.parametrize("path", WADS_BIN[:4], ids=lambda p: p.stem)
def test_wads_table_fits_every_raw_point(path):
    pts = _read(path)
    ring, res = ring_from_elevation(pts[:, :3], WADS64.elevation_table())
    assert res.max() < 1e-3
    # Independent check: brute-force nearest table entry agrees with the searchsorted version.
    el = _elevation(pts[:5000, :3])
    brute = np.argmin(np.abs(el[:, None] - WADS64.elevation_table()[None, :]), axis=1)
    assert np.array_equal(brute, ring[:5000])
    assert np.bincount(ring, minlength=64).min() > 0  # all 64 rings occur


@pytest.mark.data
@needs_wads
def test_wads_table_recovered_by_clustering():
    table = estimate_ring_table([_read(p)[:, :3] for p in WADS_BIN[:2]], n_rings=64)
    assert np.abs(table - WADS64.elevation_table()).max() < 1e-3


@pytest.mark.data
@needs_cadc
def test_vlp32c_table_matches_cadc():
    pts = _read(CADC_BIN[0])
    _, res = ring_from_elevation(pts[:, :3], VLP32C.elevation_table())
    assert res.max() < 1e-3
    table = estimate_ring_table(pts[:, :3])
    assert table.size == 32
    assert np.abs(table - VLP32C.elevation_table()).max() < 1e-3


@pytest.mark.data
@needs_wads
@needs_cadc
def test_generic_profile_from_real_scans():
    pw = estimate_profile(_read(WADS_BIN[0])[:, :3], _read(WADS_BIN[0])[:, 3])
    assert pw.name == "generic" and pw.n_rings == 64 and pw.intensity_scale == "raw255"
    assert pw.azimuth_resolution_deg == pytest.approx(0.2, abs=1e-3)
    assert pw.range_image_width == 1800
    pc = estimate_profile(_read(CADC_BIN[0])[:, :3], _read(CADC_BIN[0])[:, 3])
    assert pc.n_rings == 32 and pc.intensity_scale == "unit"
    assert pc.azimuth_resolution_deg == pytest.approx(0.2, abs=1e-3)
    # The built-in mounting heights are per-frame medians of the same estimator.
    assert pw.mounting_height_m == pytest.approx(WADS64.mounting_height_m, abs=0.1)
    assert pc.mounting_height_m == pytest.approx(VLP32C.mounting_height_m, abs=0.1)


def _synthetic_sweep(table, step_deg, height_m, seed=0):
    """Rings x firings hitting a flat ground at -height_m or a cylinder wall at 40 m."""
    rng = np.random.default_rng(seed)
    el = np.radians(np.asarray(table))[:, None]
    az = np.radians(np.arange(0.0, 360.0, step_deg))[None, :] + rng.uniform(0, 1e-6)
    with np.errstate(divide="ignore"):
        r_ground = np.where(el < 0, height_m / np.sin(-el), np.inf)
    r_wall = 40.0 / np.cos(el)
    r = np.minimum(r_ground, r_wall) * np.ones_like(az)
    x = r * np.cos(el) * np.cos(az)
    y = r * np.cos(el) * np.sin(az)
    z = r * np.sin(el) * np.ones_like(az)
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


def test_estimators_on_known_sensor():
    table = [-20.0, -12.5, -7.0, -3.3, -1.0, 0.5, 2.0, 6.0]
    xyz = _synthetic_sweep(table, step_deg=0.35, height_m=1.6)
    est = estimate_ring_table(xyz)
    assert np.allclose(est, table, atol=1e-6)
    assert estimate_azimuth_step(xyz, est) == pytest.approx(0.35, abs=1e-6)
    assert estimate_mounting_height(xyz) == pytest.approx(1.6, abs=1e-3)
    prof = estimate_profile(xyz, np.arange(len(xyz)) % 200)
    assert prof.intensity_scale == "raw255" and prof.range_image_width == round(360 / 0.35)
    # Asking for fewer rings merges the closest clusters.
    assert estimate_ring_table(xyz, n_rings=7).size == 7
    with pytest.raises(ValueError, match="fewer than n_rings"):
        estimate_ring_table(xyz, n_rings=9)


def test_get_profile_generic_hint():
    assert get_profile("wads64") is WADS64
    with pytest.raises(KeyError, match="estimate_profile"):
        get_profile("generic")


def _ring_by_norm(xyz, table):
    """ring_from_elevation as first written: np.linalg.norm, np.where, one expression."""
    xyz = np.asarray(xyz, dtype=np.float64)
    table = np.asarray(table, dtype=np.float64)
    r = np.linalg.norm(xyz, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        elev = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.where(r > 0, r, 1.0), -1.0, 1.0)))
    right = np.clip(np.searchsorted(table, elev), 1, len(table) - 1)
    left = right - 1
    ring = np.where(np.abs(elev - table[left]) <= np.abs(elev - table[right]), left, right)
    return ring.astype(np.int16), np.abs(elev - table[ring])


def _same_bits(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a.view(np.uint8), b.view(np.uint8))


def test_ring_from_elevation_bit_for_bit_as_the_norm_expression():
    rng = np.random.default_rng(8)
    pts = (rng.standard_normal((20000, 3)) * [30, 30, 3]).astype(np.float32)
    pts[:5] = [[0, 0, 0], [0, 0, -1], [1e-30, 0, 1e-30], [np.inf, 0, 1], [3e38, 3e38, 3e38]]
    pts[5:8, 2] = np.nan
    for table in (WADS64.elevation_table(), VLP32C.elevation_table()):
        got, want = ring_from_elevation(pts, table), _ring_by_norm(pts, table)
        assert _same_bits(got[0], want[0]) and _same_bits(got[1], want[1])
        got64 = ring_from_elevation(pts.astype(np.float64), table)
        want64 = _ring_by_norm(pts.astype(np.float64), table)
        assert _same_bits(got64[0], want64[0]) and _same_bits(got64[1], want64[1])


@pytest.mark.data
@needs_wads
def test_ring_from_elevation_bit_for_bit_on_real_frames():
    for path in WADS_BIN:
        xyz = _read(path)[:, :3]
        got, want = ring_from_elevation(xyz, WADS64.elevation_table()), _ring_by_norm(xyz, WADS64.elevation_table())
        assert _same_bits(got[0], want[0]) and _same_bits(got[1], want[1]), path.name
