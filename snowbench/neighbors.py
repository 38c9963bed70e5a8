"""Exact k-nearest-neighbour search of a cloud among itself (public API for filters and plugins).

The classical filters and third-party plugins (``plugins/snowbench-outdet``) share one exact,
fast kNN: the numba multi-level grid when numba is installed, pykdtree otherwise
(``SNOWBENCH_KNN=pykdtree`` forces the fallback). Both give the same squared float32
distances bit for bit (``tests/test_fast_knn.py``); docs/fast-knn.md describes the search.

This module is light: the search code is imported on the first call, so importing it (or
``snowbench``) never imports numba.
"""

from __future__ import annotations

import numpy as np

__all__ = ["knn_self", "knn_backend"]


def knn_self(xyz, k: int, *, return_index: bool = False, distance_upper_bound: float | None = None,
             sqr_dists: bool = False, backend: str | None = None, grid_order: bool = False):
    """The ``k`` nearest points of every point of ``xyz`` among the cloud, **the point itself included**.

    Parameters
    ----------
    xyz : (N, 3) array
        The cloud, also the query set; used as float32 (the distances are float32).
    k : int
        Neighbours per point, counting the point itself (column 0, distance 0).
    return_index : bool
        Also return the neighbours' indices into ``xyz``. Each row is then ordered by
        (distance, index): equidistant neighbours come in index order on both backends (so an
        exact duplicate of lower index comes before the point itself).
    distance_upper_bound : float, optional
        Metres; neighbours whose squared distance is not below ``float32(bound²)`` come back as
        ``inf`` (index ``-1``).
    sqr_dists : bool
        Return squared distances instead of distances.
    backend : {"numba", "pykdtree"}, optional
        Default: :func:`knn_backend`.
    grid_order : bool
        Return the rows in the search's own order, with that order: row ``r`` is point
        ``order[r]`` and the indices are rows of that order (the neighbour of row ``r`` is point
        ``order[index[r, j]]``). Neighbours, distances and ranks (ties in original index order)
        are unchanged. With numba the order is the grid's (spatially local, and the search writes
        its rows in sequence: faster for a consumer that works in that order and maps its
        results back once); with pykdtree it is ``arange(N)``.

    Returns
    -------
    dist : (N, k) float32
        Ascending per row; ``inf`` where the cloud has fewer than ``k`` points.
    index : (N, k) int64, only with ``return_index``
        ``-1`` where missing.
    order : (N,) int64, only with ``grid_order``
        The point of each row.
    """
    from snowbench.filters._neighbors import knn_self as _knn_self

    if grid_order and (backend or knn_backend()) == "numba":
        return _knn_grid_order(np.asarray(xyz), k, distance_upper_bound, sqr_dists, return_index)
    res = _knn_self(np.asarray(xyz), k, distance_upper_bound, sqr_dists=sqr_dists, backend=backend,
                    return_index=return_index)
    if not grid_order:
        return res
    return (res if return_index else (res,)) + (np.arange(len(res[0] if return_index else res), dtype=np.int64),)


def _knn_grid_order(xyz, k, distance_upper_bound, sqr_dists, return_index):
    """:func:`knn_self` with ``grid_order`` on the numba backend (the same checks and threads)."""
    import os

    import numba

    from snowbench.errors import ConfigError
    from snowbench.filters._gridknn import grid_knn_sqdist
    from snowbench.filters._neighbors import as_points

    k = int(k)
    if k < 1:
        raise ConfigError(f"neighbour search: k must be >= 1, got {k}")
    pts = as_points(xyz)  # (N, 3) float32
    omp = os.environ.get("OMP_NUM_THREADS", "")  # numba's threads follow it, as in knn_self without grid_order
    if omp.isdigit() and int(omp) >= 1:
        numba.set_num_threads(min(int(omp), numba.config.NUMBA_NUM_THREADS))
    res = grid_knn_sqdist(pts, k, distance_upper_bound, return_index=return_index, grid_order=True)
    if not sqr_dists:
        np.sqrt(res[0], out=res[0])
    return res


def knn_backend() -> str:
    """The backend :func:`knn_self` uses now: ``"numba"`` (when numba imports) or ``"pykdtree"``."""
    from snowbench.filters._neighbors import knn_backend as _knn_backend

    return _knn_backend()
