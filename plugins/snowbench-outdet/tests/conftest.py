"""Fixtures of the plugin's tests: wads-mini from ../shared/data beside the snowbench checkout
(skipped with a reason when absent)."""

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data"


@pytest.fixture(scope="session")
def outdet_wads_root() -> Path:
    root = SHARED_DATA / "wads-mini"
    if not root.is_dir():
        pytest.skip(f"real scans not found at {SHARED_DATA} (the ../shared/data folder beside the repository)")
    return root


def pytest_collection_modifyitems(config, items):
    # The filter's tests compare float results (the official pooled counts, the fast forward
    # against the reference modules): snowbench's `make test-isa` reruns tests marked `kernels`
    # under other CPU kernels. The marker is registered by snowbench's own pytest configuration.
    for item in items:
        if item.path.name == "test_outdet_filter.py":
            item.add_marker(pytest.mark.kernels)
