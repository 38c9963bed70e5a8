"""numba kernels of :mod:`snowbench.projection`: one pass over the points, no sort.

The numpy formulation (a stable ``lexsort`` of every point by pixel, then range) cost about
37 ms per 64 x 2048 WADS frame on a 2-core AMD EPYC; these kernels do the same in three
loops over the points (rows, columns, winners; one fused loop measured several times slower),
the last in point order, keeping the current winner of each pixel:

- ring: the nearest entry of the ascending elevation table to ``asin(z / r)`` in degrees (the
  same float64 operations, in the same order, as :func:`snowbench.sensors.ring_from_elevation`;
  ties between two entries go to the lower one, elevations beyond the table to its end ring);
- column: ``floor((1 - 0.5 * (atan2(y, x) / pi + 1)) * W) mod W`` in float64, as
  :func:`snowbench.projection.azimuth_column`; a polynomial atan2 on SIMD lanes first, the
  exact formula only where a point lies within 1e-4 columns of a column edge (2.3 against 5.1 ms
  per WADS frame on that machine);
- winner of a pixel: a later point replaces the current one only when its range is strictly
  smaller, so equal ranges keep the lower index, which is what the stable sort gave. The ranges
  are computed by numpy beforehand (:func:`snowbench.projection.point_ranges`, the einsum the
  sort used): summing the squares in another order moves about one range in nine by 1 ulp,
  which swaps the winner of near-ties. A NaN
  range (only :func:`~snowbench.projection.project_subset` can see one) sorted last there, so
  here it never replaces a number and a number always replaces it.

``tests/test_projection_fast.py`` checks pixels and winners against the sort on every real
frame and on random edge cases. Compiled on first use and cached on disk (``cache=True``,
``tools/warm_numba.py`` compiles them after ``make setup``); only :mod:`snowbench.projection`
imports this module, on first use, so ``import snowbench`` never imports numba.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_RAD2DEG = 180.0 / math.pi  # numpy's degrees(): x * (180 / pi)


@njit(cache=True, nogil=True)
def _nearest_ring(elev, table):
    """Index of the table entry nearest ``elev`` (ties to the lower entry), as ring_from_elevation."""
    n = table.shape[0]
    if n == 1:
        return 0
    # searchsorted(table, elev, side="left") of a strictly ascending table = the number of
    # entries below elev; counted over the whole table (vectorised, no branch): consecutive
    # points jump between rings, and a binary search's mispredicted branches cost 20x more.
    lo = 0
    for k in range(n):
        lo += table[k] < elev
    right = min(max(lo, 1), n - 1)
    left = right - 1
    return left if abs(elev - table[left]) <= abs(elev - table[right]) else right


@njit(cache=True, nogil=True)
def _column(x, y, width):
    az = math.atan2(y, x)
    c = np.int64(math.floor((1.0 - 0.5 * (az / math.pi + 1.0)) * width))
    c = c % width  # Python modulo in numba: non-negative for width > 0
    return c


@njit(cache=True, nogil=True)
def _take(pixel_index, best, p, i, r):
    """Point i with range r takes pixel p when the pixel is empty or r beats its winner."""
    j = pixel_index[p]
    if j < 0 or r < best[p] or (best[p] != best[p] and r == r):
        pixel_index[p] = i
        best[p] = r


@njit(cache=True, nogil=True)
def rows_kernel(xyz, table, height):
    """Row (H - 1 - ring) of every point, the ring nearest its elevation ``asin(z / r)`` in degrees."""
    n = xyz.shape[0]
    row = np.empty(n, np.int32)
    for i in range(n):
        x = np.float64(xyz[i, 0])
        y = np.float64(xyz[i, 1])
        z = np.float64(xyz[i, 2])
        r = math.sqrt(x * x + y * y + z * z)
        s = z / (r if r > 0 else 1.0)
        s = min(max(s, -1.0), 1.0)
        row[i] = (height - 1) - _nearest_ring(math.asin(s) * _RAD2DEG, table)
    return row


# atan(t) on [0, 1] as the odd polynomial of Abramowitz & Stegun 4.4.49; its largest error on a
# dense grid of [0, 1] is 3.8e-8 rad (tests/test_projection_fast.py checks < _ATAN_ERROR).
_ATAN = (0.9999993329, -0.3332985605, 0.1994653599, -0.1390853351,
         0.0964200441, -0.0559098861, 0.0218612288, -0.0040540580)
_A1, _A3, _A5, _A7, _A9, _A11, _A13, _A15 = _ATAN
_ATAN_ERROR = 5e-8  # rad, the bound the margin below is set for
#: Distance, in columns, from a column edge within which the polynomial's column is not trusted
#: and :func:`_column` decides: _ATAN_ERROR is 5e-8 * W / (2 pi) columns (1.6e-5 at W = 2048);
#: the exact formula's own float64 rounding is ~1e-12 columns.
_EDGE = 1e-4
#: The widest image the margin covers (5e-8 * 12,000 / (2 pi) = 9.5e-5 columns < _EDGE).
_POLYNOMIAL_MAX_WIDTH = 12_000


@njit(cache=True, nogil=True, error_model="numpy", fastmath={"arcp", "contract"})
def _columns_polynomial(xyz, width, col, near):
    """col[i] = the column of point i from a polynomial atan2 (branch-free, so the loop runs on
    SIMD lanes), and near[i] = 1 where that column cannot be trusted: within :data:`_EDGE` of a
    column edge, x = y = 0, or NaN. Only multiplication by a reciprocal and fused multiply-adds
    are allowed beyond IEEE arithmetic ("arcp", "contract": no NaN or infinity assumptions);
    they move the result by a few ulp, far inside the error bound."""
    w = np.float64(width)
    inv_pi = 1.0 / math.pi
    for i in range(xyz.shape[0]):
        x = np.float64(xyz[i, 0])
        y = np.float64(xyz[i, 1])
        ax = abs(x)
        ay = abs(y)
        hi = max(ax, ay)
        t = min(ax, ay) / hi  # in [0, 1]; NaN at x = y = 0 (flagged below)
        t2 = t * t
        a = t * (_A1 + t2 * (_A3 + t2 * (_A5 + t2 * (_A7 + t2 * (_A9 + t2 * (_A11 + t2 * (_A13 + t2 * _A15)))))))
        a = (0.5 * math.pi - a) if ay > ax else a  # atan2's octant folding
        a = (math.pi - a) if x < 0 else a
        a = -a if y < 0 else a
        p = (1.0 - 0.5 * (a * inv_pi + 1.0)) * w
        f = math.floor(p)
        frac = p - f
        ok = (frac > _EDGE) & (frac < 1.0 - _EDGE) & (hi > 0)
        c = np.int32(f if ok else 0.0)  # int32: AVX2 has no packed float64 -> int64 conversion
        c = c + width if c < 0 else c
        c = c - width if c >= width else c
        col[i] = c
        near[i] = not ok


@njit(cache=True, nogil=True)
def columns_kernel(xyz, width):
    """Column of every point (:func:`snowbench.projection.azimuth_column`, the float64 formula
    with ``atan2``), in two passes: :func:`_columns_polynomial` for every point, then the exact
    formula for the few points it flags (187 of 124,791 points, 1.5e-3, on WADS frame 042231). The polynomial's error (< 5e-8
    rad) is below the flagged margin for widths up to :data:`_POLYNOMIAL_MAX_WIDTH` (wider
    images take the exact formula for every point), so every other point's column is the
    exact one."""
    n = xyz.shape[0]
    col = np.empty(n, np.int32)
    near = np.empty(n, np.uint8)
    if width <= _POLYNOMIAL_MAX_WIDTH:
        _columns_polynomial(xyz, np.int32(width), col, near)
    else:  # columns too narrow for the polynomial's margin: the exact formula everywhere
        near[:] = 1
    for i in range(n):
        if near[i]:
            col[i] = _column(np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), width)
    return col


@njit(cache=True, nogil=True)
def points_winners_kernel(rng, row, col, height, width):
    """Pixel winners (H*W,) int64 of points with float64 ranges ``rng`` (N,) and the given rows
    and columns (nearest wins). The ranges come from numpy (:func:`snowbench.projection.point_ranges`),
    so they are the very values the stable sort used to order."""
    pixel_index = np.full(height * width, -1, np.int64)
    best = np.empty(height * width, np.float64)
    for i in range(rng.shape[0]):
        _take(pixel_index, best, np.int64(row[i]) * width + col[i], i, rng[i])
    return pixel_index


@njit(cache=True, nogil=True)
def subset_kernel(row, col, sub_rng, index, height, width):
    """Rows, columns and pixel winners of the points ``index`` (M,), in ``index`` order (rows and
    columns taken over from the full projection; ``sub_rng`` (M,) float64, the ranges of those
    points, deciding: nearest wins)."""
    m = index.shape[0]
    sub_row = np.empty(m, np.int32)
    sub_col = np.empty(m, np.int32)
    pixel_index = np.full(height * width, -1, np.int64)
    best = np.empty(height * width, np.float64)
    for k in range(m):
        i = index[k]
        rr = row[i]
        cc = col[i]
        sub_row[k] = rr
        sub_col[k] = cc
        _take(pixel_index, best, np.int64(rr) * width + cc, k, sub_rng[k])
    return sub_row, sub_col, pixel_index


@njit(cache=True, nogil=True)
def gather_kernel(values, pixel_index, out):
    """``out[c, p] = values[pixel_index[p], c]`` for every pixel with a winner (``out`` (C, H*W)
    holds the fill value elsewhere)."""
    nc = values.shape[1]
    for p in range(pixel_index.shape[0]):
        j = pixel_index[p]
        if j >= 0:
            for c in range(nc):
                out[c, p] = values[j, c]
