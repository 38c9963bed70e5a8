"""Shared neighbour-search primitives of the classical filters (DROR, DSOR, LIOR, D-LIOR, DDIOR).

Every classical filter asks one of two questions about each point of a cloud: "how far are my
k nearest neighbours?" (kNN) or "how many points lie within radius R of me?" (ball count).
Both are answered here, once, so every filter uses the same fast and exact code.

Why pykdtree on float32
-----------------------
- The filters' official C++ code (PCL) stores points as float32 and compares squared float32
  distances; building the tree on the scan's own float32 array reproduces those numerics and
  avoids a float64 copy.
- ``pykdtree`` parallelises queries with OpenMP (thread count: ``OMP_NUM_THREADS``, default all
  cores) and works internally with squared distances. On a 2-core machine and a de-duplicated
  WADS frame (~122 k points) it builds in ~12 ms and answers a k = 5 query for every point in
  ~40 ms, 1.5–1.8× as fast as scipy's ``cKDTree`` with ``workers=-1`` (build + query, measured
  side by side by ``benchmarks/bench_classical.py``; docs/sources.md#measured).
- Ball counts with per-point radii use scipy's ``cKDTree.query_ball_point(...,
  return_length=True, workers=-1)``, as pykdtree has no radius query. Where a filter only needs
  "at least k points within R", the kNN form (k-th distance < R) gives identical decisions and
  is faster; prefer it.

Fast path: :func:`knn_self`
---------------------------
When the query points are the cloud itself (DROR, DSOR, DDIOR), :func:`knn_self` gives the same
squared float32 distances as ``knn(build_tree(xyz), ...)`` bit for bit, through the exact numba
grid of :mod:`snowbench.filters._gridknn` when numba is installed (no tree build; ~0.6–0.8× the
time of pykdtree's build + query on a WADS frame, ``benchmarks/bench_knn.py``), else through
pykdtree. ``SNOWBENCH_KNN=pykdtree`` forces the fallback.

Conventions
-----------
- The query point is part of the cloud, so it is its own nearest neighbour: column 0 of
  :func:`knn` is the point itself (distance 0) and :func:`count_within` includes the point
  itself, exactly as PCL's ``nearestKSearch`` / ``radiusSearch`` on the same cloud do. (With
  exact duplicates column 0 may be a duplicate instead of the point itself; its distance is 0
  either way.)
- Missing neighbours (fewer than k points in the cloud, or none within
  ``distance_upper_bound``) get distance ``inf``.
"""

from __future__ import annotations

import os

import numpy as np

from snowbench.errors import ConfigError, InputError

#: Environment variable that forces the kNN backend of :func:`knn_self` ("pykdtree" or "numba").
BACKEND_ENV = "SNOWBENCH_KNN"

#: Upper bound on a neighbour count (k) that any filter accepts. A k-nearest-neighbour query
#: holds N x k distances and indices: on a 125 k-point WADS scan k = 1000 already takes about
#: 1 GB, and the published defaults are single digits (DSOR k = 5, DROR k_min = 3). A stated
#: cap of this project, not of any paper; raise it here if you really need more.
MAX_NEIGHBORS = 1000


def check_neighbor_count(filter_name: str, param: str, k) -> None:
    """FilterParamError for a neighbour count above :data:`MAX_NEIGHBORS`."""
    from snowbench.base import FilterParamError

    if k > MAX_NEIGHBORS:
        raise FilterParamError(f"{filter_name}: {param}={k} is above the cap of {MAX_NEIGHBORS} neighbours "
                               "(a kNN query holds N x k distances; see filters/_neighbors.py MAX_NEIGHBORS)")

__all__ = ["as_points", "build_tree", "knn", "knn_self", "knn_backend", "count_within"]


def as_points(xyz) -> np.ndarray:
    """The cloud as a C-contiguous ``(N, 3) float32`` array (no copy when it already is one)."""
    pts = np.ascontiguousarray(np.asarray(xyz)[:, :3], dtype=np.float32)  # (N, 3) float32
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"neighbour search: points must have shape (N, 3), got {pts.shape}")
    return pts


def build_tree(xyz, leafsize: int = 16):
    """A pykdtree ``KDTree`` over ``xyz`` (N, 3), stored as float32.

    float32 so that distances follow the official PCL numerics (squared float32 distances), and
    pykdtree because its OpenMP queries are the fastest exact kNN available here. The tree keeps
    a reference to its data, so keep ``xyz`` alive while the tree is used. ``N`` must be > 0.
    """
    from pykdtree.kdtree import KDTree

    pts = as_points(xyz)
    if len(pts) == 0:
        raise InputError("neighbour search: cannot build a kd-tree over an empty cloud")
    return KDTree(pts, leafsize=int(leafsize))


