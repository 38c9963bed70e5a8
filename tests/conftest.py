"""Shared fixtures. Real scans live in ../shared/data (beside the repository); tests that
need them use the ``shared_data`` fixture, which skips with a clear reason when absent."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session", autouse=True)
def _private_snowbench_cache():
    """Every test (and every `snowbench` subprocess it starts) uses a fresh temporary cache,
    so the suite never writes to the user's ~/.cache and never reads a stale entry."""
    old = os.environ.get("SNOWBENCH_CACHE")
    with tempfile.TemporaryDirectory(prefix="snowbench-test-cache-") as d:
        os.environ["SNOWBENCH_CACHE"] = d
        try:
            yield Path(d)
        finally:
            if old is None:
                os.environ.pop("SNOWBENCH_CACHE", None)
            else:
                os.environ["SNOWBENCH_CACHE"] = old


@pytest.fixture(scope="session", autouse=True)
def _private_snowbench_history(tmp_path_factory):
    """Runs the suite makes are recorded in a temporary history file (snowbench/history), never in
    results/runs/history.duckdb of the checkout; tests of the history choose their own file."""
    old = os.environ.get("SNOWBENCH_HISTORY")
    os.environ["SNOWBENCH_HISTORY"] = str(tmp_path_factory.mktemp("snowbench-history") / "history.duckdb")
    yield
    if old is None:
        os.environ.pop("SNOWBENCH_HISTORY", None)
    else:
        os.environ["SNOWBENCH_HISTORY"] = old


@pytest.fixture(scope="session")
def faulty_env(tmp_path_factory):
    """Environment for subprocesses in which the faulty test plugins (tests/faulty_plugin_dist)
    are installed."""
    import shutil
    import subprocess
    import sys

    build = tmp_path_factory.mktemp("faulty")
    target = build / "site"
    shutil.copytree(Path(__file__).parent / "faulty_plugin_dist", build / "src")
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                           "--target", str(target), str(build / "src")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(target), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not (SHARED_DATA / "wads-mini").is_dir():
        pytest.skip(f"real scans not found at {SHARED_DATA} (the ../shared/data folder beside the repository)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def wads_root(shared_data) -> Path:
    return shared_data / "wads-mini"


@pytest.fixture(scope="session")
def cadc_root(shared_data) -> Path:
    return shared_data / "cadc-mini"


# Test modules that compare float results across code paths or against recorded values, where
# the CPU's floating-point kernels (torch's ATen and oneDNN kernels, numpy's SIMD loops, numba's
# code) could decide the last bits: learned inference against its reference path, the goldens,
# the range-image projection, the classical filters and neighbour searches against brute force,
# the synthetic generator's recorded digest. `make test-isa` reruns exactly these (marker
# `kernels`) capped at AVX2 and at torch's portable kernels, so a machine with wider vectors
# sees what an AVX2-only one would compute. Training determinism and resume (same kernels in
# both runs of a test) are properties of the code and are not rerun.
KERNEL_MODULES = frozenset({
    "test_conformance.py", "test_datasets_io.py", "test_dror_dsor.py", "test_fast_knn.py", "test_goldens.py",
    "test_learned_inference.py", "test_lior_family.py", "test_liornet_losses.py", "test_liornet_pseudolabels.py",
    "test_liornet_train.py", "test_nn.py", "test_projection.py", "test_synthetic.py",
})


# A test that reads the real scans through these fixtures (directly or through another fixture)
# is marked `data` without saying so itself, so `make test-fast` never waits for real frames.
DATA_FIXTURES = frozenset({"shared_data", "wads_root", "cadc_root"})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in KERNEL_MODULES:
            item.add_marker(pytest.mark.kernels)
        if DATA_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.data)
