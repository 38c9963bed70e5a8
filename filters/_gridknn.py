"""Exact k-nearest-neighbour distances of a cloud among itself with numba: multi-level grids.

Why
---
DSOR and DDIOR need the k nearest points of *every* point of a ~122 k-point frame, and
pykdtree's single-threaded tree build plus its query kept both above the 50 ms target. Here the
index is one SIMD argsort plus a few counting sorts (O(N), levels built in parallel) and each
query scans the few grid columns its ball meets, in column order so memory access stays local
(``benchmarks/bench_knn.py`` times it against pykdtree). Results are the same squared float32
distances, bit for bit; :func:`snowbench.filters._neighbors.knn_self` picks this when numba is
installed and pykdtree otherwise. Measurements and what was tried: docs/fast-knn.md
(sections "Measured" and "Tried and dropped").

Structure
---------
- The two axes of largest extent (x, y for a LiDAR frame) are cut into square **columns** that
  span the third axis; points are counting-sorted by column (stable, after one SIMD argsort on
  the third axis), so each column is contiguous and sorted on the third axis.
- LiDAR point spacing grows with range, so there are several levels, column side
  ``h_l = cell_m · 2**l`` (every level holds all points, levels built in parallel).
- Per-query ball search: the ball of radius rho around the query, at the finest
  level whose column side is >= ``cell_factor · rho``; each column that comes within rho in the
  plane is cut on the third axis to ``|dc| <= sqrt(rho² − e²)`` (e: the column's distance in the
  plane), so no unseen point is within rho. Settled when the k-th squared distance is below
  rho²; else searched again with rho = that k-th distance (then settled for sure) or 2·rho.
  The first rho is 1.25 × the previous query's k-th distance, capped by a running typical value.
- Each pass starts its k slots at the sentinel rho² (points outside the ball are never
  inserted), and a column's window is scanned in runs of :data:`RUN` points: distances first,
  the ones below the current k-th kept without a branch, then inserted. The insertion test's
  mispredicted branches, not the distances, were most of the scan's time.
- Queries run in level-0 column order and read their coordinates from the level-0 sorted
  copy; with ``grid_order`` the output rows (and indices) are in that order too, so the query
  points are read and the rows written in sequence. The index arrays are per-thread buffers kept between calls
  (:func:`_scratch`).

Exactness: stopping needs the k-th squared float32 distance below the bound² times (1 − 1e-5),
with the bound shrunk by 1e-9 × the coordinates' magnitude, which covers float32 distance
rounding and float64 rounding of column edges. Squared distances are computed in float32 as
``((dx·dx) + dy·dy) + dz·dz`` with ``d· = p· − q·``, pykdtree's float32 order of operations
(no FMA: numba does not contract without fastmath); ``tests/test_fast_knn.py`` checks them bit
for bit against brute force and pykdtree. By default only distances are returned; with
``return_index`` the neighbours' indices come too, each row ordered by (squared distance,
index), so which of several equidistant points is reported does not depend on the search order
(3D-OutDet, whose network weighs each neighbour rank separately, needs the indices).

The kernels are compiled on first use and cached on disk (``cache=True``; cold and cached
first-call times in docs/fast-knn.md); this module imports numba at the top, so only
``knn_self`` imports it, lazily, and ``import snowbench`` never does.
"""

from __future__ import annotations

import math
import threading

import numba
import numpy as np
from numba import njit, prange

from snowbench.errors import ConfigError, InputError

# numba tries TBB first; the TBB found beside Open3D is too old and numba warns on every first
# parallel call before falling back to OpenMP. Try OpenMP first (what it ends up using anyway;
# pykdtree uses the same libgomp). Only the order of a not-yet-launched layer search changes.
if numba.config.THREADING_LAYER == "default":
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

__all__ = ["grid_knn_sqdist", "DEFAULT_CELL_M"]

