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
