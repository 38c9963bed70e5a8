"""The numba projection (snowbench._projection_kernels) against the numpy sort it replaced
(tests/projection_reference.py): the same rows, columns and pixel winners, bit for bit, on every
real frame and on random edge cases (ties in range, NaN ranges, empty clouds, elevations beyond
the ring table, the azimuth wrap)."""

from __future__ import annotations

import math

import numpy as np
import projection_reference as ref
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from snowbench.projection import project_points, project_scan, project_subset
from snowbench.sensors import VLP32C, WADS64

TABLES = {64: WADS64.elevation_table(), 32: VLP32C.elevation_table(), 1: np.array([0.0]), 2: np.array([-1.0, 1.0])}


def _same(proj, expected):
    row, col, pix = expected
    np.testing.assert_array_equal(proj.row, row)
    np.testing.assert_array_equal(proj.col, col)
    np.testing.assert_array_equal(proj.pixel_index, pix)
    assert proj.row.dtype == np.int32 and proj.col.dtype == np.int32 and proj.pixel_index.dtype == np.int64


def _real_scans(root, name, **kw):
    from snowbench.registry import datasets

    ds = datasets.create(name, root=root, **kw)
    return [ds.load(i) for i in range(len(ds))]


@pytest.mark.slow
@pytest.mark.parametrize("dedup", [True, False])
def test_real_frames_same_pixels_and_winners(wads_root, cadc_root, dedup):
    scans = _real_scans(wads_root, "wads", dedup=dedup) + _real_scans(cadc_root, "cadc", dedup=dedup)
    assert len(scans) == 19
    for scan in scans:
        table, width = scan.profile.elevation_table(), scan.profile.range_image_width
        proj = project_scan(scan)
        _same(proj, ref.project_points(scan.xyz, table, width))
        # the second pass of LIORNet: the collided points, re-decided among themselves
        members = np.flatnonzero(~proj.chosen())
        assert members.size > 10
        sub = project_subset(proj, scan.xyz, members)
        _same(sub, ref.project_subset(proj.row, proj.col, scan.xyz, members, proj.height, proj.width))
        feats = np.random.default_rng(0).standard_normal((len(scan), 3)).astype(np.float32)
        np.testing.assert_array_equal(proj.image(feats, fill=np.float32(-1)), ref.image(proj.pixel_index, feats, np.float32(-1)))
        np.testing.assert_array_equal(sub.image(feats[members, 0], fill=0.0), ref.image(sub.pixel_index, feats[members, 0], 0.0))


@st.composite
def clouds(draw):
    """Few azimuths and ranges (collisions and exact range ties), elevations near, between and
    beyond the ring table's entries, some points at the origin and on the +-pi wrap."""
    height = draw(st.sampled_from(sorted(TABLES)))
    width = draw(st.sampled_from([2048, 1800, 16, 1]))
    n = draw(st.integers(0, 200))
    table = TABLES[height]
    el = np.asarray(draw(st.lists(st.floats(-90, 90), min_size=1, max_size=6)) + list(table[:3]) + [0.5 * (table[0] + table[-1])])
    az = np.asarray(draw(st.lists(st.floats(-math.pi, math.pi), min_size=1, max_size=6)) + [math.pi, -math.pi, 0.0])
    rr = np.asarray(draw(st.lists(st.floats(0.0, 150.0), min_size=1, max_size=5)))
    pick = draw(arrays(np.int64, (n, 3), elements=st.integers(0, 10**6)))
    e, a, r = np.radians(el[pick[:, 0] % el.size]), az[pick[:, 1] % az.size], rr[pick[:, 2] % rr.size]
    xyz = np.column_stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)])
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    return xyz.astype(dtype), table, width


@settings(max_examples=300, deadline=None)
@given(clouds(), st.data())
def test_random_clouds_same_as_sort(cloud, data):
    xyz, table, width = cloud
    proj = project_points(xyz, table, width)
    _same(proj, ref.project_points(xyz, table, width))
    ring = data.draw(arrays(np.int64, xyz.shape[0], elements=st.integers(0, table.size - 1)))
    _same(project_points(xyz, table, width, ring=ring), ref.project_points(xyz, table, width, ring=ring))
    index = data.draw(arrays(np.int64, data.draw(st.integers(0, 2 * xyz.shape[0])), elements=st.integers(0, max(xyz.shape[0] - 1, 0))))
    if xyz.shape[0] == 0:
        index = index[:0]
    _same(project_subset(proj, xyz, index), ref.project_subset(proj.row, proj.col, xyz, index, proj.height, proj.width))


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 60), st.data())
def test_nan_ranges_in_subset_sort_last(n, data):
    # project_points refuses non-finite points, project_subset does not check them: a NaN range
    # loses to any number and NaNs among themselves keep index order, as in the stable sort.
    xyz = np.zeros((n, 3))
    xyz[:, 0] = data.draw(arrays(np.float64, n, elements=st.sampled_from([1.0, 2.0, 2.0, 5.0])))
    proj = project_points(xyz, TABLES[2], 4)
    bad = data.draw(arrays(np.bool_, n))
    xyz_nan = xyz.copy()
    xyz_nan[bad, 2] = np.nan
    index = np.arange(n)[::-1]
    _same(project_subset(proj, xyz_nan, index), ref.project_subset(proj.row, proj.col, xyz_nan, index, proj.height, proj.width))