#: Side of a level-0 column, metres (speed only): fastest of 0.2–2.4 m on frame 042223.
DEFAULT_CELL_M = 0.8
#: Ratio of consecutive levels' column sides.
LEVEL_RATIO = 2.0
#: The coarsest level has at most this many columns on its longer side (fewer levels to build;
#: a query of any radius works at any level, coarse levels only make big balls cheaper).
TOP_COLUMNS = 64
#: A ball of radius rho is searched at the finest level whose column side is >= this · rho.
DEFAULT_CELL_FACTOR = 0.5
#: At most this many columns per level (memory: 4 bytes each for the column starts).
MAX_COLUMNS = 1 << 23
#: Queries are handed to threads in blocks of this many points (sorted order, strided).
BLOCK = 256


@njit(cache=True, nogil=True)
def _build_level(pts, zperm, ax_a, ax_b, ax_c, a0, b0, h, na, nb, start, order, sorted_pts, sorted_c):
    """Counting sort of the points by column at one level, each column sorted on the third axis.

    The points are visited in ``zperm`` order (ascending third coordinate) and the counting sort
    is stable, so every column comes out sorted on the third axis.

    Fills start (ncol + 1,) int32, order (N,) int32 (original index of each sorted slot),
    sorted_pts (N, 3) float32 and sorted_c (N,) float32 (third coordinate, for window search).
    """
    n = pts.shape[0]
    ncol = na * nb
    col = np.empty(n, dtype=np.int32)
    start[:] = 0
    for i in range(n):
        ia = int(math.floor((np.float64(pts[i, ax_a]) - a0) / h))
        ib = int(math.floor((np.float64(pts[i, ax_b]) - b0) / h))
        ia = min(max(ia, 0), na - 1)
        ib = min(max(ib, 0), nb - 1)
        c = ia * nb + ib
        col[i] = c
        start[c + 1] += 1
    for c in range(ncol):
        start[c + 1] += start[c]
    fill = start[:ncol].copy()
    for r in range(n):
        i = zperm[r]
        c = col[i]
        j = fill[c]
        fill[c] = j + 1
        order[j] = i
    for j in range(n):
        v = order[j]
        sorted_pts[j, 0] = pts[v, 0]
        sorted_pts[j, 1] = pts[v, 1]
        sorted_pts[j, 2] = pts[v, 2]
        sorted_c[j] = pts[v, ax_c]


@njit(parallel=True, cache=True, nogil=True)
def _build_all(pts, zperm, ax_a, ax_b, ax_c, a0, b0, hs, nas, nbs, col_off, start_all, order_all,
               sorted_all, sorted_c_all, n_threads):
    n_levels = hs.shape[0]
    # levels dealt round-robin so the big level 0 and the next ones go to different threads
    for t in prange(n_threads):
        for lev in range(t, n_levels, n_threads):
            _build_level(pts, zperm, ax_a, ax_b, ax_c, a0, b0, hs[lev], nas[lev], nbs[lev],
                         start_all[col_off[lev] + lev:col_off[lev + 1] + lev + 1],
                         order_all[lev], sorted_all[lev], sorted_c_all[lev])


#: Candidates of a column window are filtered in runs of this many (:func:`_scan`).
RUN = 64


@njit(cache=True, nogil=True, inline="always")
def _sqdist(sp, p, qx, qy, qz):
    """Squared float32 distance of sorted point p to the query, summed x, y, z in that order
    (the distances that tests/test_fast_knn.py checks bit for bit against pykdtree)."""
    dx = sp[p, 0] - qx
    dy = sp[p, 1] - qy
    dz = sp[p, 2] - qz
    d = dx * dx
    d = d + dy * dy
    return d + dz * dz


