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
             sqr_dists: bool = False, backend: str | None = None):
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

    Returns
    -------
    dist : (N, k) float32
        Ascending per row; ``inf`` where the cloud has fewer than ``k`` points.
    index : (N, k) int64, only with ``return_index``
        ``-1`` where missing.
    """
    from snowbench.filters._neighbors import knn_self as _knn_self

    return _knn_self(np.asarray(xyz), k, distance_upper_bound, sqr_dists=sqr_dists, backend=backend,
                     return_index=return_index)


def knn_backend() -> str:
    """The backend :func:`knn_self` uses now: ``"numba"`` (when numba imports) or ``"pykdtree"``."""
    from snowbench.filters._neighbors import knn_backend as _knn_backend

    return _knn_backend()
