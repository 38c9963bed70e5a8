"""The sensor-profile registry: a third party adds a profile in one call and every reader finds it.

This test is the walk-through of the "a sensor profile" row of docs/architecture.md.
"""

from __future__ import annotations

import numpy as np
import pytest

from snowbench.dataset import DatasetError
from snowbench.registry import datasets
from snowbench.sensors import (
    PROFILES,
    WADS64,
    SensorProfile,
    SensorProfileError,
    UnknownProfileError,
    get_profile,
    register_sensor,
    unregister_sensor,
)

# An 8-ring toy sensor (not a real data sheet): uneven elevations so that a ring mix-up shows.
TABLE = (-18.0, -11.0, -6.5, -3.0, -1.2, 0.4, 2.5, 7.0)


@pytest.fixture
def toy8():
    prof = register_sensor("toy8-test", elevation_deg=TABLE, azimuth_resolution_deg=0.4, mounting_height_m=1.5,
                           max_range_m=80.0, intensity_scale="raw255", notes="test profile")
    yield prof
    unregister_sensor("toy8-test")


def _sweep(table, n_az=300, seed=0):
    """Points on every ring of ``table`` at random ranges and azimuths, and their ring index."""
    rng = np.random.default_rng(seed)
    ring = np.repeat(np.arange(len(table)), n_az)
    az = rng.uniform(-np.pi, np.pi, ring.size)
    r = rng.uniform(3.0, 50.0, ring.size)
    el = np.radians(np.asarray(table))[ring]
    xyz = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
    return xyz.astype(np.float32), ring


def test_registered_profile_reaches_get_profile_and_readers(toy8, tmp_path):
    assert get_profile("toy8-test") is toy8 and PROFILES["toy8-test"] is toy8
    assert toy8.n_rings == 8 and toy8.intensity_max == 255.0
    xyz, ring = _sweep(TABLE)
    pts = np.column_stack([xyz, np.arange(len(xyz)) % 50]).astype(np.float32)
    pts.tofile(tmp_path / "000000.bin")
    ds = datasets.create("kitti", root=tmp_path, sensor="toy8-test", dedup=False)
    scan = ds.load(0)
    assert scan.profile is toy8 and ds.protocol()["sensor"] == "toy8-test"
    # Independent ring assignment: brute-force nearest table entry of asin(z / r).
    x = scan.xyz.astype(np.float64)
    el = np.degrees(np.arcsin(x[:, 2] / np.linalg.norm(x, axis=1)))
    brute = np.argmin(np.abs(el[:, None] - np.asarray(TABLE)[None, :]), axis=1)
    assert np.array_equal(scan.ring, brute) and np.array_equal(brute, ring)


def test_synthetic_generator_takes_a_registered_profile(toy8):
    from snowbench.datasets.synth_generator import generate_points

    pts, sem, ring = generate_points(3, 1.0, "toy8-test")
    assert ring.max() < 8 and pts.shape[1] == 4 and len(pts) == len(sem) > 0
    x = pts[:, :3].astype(np.float64)
    el = np.degrees(np.arcsin(x[:, 2] / np.linalg.norm(x, axis=1)))
    assert np.abs(el - np.asarray(TABLE)[ring]).max() < 1e-3  # every point on its ring's cone


def test_ready_profile_and_refusals(toy8):
    other = WADS64.with_(name="wads64-copy")
    try:
        assert register_sensor("wads64-copy", other) is other
        with pytest.raises(SensorProfileError, match="taken"):
            register_sensor("wads64-copy", other)
    finally:
        unregister_sensor("wads64-copy")
    with pytest.raises(SensorProfileError, match="taken"):
        register_sensor("wads64", WADS64)
    with pytest.raises(SensorProfileError, match="reserved"):
        register_sensor("generic", elevation_deg=TABLE, azimuth_resolution_deg=0.2, mounting_height_m=1,
                        max_range_m=50, intensity_scale="unit")
    with pytest.raises(SensorProfileError, match="named 'wads64'"):
        register_sensor("another", WADS64)
    with pytest.raises(SensorProfileError, match="ascending"):
        register_sensor("bad-table", elevation_deg=(1.0, 0.0), azimuth_resolution_deg=0.2, mounting_height_m=1,
                        max_range_m=50, intensity_scale="unit")
    with pytest.raises(SensorProfileError, match="either profile= or"):
        register_sensor("neither")
    with pytest.raises(SensorProfileError, match="built in"):
        unregister_sensor("vlp32c")
    assert isinstance(toy8, SensorProfile) and "bad-table" not in PROFILES


def test_unknown_name_is_one_line_listing_known(toy8, tmp_path):
    with pytest.raises(UnknownProfileError) as info:
        get_profile("hdl64")
    msg = str(info.value)
    assert "\n" not in msg and "'hdl64'" in msg
    assert msg.endswith("known: " + ", ".join(sorted(PROFILES)))
    assert "toy8-test" in msg and "wads64" in msg and "vlp32c" in msg
    np.zeros((10, 4), np.float32).tofile(tmp_path / "000000.bin")
    with pytest.raises(DatasetError, match="unknown sensor profile 'hdl64'; known: .*toy8-test"):
        datasets.create("kitti", root=tmp_path, sensor="hdl64")