@njit(cache=True, nogil=True, inline="always")
def _scan(sp, lo, hi, qx, qy, qz, best, k, cd):
    """Insert the squared float32 distances of sorted points lo..hi-1 into best (k ascending).

    In runs of :data:`RUN` points: the distances below the current k-th one are first copied
    to ``cd`` without a branch, then inserted. Only points that would pass the test in a plain
    loop are inserted, in the same order (the k-th distance only falls), so ``best`` ends the
    same; the insertion test's mispredicted branches are what this saves."""
    worst = best[k - 1]
    p0 = lo
    while p0 < hi:
        p1 = min(hi, p0 + RUN)
        m = 0
        for p in range(p0, p1):
            d = _sqdist(sp, p, qx, qy, qz)
            cd[m] = d
            m += 1 if d < worst else 0
        for u in range(m):
            d = cd[u]
            if d < worst:
                j = k - 1
                while j > 0 and best[j - 1] > d:
                    best[j] = best[j - 1]
                    j -= 1
                best[j] = d
                worst = best[k - 1]
        p0 = p1


@njit(cache=True, nogil=True, inline="always")
def _scan_idx(sp, order, lo, hi, qx, qy, qz, best, best_i, k, cd, cp):
    """:func:`_scan` that also keeps the neighbours' original indices, ``best`` ordered by
    (squared distance, index): ties in distance go to the lower index, so the result does not
    depend on the order in which columns are visited. ``cp`` holds the runs' candidate slots."""
    worst = best[k - 1]
    worst_i = best_i[k - 1]
    p0 = lo
    while p0 < hi:
        p1 = min(hi, p0 + RUN)
        m = 0
        for p in range(p0, p1):
            d = _sqdist(sp, p, qx, qy, qz)
            cd[m] = d
            cp[m] = p
            m += 1 if d <= worst else 0
        for u in range(m):
            d = cd[u]
            p = cp[u]
            if d < worst or (d == worst and order[p] < worst_i):
                idx = order[p]
                j = k - 1
                while j > 0 and (best[j - 1] > d or (best[j - 1] == d and best_i[j - 1] > idx)):
                    best[j] = best[j - 1]
                    best_i[j] = best_i[j - 1]
                    j -= 1
                best[j] = d
                best_i[j] = idx
                worst = best[k - 1]
                worst_i = best_i[k - 1]
        p0 = p1


@njit(cache=True, nogil=True, inline="always")
def _lower(sc, lo, hi, v):
    """First slot in lo..hi whose third coordinate is >= v (sc ascending there)."""
    while lo < hi:
        m = (lo + hi) >> 1
        if np.float64(sc[m]) < v:
            lo = m + 1
        else:
            hi = m
    return lo


@njit(cache=True, nogil=True, inline="always")
def _upper(sc, lo, hi, v):
    """First slot in lo..hi whose third coordinate is > v."""
    while lo < hi:
        m = (lo + hi) >> 1
        if np.float64(sc[m]) <= v:
            lo = m + 1
        else:
            hi = m
    return lo


#: Index of an empty slot (no point inserted yet) while a query runs with indices.
_NO_INDEX = 2147483647


@njit(cache=True, nogil=True, inline="always")
def _cell_range(q, rho, o, h, n):
    """First and last column (clipped to 0..n-1) that the interval q ± rho meets on one axis."""
    lo = min(max(int(math.floor((q - rho - o) / h)), 0), n - 1)
    hi = min(max(int(math.floor((q + rho - o) / h)), 0), n - 1)
    return lo, hi


@njit(cache=True, nogil=True, inline="always")
def _gap(o, i, h, q, tol):
    """Distance along one grid axis from q to column i's side (0 inside), less tol, at least 0."""
    e = max((o + i * h) - q, q - (o + (i + 1) * h), 0.0)
    return max(e - tol, 0.0)


@njit(cache=True, nogil=True, inline="always")
def _window(sc, start_all, c, qc, rho2, e2):
    """Slots of column c (start_all index) whose third coordinate is within sqrt(rho² − e²) of qc
    (the whole column when it holds at most 16 points)."""
    lo = start_all[c]
    hi = start_all[c + 1]
    if hi - lo > 16:
        wz = math.sqrt(rho2 - e2)
        lo = _lower(sc, lo, hi, qc - wz)
        hi = _upper(sc, lo, hi, qc + wz)
    return lo, hi


