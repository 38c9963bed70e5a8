"""pytest-benchmark timings of exact de-duplication on one wads-mini frame (group "dedup-042223"):
np.unique(axis=0) (the code before issue 16) next to ``dedup_points``.

Disabled by default (``--benchmark-disable`` in pyproject's addopts: each runs once and its
result is checked against np.unique). To time them:

    nice .venv/bin/pytest tests/test_bench_dedup.py --benchmark-enable
"""

from __future__ import annotations

import numpy as np
import pytest
from snowbench.datasets._io import dedup_points, read_bin


@pytest.fixture(scope="module")
def frame(wads_root):
    return read_bin(wads_root / "sequences" / "36" / "velodyne" / "042223.bin")  # (N, 4) float32


def _np_unique(pts):
    u, idx, inv = np.unique(pts, axis=0, return_index=True, return_inverse=True)
    return u, idx, inv.reshape(-1)


@pytest.mark.parametrize("method", ["np.unique", "dedup_points"])
def test_bench_dedup(benchmark, frame, method):
    benchmark.group = "dedup-042223"
    fn = _np_unique if method == "np.unique" else dedup_points
    got = benchmark(fn, frame)
    want = _np_unique(frame)
    assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