def knn(tree_or_xyz, k: int, distance_upper_bound: float | None = None, *,
        query=None, sqr_dists: bool = False, return_index: bool = False):
    """Distances to the ``k`` nearest neighbours of every point, the point itself included.

    Parameters
    ----------
    tree_or_xyz : pykdtree KDTree or (N, 3) array
        A tree from :func:`build_tree`, or the cloud (a tree is then built).
    k : int
        Number of neighbours, **counting the point itself** (column 0, distance 0), as PCL's
        ``nearestKSearch`` does. k = 5 gives the point plus its 4 nearest other points.
    distance_upper_bound : float, optional
        Metres. Neighbours at distance >= this bound are not searched for and come back as
        ``inf`` (prunes the search; pykdtree's bound is strict). Give a bound slightly above the
        largest radius a filter will compare against, then compare exactly yourself.
    query : (M, 3) array, optional
        Query points; default: the tree's own points (then column 0 is the point itself).
    sqr_dists : bool
        Return squared distances (what pykdtree computes; float32, as PCL compares them).
    return_index : bool
        Also return the neighbour indices (M, k) int64, ``-1`` where missing.

    Returns
    -------
    dist : (M, k) float32
        Sorted ascending per row; ``inf`` where fewer than k neighbours exist.
    index : (M, k) int64, only with ``return_index``.
    """
    k = int(k)
    if k < 1:
        raise ConfigError(f"neighbour search: k must be >= 1, got {k}")
    tree = tree_or_xyz if hasattr(tree_or_xyz, "query") else build_tree(tree_or_xyz)
    n_data = int(tree.n)
    data = np.asarray(tree.data_pts).reshape(n_data, -1)  # (N, 3); pykdtree stores it flat
    q = data if query is None else as_points(query)  # (M, 3) float32
    if q.dtype != data.dtype:  # pykdtree needs the tree's dtype
        q = q.astype(data.dtype)
    kwargs = {"k": k, "sqr_dists": True}
    if distance_upper_bound is not None:
        kwargs["distance_upper_bound"] = float(distance_upper_bound)
    d, idx = tree.query(q, **kwargs)
    d = np.asarray(d, dtype=np.float32).reshape(len(q), k)  # (M, k) float32, squared
    idx = np.asarray(idx).reshape(len(q), k)
    missing = idx >= n_data  # pykdtree marks missing neighbours with index n or 2**32-1
    if missing.any():
        d = d.copy() if not d.flags.writeable else d
        d[missing] = np.inf
    if not sqr_dists:
        np.sqrt(d, out=d)
    if return_index:
        index = idx.astype(np.int64)
        index[missing] = -1
        return d, index
    return d


def knn_backend() -> str:
    """Backend :func:`knn_self` uses now: ``"numba"`` (grid, when numba imports) or ``"pykdtree"``.

    ``SNOWBENCH_KNN=pykdtree`` forces the fallback; ``SNOWBENCH_KNN=numba`` requires numba.
    """
    want = os.environ.get(BACKEND_ENV, "").strip().lower()
    if want not in ("", "numba", "pykdtree"):
        raise ConfigError(f"neighbour search: {BACKEND_ENV} must be 'numba' or 'pykdtree', got {want!r}")
    if want == "pykdtree":
        return "pykdtree"
    try:
        import numba  # noqa: F401  (only probed here; imported lazily so `import snowbench` stays light)
    except ImportError:
        if want == "numba":
            raise ConfigError(f"neighbour search: {BACKEND_ENV}=numba but numba is not installed") from None
        return "pykdtree"
    return "numba"


