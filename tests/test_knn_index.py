"""knn_self(..., return_index=True): neighbour indices of both backends against numpy brute force.

Rows must be ordered by (squared float32 distance, index), so which of several points tied at
the k-th distance is reported is fixed (the lowest indices) and both backends agree.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from snowbench.neighbors import knn_self

HAS_NUMBA = importlib.util.find_spec("numba") is not None
BACKENDS = ["pykdtree", pytest.param("numba", marks=pytest.mark.skipif(not HAS_NUMBA, reason="numba not installed"))]


def brute(p: np.ndarray, k: int, bound: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N, k) squared float32 distances and int64 indices, each row sorted by (distance, index)."""
    diff = p[:, None, :] - p[None, :, :]  # (N, N, 3) float32
    d = diff[..., 0] * diff[..., 0]
    d = d + diff[..., 1] * diff[..., 1]
    d = d + diff[..., 2] * diff[..., 2]  # (N, N) float32, pykdtree's order of operations
    n = len(p)
    cols = np.broadcast_to(np.arange(n), (n, n))
    order = np.lexsort((cols, d), axis=1)[:, :k]  # primary key: distance, then index
    dd, ii = np.take_along_axis(d, order, 1), order.astype(np.int64)
    if bound is not None:
        beyond = dd >= np.float32(float(bound) ** 2)
        dd[beyond], ii[beyond] = np.inf, -1
    if dd.shape[1] < k:
        dd = np.pad(dd, ((0, 0), (0, k - dd.shape[1])), constant_values=np.inf)
        ii = np.pad(ii, ((0, 0), (0, k - ii.shape[1])), constant_values=-1)
    return dd, ii


def lattice(n: int, seed: int) -> np.ndarray:
    """Points on a 0.25 m lattice (exactly representable): many equal distances and duplicates."""
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 4, (n, 3)) * np.float32(0.25)).astype(np.float32)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k", [1, 2, 9])
def test_indices_and_distances_equal_brute_force_with_ties(backend, k):
    rng = np.random.default_rng(k)
    smooth = (rng.random((400, 3)) * np.array([5.0, 3.0, 1.0])).astype(np.float32)
    for cloud in (smooth, lattice(300, k)):
        ref_d, ref_i = brute(cloud, k)
        d, i = knn_self(cloud, k, return_index=True, sqr_dists=True, backend=backend)
        assert d.dtype == np.float32 and i.dtype == np.int64 and d.shape == i.shape == (len(cloud), k)
        assert np.array_equal(d, ref_d)
        assert np.array_equal(i, ref_i)
        dm, im = knn_self(cloud, k, return_index=True, backend=backend)  # metres: sqrt of the same
        assert np.array_equal(dm, np.sqrt(ref_d)) and np.array_equal(im, ref_i)


def test_ties_at_the_kth_distance_keep_the_lowest_indices():
    # the 6 face neighbours of the centre are all at 1 m; k = 4 keeps the centre and 3 of them
    centre = np.zeros((1, 3), np.float32)
    faces = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float32)
    cloud = np.concatenate([faces[::-1], centre])  # centre is index 6; faces reversed
    for backend in ("pykdtree", "numba") if HAS_NUMBA else ("pykdtree",):
        d, i = knn_self(cloud, 4, return_index=True, backend=backend)
        assert i[6].tolist() == [6, 0, 1, 2] and d[6].tolist() == [0.0, 1.0, 1.0, 1.0]


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_single_and_duplicate_inputs(backend):
    d, i = knn_self(np.zeros((0, 3), np.float32), 9, return_index=True, backend=backend)
    assert d.shape == i.shape == (0, 9) and d.dtype == np.float32 and i.dtype == np.int64
    d, i = knn_self(np.array([[1.0, 2.0, 3.0]], np.float32), 3, return_index=True, backend=backend)
    assert d.tolist() == [[0.0, np.inf, np.inf]] and i.tolist() == [[0, -1, -1]]
    # exact duplicates: the duplicate of lower index comes before the point itself
    dup = np.array([[0, 0, 0], [5, 0, 0], [0, 0, 0], [0, 0, 0]], np.float32)
    d, i = knn_self(dup, 3, return_index=True, backend=backend)
    assert i.tolist() == [[0, 2, 3], [1, 0, 2], [0, 2, 3], [0, 2, 3]]
    assert d[:, 0].tolist() == [0.0, 0.0, 0.0, 0.0] and d[1].tolist() == [0.0, 5.0, 5.0]
    ref_d, ref_i = brute(dup, 5)  # fewer points than k: inf and -1 at the end
    d, i = knn_self(dup, 5, return_index=True, sqr_dists=True, backend=backend)
    assert np.array_equal(d, ref_d) and np.array_equal(i, ref_i) and (i[:, 4] == -1).all()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("bound", [0.25, 0.3535534, 0.6])