@njit(cache=True, nogil=True, inline="always")
def _search_pass(hs, nas, nbs, col_off, start_all, sorted_all, sorted_c_all, order_all,
                 a0, b0, lev, q, rho, tol, best, best_i, k, cd, cp, with_index):
    """One pass: scan into st's slots every column of level ``lev`` that comes within rho of the
    query in the grid plane, each cut on the third axis to the ball's extent over it."""
    qx, qy, qz, qa, qb, qc = q
    h = hs[lev]
    nb = nbs[lev]
    base = col_off[lev] + lev  # each level's start array has ncol + 1 entries
    sp = sorted_all[lev]
    sc = sorted_c_all[lev]
    ia0, ia1 = _cell_range(qa, rho, a0, h, nas[lev])
    ib0, ib1 = _cell_range(qb, rho, b0, h, nb)
    rho2 = rho * rho
    for ia in range(ia0, ia1 + 1):
        ea = _gap(a0, ia, h, qa, tol)
        for ib in range(ib0, ib1 + 1):
            eb = _gap(b0, ib, h, qb, tol)
            e2 = ea * ea + eb * eb
            if e2 >= rho2:
                continue  # the whole column is outside the ball of radius rho
            lo, hi = _window(sc, start_all, base + ia * nb + ib, qc, rho2, e2)
            if with_index:
                _scan_idx(sp, order_all[lev], lo, hi, qx, qy, qz, best, best_i, k, cd, cp)
            else:
                _scan(sp, lo, hi, qx, qy, qz, best, k, cd)


@njit(cache=True, nogil=True, inline="always")
def _empty_slot(best, best_i, j, sent, with_index):
    """Whether slot j still holds the pass's sentinel (no point was inserted there)."""
    return (best_i[j] == _NO_INDEX) if with_index else (best[j] == sent)


@njit(cache=True, nogil=True, inline="always")
def _settled(rho, tol, far, kth, bound2, rho_cap):
    """Whether a pass of radius rho whose k-th squared distance is kth (inf: fewer than k seen)
    ends the query (the ball held the bounding box, the k found are certain, or the bound is met)."""
    if rho - tol > far:
        return True  # the ball holds the whole cloud's bounding box
    re = rho - tol
    if re > 0.0:
        # relative margin on rho² covers float32 distance rounding (~4e-7 relative); the
        # absolute margin tol covers float64 rounding of the column edges
        r2 = re * re * (1.0 - 1e-5)
        if kth < r2 or (bound2 >= 0.0 and bound2 <= r2):
            return True
    return rho >= rho_cap  # searched out to the bound: the rest is beyond it


@njit(cache=True, nogil=True, inline="always")
def _grow(rho, kth, tol, best, k, sent, rho_cap):
    """The next pass's radius: just above the k-th distance found, or (m < k points seen within
    rho) grown as if they lay on a surface (area ~ count), by 1.15·sqrt(k / m), at most 2×."""
    if kth < np.inf:
        rho = math.sqrt(kth) * (1.0 + 1e-4) + 2.0 * tol + 1e-30
    else:
        m = 0
        for j in range(k):
            if best[j] < sent:
                m += 1
        grow = 2.0 if m == 0 else min(2.0, 1.15 * math.sqrt(k / m))
        rho = grow * rho + 1e-30
    return min(rho, rho_cap)