def test_empty_cloud():
    proj = project_points(np.zeros((0, 3), np.float32), TABLES[64], 2048)
    assert proj.n_points == 0 and (proj.pixel_index == -1).all()
    assert proj.image(np.zeros((0, 2), np.float32)).shape == (2, 64, 2048)
    assert project_subset(proj, np.zeros((0, 3)), []).n_points == 0


def test_integer_xyz_and_values():
    xyz = np.array([[3, 4, 0], [6, 8, 0], [3, 4, 0], [0, 0, 0]], dtype=np.int16)
    proj = project_points(xyz, TABLES[2], 8)
    _same(proj, ref.project_points(xyz, TABLES[2], 8))
    vals = np.array([10, 20, 30, 40], dtype=np.int64)
    np.testing.assert_array_equal(proj.image(vals, fill=-1), ref.image(proj.pixel_index, vals, -1))
    obj = np.array(["a", "b", "c", "d"])  # not a numba dtype: the numpy indexing path
    np.testing.assert_array_equal(proj.image(obj, fill=""), ref.image(proj.pixel_index, obj, ""))


def test_subset_index_out_of_range_is_an_index_error():
    proj = project_points(np.ones((3, 3)), TABLES[2], 8)
    with pytest.raises(IndexError, match="project_subset"):
        project_subset(proj, np.ones((3, 3)), [0, 3])
    _same(project_subset(proj, np.ones((3, 3)), [-1, 0]),
          ref.project_subset(proj.row, proj.col, np.ones((3, 3)), [2, 0], proj.height, proj.width))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("width", [1, 7, 16, 1800, 2048, 4096, 12_000, 12_001, 40_000])
def test_columns_on_edges_and_axes_match_atan2(width, dtype):
    # The column kernel's polynomial atan2 hands points within 1e-4 columns of an edge to the
    # exact formula: points on every column edge (and 1 ulp around it), on the axes, at signed
    # zeros and at the origin must land where numpy's float64 atan2 puts them.
    from snowbench.projection import azimuth_column

    rng = np.random.default_rng(width)
    edges = math.pi * (1.0 - 2.0 * np.arange(min(width, 4096) + 1) / width)  # atan2 of each column edge
    a = np.concatenate([edges, np.nextafter(edges, 10), np.nextafter(edges, -10), rng.uniform(-math.pi, math.pi, 200_000)])
    r = rng.choice([1e-3, 1.0, 37.5, 150.0], a.size)
    xyz = np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)])
    axes = np.array([[0.0, 0.0, 0], [-0.0, 0.0, 0], [0.0, -0.0, 0], [-0.0, -0.0, 0], [1, 0, 0], [-1, 0, 0], [-1, -0.0, 0],
                     [0, 1, 0], [0, -1, 0], [1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0], [1e-30, -1e-30, 0]])
    xyz = np.concatenate([xyz, axes]).astype(dtype)
    proj = project_points(xyz, TABLES[1], width, ring=np.zeros(len(xyz), np.int64))
    np.testing.assert_array_equal(proj.col, azimuth_column(xyz, width))


def test_atan_polynomial_error_is_within_the_bound_the_margin_assumes():
    from snowbench import _projection_kernels as k

    t = np.linspace(0.0, 1.0, 4_000_001)  # step 2.5e-7: the error moves < 1e-13 rad between nodes
    t2 = t * t
    poly = np.zeros_like(t)
    for c in k._ATAN[::-1]:
        poly = poly * t2 + c
    err = np.abs(t * poly - np.arctan(t)).max()
    assert 3e-8 < err < k._ATAN_ERROR  # 3.8e-8: the coefficients are those of the docstring
    assert k._ATAN_ERROR * k._POLYNOMIAL_MAX_WIDTH / (2 * math.pi) < k._EDGE
