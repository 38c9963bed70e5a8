"""pytest-benchmark timings of LiSnowNet inference, one 64 x 2048 scan at a time.

Disabled by default (pyproject's addopts has ``--benchmark-disable``: each function then runs
once, as a smoke test). To time::

    nice .venv/bin/pytest tests/test_bench_lisnownet.py --benchmark-enable

The speed figures (with thread counts, side by side) come from ``benchmarks/bench_lisnownet.py``;
timings are never asserted in unit tests.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def scan():
    from snowbench.datasets.toy import make_toy_scan

    return make_toy_scan(seed=0, n_surface=100_000, n_snow=5_000)


@pytest.fixture(scope="module")
def filt():
    from snowbench.filters.lisnownet import LiSnowNet

    f = LiSnowNet()
    f.prepare()
    return f


@pytest.mark.benchmark(group="lisnownet-64x2048")
@pytest.mark.slow
def test_bench_lisnownet_filter(benchmark, filt, scan):
    mask = benchmark(filt.predict_snow, scan)
    assert mask.shape == (len(scan),) and mask.dtype == bool


@pytest.mark.benchmark(group="lisnownet-64x2048")
@pytest.mark.slow
def test_bench_lisnownet_network(benchmark, filt, scan):
    from snowbench.filters.lisnownet import FEATURE_CHANNELS
    from snowbench.filters.lisnownet.model import residual_image

    from snowbench.nn.rangeimage import scan_to_range_image

    img, _ = scan_to_range_image(scan, FEATURE_CHANNELS)
    res = benchmark(residual_image, filt.model_, img)
    assert res.shape == (2, 64, 2048) and np.isfinite(res).all()


@pytest.mark.benchmark(group="lisnownet-64x2048")
@pytest.mark.slow
def test_bench_lisnownet_published_shape_forward(benchmark):
    """A forward of the published shape and parameter count (benchmarks/_lisnownet_published.py)
    beside the filter above: LiSnowNet end to end / this forward is issue 13's ratio."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import _lisnownet_published

    model = _lisnownet_published.build()
    x = torch.rand(1, 2, 64, 2048)

    def forward():
        with torch.inference_mode():
            return model(x)[1]

    assert benchmark(forward).shape == (1, 2, 64, 2048)


@pytest.mark.benchmark(group="lisnownet-64x2048")
@pytest.mark.slow
def test_bench_lisnownet_reference_path(benchmark, scan):
    from snowbench.filters.lisnownet import LiSnowNet

    f = LiSnowNet(backend="torch-reference")
    f.prepare()
    mask, score = benchmark(f.predict_with_score, scan)
    assert mask.shape == score.shape == (len(scan),)