@njit(cache=True, nogil=True, inline="always")
def _query(hs, nas, nbs, col_off, start_all, sorted_all, sorted_c_all, order_all,
           a0, b0, q, rho, tol, far, box, best, best_i, k, cd, cp, with_index):
    """Search passes of one query until settled; returns the last pass's sentinel and radius.

    A sentinel of rho² in every slot: points outside the ball are never inserted (fewer
    insertions, fewer mispredicted branches). Exact: a pass is accepted only with its k-th
    distance below (rho - tol)² (1 - 1e-5) < rho², so every sentinel has been displaced by then;
    a sentinel left in the k-th slot means "fewer than k points seen within rho": rho grows by
    an estimate from the count seen, and after two such passes the query's later passes go
    without a sentinel (their k-th distance sets the next rho)."""
    bound2, rho_cap, cell_factor = box
    inf32 = np.float32(np.inf)
    sent_left = 2  # passes that may still start with a sentinel
    while True:
        sent = np.float32(rho * rho) if sent_left > 0 else inf32
        if not sent < inf32:
            sent = inf32
        for j in range(k):
            best[j] = sent
            best_i[j] = _NO_INDEX
        lev = 0
        while lev < hs.shape[0] - 1 and hs[lev] < cell_factor * rho:
            lev += 1  # the finest level whose column side is >= cell_factor·rho
        _search_pass(hs, nas, nbs, col_off, start_all, sorted_all, sorted_c_all, order_all,
                     a0, b0, lev, q, rho, tol, best, best_i, k, cd, cp, with_index)
        left = _empty_slot(best, best_i, k - 1, sent, with_index)
        kth = np.inf if left else np.float64(best[k - 1])
        sent_left -= 1 if left else 0
        if _settled(rho, tol, far, kth, bound2, rho_cap):
            return sent, rho
        rho = _grow(rho, kth, tol, best, k, sent, rho_cap)


@njit(cache=True, nogil=True, inline="always")
def _store(i, best, best_i, k, sent, with_index, out, out_idx, inv):
    """Row i of out (and out_idx): the slots, sentinels left after a whole-cloud or bounded
    search as inf (index -1: no such neighbour); indices through ``inv`` when it is not empty
    (original index -> row of the grid order)."""
    for j in range(k):
        if _empty_slot(best, best_i, j, sent, with_index):
            best[j] = np.float32(np.inf)
        out[i, j] = best[j]
        if with_index and best[j] < np.float32(np.inf):
            out_idx[i, j] = best_i[j] if inv.shape[0] == 0 else inv[best_i[j]]
        elif with_index:
            out_idx[i, j] = -1


@njit(cache=True, nogil=True, inline="always")
def _next_rho(kth, rho, log_typ, first, h0):
    """(first radius of the next query, running log typical k-th distance, first): a little above
    this query's k-th distance, but not above the recent typical one (a running geometric mean),
    so that one isolated point does not make its dense neighbour search a huge box."""
    if kth < np.inf and kth > 0.0:
        lk = 0.5 * math.log(kth)
        log_typ = lk if first else 0.8 * log_typ + 0.2 * lk
        return math.exp(min(lk, log_typ)) * 1.25 + 1e-30, log_typ, False
    if kth == 0.0:
        return (h0 if first else math.exp(log_typ) * 1.25 + 1e-30), log_typ, first
    return rho, log_typ, first


@njit(cache=True, nogil=True, inline="always")
def _query_geometry(pts, i, geo):
    """(query tuple, tol, distance to the farthest bounding-box corner) of point i of ``pts``
    (the level-0 sorted copy: the same float32 coordinates, read in query order)."""
    ax_a, ax_b, ax_c, a0, a1, b0, b1, c0, c1 = geo
    qa = np.float64(pts[i, ax_a])
    qb = np.float64(pts[i, ax_b])
    qc = np.float64(pts[i, ax_c])
    tol = 1e-9 * (abs(qa) + abs(qb) + abs(qc) + abs(a0) + abs(b0) + 1.0)
    fa = max(qa - a0, a1 - qa)
    fb = max(qb - b0, b1 - qb)
    fc = max(qc - c0, c1 - qc)
    far = math.sqrt(fa * fa + fb * fb + fc * fc)
    qx = pts[i, 0]
    qy = pts[i, 1]
    qz = pts[i, 2]
    return qx, qy, qz, qa, qb, qc, tol, far


