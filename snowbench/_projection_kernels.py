"""numba kernels of :mod:`snowbench.projection`: one pass over the points, no sort.

The numpy formulation (a stable ``lexsort`` of every point by pixel, then range) cost about
37 ms per 64 x 2048 WADS frame on a 2-core AMD EPYC; these kernels do the same in three
loops over the points (rows, columns, winners; one fused loop measured several times slower),
the last in point order, keeping the current winner of each pixel:

- ring: the nearest entry of the ascending elevation table to ``asin(z / r)`` in degrees (the
  same float64 operations, in the same order, as :func:`snowbench.sensors.ring_from_elevation`;
  ties between two entries go to the lower one, elevations beyond the table to its end ring);
- column: ``floor((1 - 0.5 * (atan2(y, x) / pi + 1)) * W) mod W`` in float64, as
  :func:`snowbench.projection.azimuth_column`;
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


@njit(cache=True, nogil=True)
def columns_kernel(xyz, width):
    """Column of every point (:func:`snowbench.projection.azimuth_column`)."""
    n = xyz.shape[0]
    col = np.empty(n, np.int32)
    for i in range(n):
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
