"""pytest-benchmark timing of LIORNet CPU inference on one 64x2048 wads-mini frame, beside the
network forward alone and LIOR (the classical filter it builds on) in the same group.

Disabled by default (``--benchmark-disable`` in pyproject: each function runs once as a smoke
test). To time: ``nice .venv/bin/pytest tests/test_liornet_bench.py --benchmark-enable``.
The accuracy/speed report lives in ``benchmarks/liornet_wads.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "wads-mini" / "sequences" / "36"


@pytest.fixture(scope="module")
def wads_frame():
    from snowbench.scan import Scan
    from snowbench.sensors import WADS64

    path = DATA / "velodyne" / "042231.bin"
    if not path.exists():
        pytest.skip(f"wads-mini not found at {DATA} (the ../shared/data folder beside the repository)")
    pts = np.unique(np.fromfile(path, dtype=np.float32).reshape(-1, 4), axis=0)  # (N, 4) de-duplicated
    return Scan(xyz=pts[:, :3], intensity=pts[:, 3], profile=WADS64, source_id="wads/36/042231")


@pytest.fixture(scope="module")
def liornet_filter():
    from liornet.filter import SHIPPED_WEIGHTS, LIORNetFilter

    if not SHIPPED_WEIGHTS.is_file():
        pytest.skip(f"shipped weights not found: {SHIPPED_WEIGHTS}")
    f = LIORNetFilter()
    f.prepare()
    return f


@pytest.mark.benchmark(group="liornet-042231")
@pytest.mark.slow
def test_bench_liornet_predict(benchmark, wads_frame, liornet_filter):
    mask = benchmark(liornet_filter.predict_snow, wads_frame)
    assert mask.shape == (len(wads_frame),) and mask.dtype == bool


@pytest.mark.benchmark(group="liornet-042231")
@pytest.mark.slow
def test_bench_liornet_network_forward(benchmark, wads_frame, liornet_filter):
    import torch

    from liornet.data import prepare_sample

    x = torch.from_numpy(prepare_sample(wads_frame, with_labels=False)["x"])[None]  # (1, 4, 64, 2048)
    assert x.shape == (1, 4, 64, 2048)

    def forward():
        with torch.inference_mode():
            return liornet_filter.net_(x)[-1]

    out = benchmark(forward)
    assert out.shape == (1, 1, 64, 2048)


@pytest.mark.benchmark(group="liornet-042231")
def test_bench_lior_same_frame(benchmark, wads_frame):
    from snowbench.registry import filters as registry

    if "lior" not in registry:
        pytest.skip("lior is not registered yet")
    f = registry.create("lior")
    mask = benchmark(f.predict_snow, wads_frame)
    assert mask.shape == (len(wads_frame),)


@pytest.mark.benchmark(group="liornet-042231")
@pytest.mark.slow
def test_bench_liornet_predict_with_score_reference_path(benchmark, wads_frame):
    """The reference path (``backend="torch-reference"``: one projection and forward per pass,
    trained modules unchanged) beside the default path above, for the speed-up ratio."""
    from liornet.filter import LIORNetFilter

    f = LIORNetFilter(backend="torch-reference")
    f.prepare()
    mask, score = benchmark(f.predict_with_score, wads_frame)
    assert mask.shape == score.shape == (len(wads_frame),)


@pytest.mark.benchmark(group="liornet-042231")
@pytest.mark.slow
def test_bench_liornet_predict_with_score(benchmark, wads_frame, liornet_filter):
    mask, score = benchmark(liornet_filter.predict_with_score, wads_frame)
    assert mask.shape == score.shape == (len(wads_frame),)