@njit(parallel=True, cache=True, nogil=True)
def _query_all(pts, k, ax_a, ax_b, ax_c, a0, a1, b0, b1, c0, c1, hs, nas, nbs, col_off, start_all,
               sorted_all, sorted_c_all, order_all, pending, bound2, cell_factor, n_threads, out, with_index, out_idx, inv):
    """out[i, :] = the k smallest squared distances from point i to the cloud (inf if missing);
    with ``with_index``, out_idx[i, :] = their original indices (-1 if missing), ties in
    distance ordered by index (:func:`_scan_idx`).

    Each query searches the ball of radius rho around itself (:func:`_search_pass`): the
    columns of one level that come within rho of it in the grid plane, each cut on the third
    axis (columns are sorted on it) to the ball's extent over that column, |dc| <= sqrt(rho² −
    e²) with e the column's distance from the query in the plane, so no unseen point is within
    rho. It is settled when its k-th squared distance is below rho² (:func:`_settled`);
    otherwise it searches again with rho = that k-th distance (then it is settled for sure) or,
    with fewer than k points seen, a larger rho (:func:`_grow`). The first rho is a little above
    the previous query's k-th distance (:func:`_next_rho`): queries run in column order, so the
    previous one is a neighbour with about the same point spacing. The level is the finest whose
    column side is >= cell_factor·rho (few columns per box).
    Queries are handed to threads in blocks of BLOCK sorted points, round-robin (load balance).
    ``bound2`` >= 0: never search beyond the bound (the caller sets entries beyond it to inf).
    ``inv`` empty: row i of the outputs is point i; else (the inverse of the level-0 order)
    row s is the s-th point of the level-0 order and indices are rows of that order.
    """
    box = (bound2, np.inf if bound2 < 0.0 else math.sqrt(bound2), cell_factor)
    geo = (ax_a, ax_b, ax_c, a0, a1, b0, b1, c0, c1)
    for t in prange(n_threads):
        _query_thread(t, n_threads, pts, k, geo, hs, nas, nbs, col_off, start_all, sorted_all, sorted_c_all, order_all,
                      a0, b0, box, pending, with_index, out, out_idx, inv)


@njit(cache=True, nogil=True, inline="always")
def _query_thread(t, n_threads, pts, k, geo, hs, nas, nbs, col_off, start_all, sorted_all, sorted_c_all, order_all,
                  a0, b0, box, pending, with_index, out, out_idx, inv):
    """Thread t's share of :func:`_query_all`: blocks t, t + n_threads, ... of BLOCK sorted points.
    Inlined into the parallel loop: as a separate (called) function the same queries took
    12-36 % longer. Helpers return flat tuples of scalars: numba's parfor array analysis fails
    on a nested tuple unpacked here."""
    n = pts.shape[0]
    n_blocks = (n + BLOCK - 1) // BLOCK
    order0 = order_all[0]
    sp0 = sorted_all[0]  # the points in query order (sequential reads)
    grid_rows = inv.shape[0] > 0
    best = np.empty(k, dtype=np.float32)  # a query's k slots
    best_i = np.empty(k, dtype=np.int32)  # and their indices
    cd = np.empty(RUN, dtype=np.float32)  # a run's candidate distances (_scan)
    cp = np.empty(RUN, dtype=np.int32)  # and their slots
    for blk in range(t, n_blocks, n_threads):
        rho = hs[0]
        log_typ = 0.0
        first = True
        for s_i in range(blk * BLOCK, min(n, (blk + 1) * BLOCK)):
            i = order0[s_i]
            if not pending[i]:
                continue
            qx, qy, qz, qa, qb, qc, tol, far = _query_geometry(sp0, s_i, geo)
            q = (qx, qy, qz, qa, qb, qc)
            sent, rho = _query(hs, nas, nbs, col_off, start_all, sorted_all, sorted_c_all, order_all,
                               a0, b0, q, min(rho, box[1]), tol, far, box, best, best_i, k, cd, cp, with_index)
            _store(s_i if grid_rows else i, best, best_i, k, sent, with_index, out, out_idx, inv)
            rho, log_typ, first = _next_rho(np.float64(best[k - 1]), rho, log_typ, first, hs[0])


