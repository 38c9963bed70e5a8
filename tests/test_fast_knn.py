"""The numba grid kNN (filters/_gridknn.py) returns exactly the squared float32 distances of brute
force and of pykdtree, and knn_self picks a backend with the same results either way."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from snowbench.filters._neighbors import build_tree, knn, knn_backend, knn_self

numba = pytest.importorskip("numba", reason="numba not installed: only the pykdtree backend exists")

from snowbench.filters._gridknn import grid_knn_sqdist  # noqa: E402

FRAME = Path(__file__).resolve().parents[2] / "shared" / "data" / "wads-mini" / "sequences" / "36" / "velodyne" / "042223.bin"


def brute_sqdist(p: np.ndarray, k: int, bound: float | None = None) -> np.ndarray:
    """(N, k) k smallest squared float32 distances, pykdtree's float32 order of operations."""
    diff = p[:, None, :] - p[None, :, :]  # (N, N, 3) float32
    d = diff[..., 0] * diff[..., 0]
    d = d + diff[..., 1] * diff[..., 1]
    d = d + diff[..., 2] * diff[..., 2]  # (N, N) float32
    d = np.sort(d, axis=1)[:, :k]
    if d.shape[1] < k:
        d = np.pad(d, ((0, 0), (0, k - d.shape[1])), constant_values=np.inf)
    if bound is not None:
        d[d >= np.float32(float(bound) ** 2)] = np.inf  # strict, threshold as pykdtree stores it
    return d


def frame_points() -> np.ndarray:
    if not FRAME.exists():
        pytest.skip(f"wads-mini frame not found at {FRAME}")
    pts = np.fromfile(FRAME, dtype=np.float32).reshape(-1, 4)  # (N, 4)
    return np.ascontiguousarray(np.unique(pts, axis=0)[:, :3])  # (121699, 3) float32


