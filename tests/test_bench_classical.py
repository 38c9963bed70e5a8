"""pytest-benchmark timings of the classical filters on one de-duplicated wads-mini frame.

Disabled by default (pyproject's addopts has ``--benchmark-disable``: each function then runs
once, as a smoke test, and nothing is timed). To time them, in the group "classical-042223"
next to Open3D's ``remove_radius_outlier`` on the same frame:

    nice .venv/bin/pytest tests/test_bench_classical.py --benchmark-enable
    nice .venv/bin/pytest tests/test_bench_classical.py --benchmark-enable --benchmark-save=classical
    nice .venv/bin/pytest tests/test_bench_classical.py --benchmark-enable --benchmark-compare
        # compares with the last saved run (.benchmarks/); add --benchmark-compare-fail=median:10%
        # to fail on a 10 % slow-down

The speed target (50 ms median, 20 Hz) lives in ``benchmarks/bench_classical.py``, not here:
timings are never asserted in unit tests.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from snowbench.registry import filters as registry

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "wads-mini" / "sequences" / "36"
CLASSICAL = ["dror", "dsor", "lior", "dlior", "ddior", "ror", "sor"]


@pytest.fixture(scope="module")
def wads_frame():
    from snowbench.scan import Scan
    from snowbench.sensors import WADS64

    path = DATA / "velodyne" / "042223.bin"
    if not path.exists():
        pytest.skip(f"wads-mini not found at {DATA} (the ../shared/data folder beside the repository)")
    pts = np.unique(np.fromfile(path, dtype=np.float32).reshape(-1, 4), axis=0)  # (N, 4) de-duplicated
    return Scan(xyz=pts[:, :3], intensity=pts[:, 3], profile=WADS64, source_id="wads/36/042223")


@pytest.mark.slow  # the first filter of a fresh checkout pays the numba JIT compile (about 10 s)
@pytest.mark.benchmark(group="classical-042223")
@pytest.mark.parametrize("name", CLASSICAL)
def test_bench_filter(benchmark, wads_frame, name):
    if name not in registry:
        pytest.skip(f"{name} is not registered yet")
    if name in ("ror", "sor"):
        pytest.importorskip("open3d")
    f = registry.create(name)
    f.prepare()
    f.reset()
    mask = benchmark(f.predict_snow, wads_frame)
    assert mask.shape == (len(wads_frame),) and mask.dtype == bool
    assert 0 < mask.sum() < len(wads_frame)


@pytest.mark.benchmark(group="classical-042223")
def test_bench_open3d_radius_outlier_baseline(benchmark, wads_frame):
    o3d = pytest.importorskip("open3d")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(wads_frame.xyz.astype(np.float64)))
    _, keep = benchmark(pcd.remove_radius_outlier, nb_points=3, radius=0.08)
    assert 0 < len(keep) < len(wads_frame)