def _order_ties_by_index(d: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of (d, idx) reordered by (distance, index); missing entries (index -1, inf) last."""
    key = np.where(idx < 0, np.iinfo(np.int64).max, idx)
    order = np.argsort(key, axis=1, kind="stable")
    d, idx = np.take_along_axis(d, order, 1), np.take_along_axis(idx, order, 1)
    order = np.argsort(d, axis=1, kind="stable")
    return np.take_along_axis(d, order, 1), np.take_along_axis(idx, order, 1)


def _knn_index_ordered(tree, n: int, k: int, distance_upper_bound) -> tuple[np.ndarray, np.ndarray]:
    """pykdtree kNN of the tree's own points with rows ordered by (squared distance, index).

    pykdtree keeps an arbitrary subset of the points tied at the k-th distance, so rows whose
    (k+1)-th distance equals their k-th are asked again with more neighbours until the tie is
    inside the answer (or the whole cloud is)."""
    kk = min(k + 1, n)
    d, idx = knn(tree, kk, distance_upper_bound, sqr_dists=True, return_index=True)
    d, idx = _order_ties_by_index(d, idx)
    out_d, out_i = d[:, :k].copy(), idx[:, :k].copy()
    if kk > k:
        tied = np.flatnonzero((d[:, k] == d[:, k - 1]) & np.isfinite(d[:, k]))
        while len(tied):
            kk = min(2 * kk, n)
            data = np.asarray(tree.data_pts).reshape(n, -1)
            dt, it = knn(tree, kk, distance_upper_bound, query=data[tied], sqr_dists=True, return_index=True)
            dt, it = _order_ties_by_index(dt, it)
            out_d[tied], out_i[tied] = dt[:, :k], it[:, :k]
            if kk >= n:
                break
            tied = tied[(dt[:, kk - 1] == dt[:, k - 1]) & np.isfinite(dt[:, kk - 1])]
    if out_d.shape[1] < k:  # fewer points than k
        pad = k - out_d.shape[1]
        out_d = np.concatenate([out_d, np.full((len(out_d), pad), np.inf, np.float32)], 1)
        out_i = np.concatenate([out_i, np.full((len(out_i), pad), -1, np.int64)], 1)
    return out_d, out_i


def knn_self(xyz, k: int, distance_upper_bound: float | None = None, *, sqr_dists: bool = False,
             backend: str | None = None, return_index: bool = False):
    """Distances from every point of ``xyz`` to its ``k`` nearest points of the cloud, itself included.

    The same result as ``knn(build_tree(xyz), k, distance_upper_bound, sqr_dists=...)`` — squared
    float32 distances bit for bit, rows ascending, column 0 = 0 (the point itself), ``inf``
    where the cloud has fewer than k points or, with ``distance_upper_bound`` (metres, strict),
    where the squared distance is not below ``float32(bound²)`` — but faster: with numba
    installed it uses the exact grid search of :mod:`snowbench.filters._gridknn` (no tree
    build; ~0.8× pykdtree's build + query on a WADS frame), else pykdtree.

    ``backend``: ``"numba"``, ``"pykdtree"`` or None (:func:`knn_backend`). numba's thread
    count follows ``OMP_NUM_THREADS`` when that is set, so ``--threads`` limits both backends.

    ``return_index``: also return the (N, k) int64 neighbour indices (``-1`` where missing).
    Each row is then ordered by (distance, index) on both backends, so equidistant neighbours
    come in index order and both backends give the same indices (a point's exact duplicate of
    lower index comes before the point itself).
    """
    k = int(k)
    if k < 1:
        raise ConfigError(f"neighbour search: k must be >= 1, got {k}")
    pts = as_points(xyz)  # (N, 3) float32
    if backend is None:
        backend = knn_backend()
    if backend not in ("numba", "pykdtree"):
        raise ConfigError(f"neighbour search: backend must be 'numba' or 'pykdtree', got {backend!r}")
    if len(pts) == 0:
        empty = np.zeros((0, k), dtype=np.float32)
        return (empty, np.zeros((0, k), dtype=np.int64)) if return_index else empty
    if backend == "pykdtree":
        if not return_index:
            return knn(build_tree(pts), k, distance_upper_bound, sqr_dists=sqr_dists)
        d, idx = _knn_index_ordered(build_tree(pts), len(pts), k, distance_upper_bound)
        if not sqr_dists:
            np.sqrt(d, out=d)
        return d, idx
    import numba

    from ._gridknn import grid_knn_sqdist

    omp = os.environ.get("OMP_NUM_THREADS", "")
    if omp.isdigit() and int(omp) >= 1:
        numba.set_num_threads(min(int(omp), numba.config.NUMBA_NUM_THREADS))
    res = grid_knn_sqdist(pts, k, distance_upper_bound, return_index=return_index)  # (N, k) float32, squared
    d = res[0] if return_index else res
    if not sqr_dists:
        np.sqrt(d, out=d)
    return res


def count_within(xyz, radius, tree=None) -> np.ndarray:
    """Number of points within ``radius`` of every point, **the point itself included**.

    Exact ball count with scipy's ``cKDTree.query_ball_point(return_length=True, workers=-1)``.
    scipy computes distances in float64 and counts a point when its distance is ``<= radius``
    (closed ball). Use the kNN form instead where a filter only needs "count >= k" under a
    strict float32 comparison (DROR), as that reproduces PCL's numerics and is faster.

    Parameters
    ----------
    xyz : (N, 3) array
        The cloud (also the query points).
    radius : float or (N,) array
        Metres; one radius per point allowed.
    tree : scipy.spatial.cKDTree, optional
        A tree over ``xyz`` to reuse.

    Returns
    -------
    count : (N,) int64
    """
    from scipy.spatial import cKDTree

    pts = as_points(xyz)  # (N, 3) float32
    if len(pts) == 0:
        return np.zeros(0, dtype=np.int64)
    r = np.asarray(radius, dtype=np.float64)
    if r.ndim not in (0, 1) or (r.ndim == 1 and r.shape != (len(pts),)):
        raise ConfigError(f"count_within: radius must be a scalar or shape ({len(pts)},), got {r.shape}")
    if tree is None:
        tree = cKDTree(pts)
    return np.asarray(tree.query_ball_point(pts, r=r, return_length=True, workers=-1), dtype=np.int64)