@pytest.mark.parametrize("n", [1, 2, 5, 60, 900])
@pytest.mark.parametrize("k", [1, 2, 5, 9])
def test_random_clouds_with_duplicates_and_ties_equal_brute_force(n, k):
    rng = np.random.default_rng(n * 10 + k)
    p = (rng.random((n, 3)) * np.array([6.0, 3.0, 1.0])).astype(np.float32)  # (n, 3)
    p[n // 2:n // 2 + n // 4] = p[:n // 4]  # exact duplicates: zero distances beyond column 0
    p[: n // 3, 2] = np.float32(0.5)  # a plane
    q = (rng.integers(0, 5, (n, 3)) * np.float32(0.25)).astype(np.float32)  # lattice: many ties
    for cloud in (p, q):
        ref = brute_sqdist(cloud, k)
        for cell in (0.01, 0.3, 50.0):  # many tiny columns, a few, one: speed only, same result
            assert np.array_equal(grid_knn_sqdist(cloud, k, cell_m=cell), ref), (n, k, cell)


def test_far_outlier_and_dense_cluster():
    # ranges of density over 5 orders of magnitude, as in a LiDAR frame with a stray return
    rng = np.random.default_rng(7)
    p = np.concatenate([rng.normal(0, 0.01, (300, 3)), rng.normal(0, 5, (300, 3)),
                        [[900.0, -700.0, 30.0]]]).astype(np.float32)  # (601, 3)
    for k in (1, 4, 6):
        assert np.array_equal(grid_knn_sqdist(p, k), brute_sqdist(p, k))


@pytest.mark.parametrize("bound", [0.05, 0.25, 0.3535534, 1.0])
def test_upper_bound_equals_brute_force_and_pykdtree(bound):
    rng = np.random.default_rng(3)
    q = (rng.integers(0, 8, (500, 3)) * np.float32(0.25)).astype(np.float32)  # distances on the bound
    got = knn_self(q, 6, bound, sqr_dists=True, backend="numba")
    assert np.array_equal(got, brute_sqdist(q, 6, bound))
    assert np.array_equal(got, knn(build_tree(q), 6, bound, sqr_dists=True))


@pytest.mark.data
def test_real_frame_crop_equals_brute_force():
    pts = frame_points()
    crop = pts[np.argsort(np.linalg.norm(pts - pts[1000], axis=1), kind="stable")[:2500]]  # (2500, 3)
    for k in (3, 5, 6):
        assert np.array_equal(grid_knn_sqdist(crop, k), brute_sqdist(crop, k))


@pytest.mark.data
def test_full_frame_equals_pykdtree_both_backends():
    pts = frame_points()
    for k, bound in ((5, None), (6, None), (3, 4.2)):
        ref = knn(build_tree(pts), k, bound, sqr_dists=True)  # (N, k) float32
        assert np.array_equal(knn_self(pts, k, bound, sqr_dists=True, backend="numba"), ref)
        assert np.array_equal(knn_self(pts, k, bound, sqr_dists=True, backend="pykdtree"), ref)
    # non-squared distances: sqrt of the same float32 values
    assert np.array_equal(knn_self(pts, 5, backend="numba"), knn(build_tree(pts), 5))


def test_backend_selection_and_errors(monkeypatch):
    monkeypatch.setenv("SNOWBENCH_KNN", "pykdtree")
    assert knn_backend() == "pykdtree"
    monkeypatch.setenv("SNOWBENCH_KNN", "numba")
    assert knn_backend() == "numba"
    monkeypatch.setenv("SNOWBENCH_KNN", "faiss")
    with pytest.raises(ValueError, match="SNOWBENCH_KNN"):
        knn_backend()
    monkeypatch.delenv("SNOWBENCH_KNN")
    assert knn_backend() == "numba"
    p = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="backend"):
        knn_self(p, 2, backend="scipy")
    with pytest.raises(ValueError, match="k must be"):
        knn_self(p, 0)
    assert knn_self(np.zeros((0, 3), np.float32), 3).shape == (0, 3)
    with pytest.raises(ValueError, match="finite"):
        grid_knn_sqdist(np.array([[0, 0, np.nan]], np.float32), 1)


def test_import_snowbench_and_filters_do_not_import_numba():
    code = ("import sys, snowbench, snowbench.filters.dsor, snowbench.filters.ddior, snowbench.filters.dror; "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=dict(os.environ))
    assert out.stdout.strip() == "False"


def test_fallback_when_numba_is_missing_gives_the_same_filter_masks(tmp_path):
    # a fresh interpreter where `import numba` fails: knn_self must pick pykdtree by itself
    code = f"""
import sys, numpy as np
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == 'numba' or name.startswith('numba.'):
            raise ImportError('blocked for the test')
sys.meta_path.insert(0, Block())
from snowbench.filters._neighbors import knn_backend, knn_self
assert knn_backend() == 'pykdtree'
rng = np.random.default_rng(5)
p = rng.random((3000, 3)).astype(np.float32) * 20
np.save({str(tmp_path / 'p.npy')!r}, p)
np.save({str(tmp_path / 'd.npy')!r}, knn_self(p, 5, sqr_dists=True))
assert 'numba' not in sys.modules
"""
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    p = np.load(tmp_path / "p.npy")
    assert np.array_equal(np.load(tmp_path / "d.npy"), knn_self(p, 5, sqr_dists=True, backend="numba"))


@pytest.mark.parametrize("offset", [1e4, -3e4])
def test_far_from_origin_thin_cloud_and_too_fine_cells(offset):
    # float rounding of column edges at large coordinates; an axis of ~zero extent; a cell so
    # fine that level 0 would exceed MAX_COLUMNS and the grid coarsens itself
    rng = np.random.default_rng(11)
    p = (rng.random((800, 3)) * np.array([50.0, 0.001, 3.0]) + offset).astype(np.float32)  # (800, 3)
    p[::7] = p[1::7]
    for k in (1, 4, 7):
        ref = brute_sqdist(p, k)
        assert np.array_equal(grid_knn_sqdist(p, k), ref)
        assert np.array_equal(grid_knn_sqdist(p, k, cell_m=1e-4), ref)