def test_upper_bound_gives_minus_one_beyond_it(backend, bound):
    cloud = lattice(250, 11)
    ref_d, ref_i = brute(cloud, 7, bound)
    d, i = knn_self(cloud, 7, return_index=True, sqr_dists=True, distance_upper_bound=bound, backend=backend)
    assert np.array_equal(d, ref_d) and np.array_equal(i, ref_i)


def test_backends_agree_on_a_larger_cloud_with_clusters():
    pytest.importorskip("numba")
    rng = np.random.default_rng(5)
    cloud = np.concatenate([rng.normal(0, 0.02, (1500, 3)), rng.normal(0, 8, (2500, 3)),
                            lattice(500, 2), [[400.0, -300.0, 20.0]]]).astype(np.float32)  # (4501, 3)
    a = knn_self(cloud, 9, return_index=True, backend="numba")
    b = knn_self(cloud, 9, return_index=True, backend="pykdtree")
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    ref_d, ref_i = brute(cloud[:1500], 9)  # the dense cluster alone, brute force
    c = knn_self(cloud[:1500], 9, return_index=True, sqr_dists=True, backend="numba")
    assert np.array_equal(c[0], ref_d) and np.array_equal(c[1], ref_i)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("bound", [None, 0.5])
def test_grid_order_rows_are_the_same_neighbours_in_another_order(backend, bound):
    """grid_order=True: row r is point order[r], indices are rows; mapped back through order,
    distances, neighbours and ranks (ties by original index) equal brute force."""
    rng = np.random.default_rng(7)
    smooth = (rng.random((500, 3)) * np.array([9.0, 4.0, 1.0])).astype(np.float32)
    for cloud in (smooth, lattice(300, 3)):
        ref_d, ref_i = brute(cloud, 9, bound)
        d, i, order = knn_self(cloud, 9, return_index=True, sqr_dists=True, backend=backend, grid_order=True,
                               distance_upper_bound=bound)
        assert order.dtype == np.int64 and np.array_equal(np.sort(order), np.arange(len(cloud)))
        assert np.array_equal(d, ref_d[order])
        found = i >= 0
        assert np.array_equal(found, ref_i[order] >= 0)
        assert np.array_equal(order[i[found]], ref_i[order][found])
        d2, order2 = knn_self(cloud, 9, backend=backend, grid_order=True, distance_upper_bound=bound)  # metres, no index
        assert np.array_equal(order2, order) and np.array_equal(d2, np.sqrt(ref_d[order]))
    d, i, order = knn_self(np.zeros((0, 3), np.float32), 9, return_index=True, backend=backend, grid_order=True)
    assert d.shape == i.shape == (0, 9) and order.shape == (0,)


@pytest.mark.skipif(not HAS_NUMBA, reason="numba not installed")
def test_grid_order_of_the_numba_backend_is_the_grid_not_the_input():
    rng = np.random.default_rng(1)
    cloud = (rng.random((3000, 3)) * np.array([80.0, 40.0, 2.0])).astype(np.float32)
    _, order = knn_self(cloud, 5, backend="numba", grid_order=True)
    assert not np.array_equal(order, np.arange(len(cloud)))  # a real reordering, checked above to be exact


@pytest.mark.skipif(not HAS_NUMBA, reason="numba not installed")
def test_kept_index_arrays_are_per_thread_and_any_size():
    """The numba search keeps its index arrays between calls, one set per thread: calls from two
    threads at once, on clouds of other sizes in turn, each equal brute force."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(11)
    clouds = [(rng.random((n, 3)) * np.array([7.0, 5.0, 1.0])).astype(np.float32) for n in (700, 60, 450, 5, 700)]
    refs = [brute(c, 9) for c in clouds]

    def run(j):
        return [knn_self(clouds[(j + r) % len(clouds)], 9, return_index=True, sqr_dists=True, backend="numba")
                for r in range(len(clouds))]

    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(run, range(2)))
    for j, res in enumerate(results):
        for r, (d, i) in enumerate(res):
            ref_d, ref_i = refs[(j + r) % len(clouds)]
            assert np.array_equal(d, ref_d) and np.array_equal(i, ref_i)