@njit(cache=True, nogil=True)
def _bbox(pts):
    """(lo (3,), hi (3,)) float64 bounding box, and whether every coordinate is finite.

    One pass; numpy's axis-0 min/max over an (N, 3) array are strided and cost ~3 ms each.
    """
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    finite = True
    for i in range(pts.shape[0]):
        for d in range(3):
            v = np.float64(pts[i, d])
            if not math.isfinite(v):
                finite = False
            lo[d] = min(lo[d], v)
            hi[d] = max(hi[d], v)
    return lo, hi, finite


_LOCAL = threading.local()  # per-thread index arrays kept between calls (:func:`_scratch`)
#: Largest index array (bytes) kept between calls; bigger ones are made anew each time.
SCRATCH_MAX_BYTES = 64 << 20


def _scratch(name: str, shape: tuple, dtype) -> np.ndarray:
    """This thread's array ``name`` of ``shape`` (contents undefined): a view of a buffer kept
    for the next call. New arrays' pages are faulted in again on every call: ~8 ms of system
    time per WADS frame for the index arrays (sorted copies, orders, column starts)."""
    size = math.prod(shape)
    if size * np.dtype(dtype).itemsize > SCRATCH_MAX_BYTES:
        return np.empty(shape, dtype=dtype)
    bufs = _LOCAL.__dict__.setdefault("bufs", {})
    b = bufs.get(name)
    if b is None or b.size < size or b.dtype != dtype:
        b = bufs[name] = np.empty(max(size, 1), dtype=dtype)
    return b[:size].reshape(shape)


def _levels(lo: np.ndarray, hi: np.ndarray, cell_m: float):
    """Grid axes, origin and per-level column sides and counts, from the bounding box."""
    ext = hi - lo
    ax_a, ax_b, ax_c = (int(a) for a in np.argsort(-ext, kind="stable"))
    hs, nas, nbs = [], [], []
    h = float(cell_m)
    while True:
        na = int(math.floor(ext[ax_a] / h)) + 1
        nb = int(math.floor(ext[ax_b] / h)) + 1
        if na * nb <= MAX_COLUMNS:
            hs.append(h)
            nas.append(na)
            nbs.append(nb)
            if max(na, nb) <= TOP_COLUMNS:
                break
        h *= LEVEL_RATIO
    return ax_a, ax_b, ax_c, float(lo[ax_a]), float(lo[ax_b]), np.array(hs), np.array(nas, np.int64), np.array(nbs, np.int64)


def grid_knn_sqdist(xyz: np.ndarray, k: int, distance_upper_bound: float | None = None,
                    cell_m: float = DEFAULT_CELL_M, cell_factor: float = DEFAULT_CELL_FACTOR, *,
                    return_index: bool = False, grid_order: bool = False):
    """Squared float32 distances (N, k) from every point of ``xyz`` to its k nearest points.

    The point itself is included (column 0, distance 0, unless an exact duplicate of lower
    index takes that place), rows ascend, ``inf`` where the cloud has fewer than k points. With
    ``distance_upper_bound`` (metres), entries whose squared distance is not below
    ``float32(bound²)`` are ``inf`` (pykdtree's strict bound, bit for bit). ``cell_m``
    (level-0 column side, metres) changes the speed only. With ``return_index``, also the
    (N, k) int64 indices of those neighbours (``-1`` where missing), each row ordered by
    (squared distance, index): equal distances go to the lower index.

    With ``grid_order``, the rows come in the search's own order and the (N,) int64 ``order``
    comes last: row r is point ``order[r]``, and indices are rows of that order (point
    ``order[index]``); the neighbours and their ranks are the same (ties still go to the lower
    index of ``xyz``). The search then writes its rows in sequence (a consumer that works in
    that order and maps its results back once saves the scattered accesses).
    """
    pts = np.ascontiguousarray(np.asarray(xyz)[:, :3], dtype=np.float32)  # (N, 3) float32
    n = len(pts)
    k = int(k)
    if k < 1:
        raise ConfigError(f"grid kNN: k must be >= 1, got {k}")
    if n == 0:
        empty = np.zeros((0, k), dtype=np.float32)
        res = (empty, np.zeros((0, k), dtype=np.int64)) if return_index else (empty,)
        return res + (np.zeros(0, dtype=np.int64),) if grid_order else res if return_index else empty
    if not (cell_m > 0 and math.isfinite(cell_m)):
        raise ConfigError(f"grid kNN: cell_m must be a finite number > 0, got {cell_m!r}")
    lo3, hi3, finite = _bbox(pts)  # (3,), (3,) float64
    if not finite:
        raise InputError("grid kNN: points must be finite (NaN or inf found)")
    ax_a, ax_b, ax_c, a0, b0, hs, nas, nbs = _levels(lo3, hi3, cell_m)
    n_levels = len(hs)
    col_off = np.concatenate([[0], np.cumsum(nas * nbs)]).astype(np.int64)  # (L+1,)
    start_all = _scratch("start", (int(col_off[-1]) + n_levels,), np.int32)  # level l: ncol_l + 1
    order_all = _scratch("order", (n_levels, n), np.int32)  # (L, N) original index per slot
    sorted_all = _scratch("sorted", (n_levels, n, 3), np.float32)  # (L, N, 3) points per slot
    sorted_c_all = _scratch("sorted_c", (n_levels, n), np.float32)  # (L, N) third coordinate
    n_threads = numba.get_num_threads()
    zperm = np.argsort(pts[:, ax_c]).astype(np.int32)  # (N,) ascending third axis (SIMD sort)
    _build_all(pts, zperm, ax_a, ax_b, ax_c, a0, b0, hs, nas, nbs, col_off, start_all, order_all,
               sorted_all, sorted_c_all, n_threads)
    if distance_upper_bound is None:
        bound2 = -1.0
    else:
        # pykdtree's threshold: the bound squared in double, then stored as float32 (strict)
        thr = np.float32(float(distance_upper_bound) ** 2)
        bound2 = float(thr) * (1.0 + 1e-5) + 1e-12  # settle a little beyond the threshold
    out = np.empty((n, k), dtype=np.float32)  # (N, k) float32, squared
    c0, c1 = float(lo3[ax_c]), float(hi3[ax_c])
    pending = _scratch("pending", (n,), np.bool_)  # (N,) every query (the kernel skips settled ones)
    pending[:] = True
    out_idx = np.empty((n, k) if return_index else (0, k), dtype=np.int64)  # (N, k) original indices
    inv = _scratch("inv", (n if grid_order else 0,), np.int32)  # (N,) row of each point in the grid order
    if grid_order:
        inv[order_all[0]] = np.arange(n, dtype=np.int32)
    _query_all(pts, k, ax_a, ax_b, ax_c, a0, float(hi3[ax_a]), b0, float(hi3[ax_b]), c0, c1,
               hs, nas, nbs, col_off, start_all, sorted_all, sorted_c_all, order_all, pending,
               bound2, float(cell_factor), n_threads, out, bool(return_index), out_idx, inv)
    if distance_upper_bound is not None:
        beyond = out >= thr
        out[beyond] = np.inf
        if return_index:
            out_idx[beyond] = -1
    res = (out, out_idx) if return_index else (out,)
    return res + (order_all[0].astype(np.int64),) if grid_order else res if return_index else out
