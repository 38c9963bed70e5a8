"""pytest plugin (entry point ``pytest11``): golden-file regression checks for snow filters.

Installed with snowbench, it gives every project the fixture ``snowbench_golden``::

    def test_my_filter_is_stable(snowbench_golden):
        import snowbench
        snowbench_golden.check(MyFilter(radius_m=0.2), snowbench.create_dataset("toy"))

The first run (or any intended change) writes ``<golden dir>/<filter>-v<card.version>.json``::

    pytest --snowbench-regen            # (re)write goldens instead of comparing; tests pass

Afterwards the test fails when a deterministic filter changes any per-scan count, or a
non-deterministic one moves a pooled metric beyond its tolerance (default |Δ| ≤ 0.01; pass
``tolerance={"f1": 0.005}``). A filter whose masks depend on the CPU's floating-point kernels
(a network) passes ``kernel_tolerance=`` (a fraction of each scan's points): exact under the
kernel class the golden was written under, within that many points under another. Golden directory: ini option ``snowbench_golden_dir``
(default ``tests/goldens`` under the rootdir) or ``--snowbench-golden-dir``.

Kept import-light: numpy/snowbench are imported only when the fixture is used.
"""

from __future__ import annotations

from pathlib import Path

import pytest

_WRITTEN = []


def pytest_addoption(parser):
    group = parser.getgroup("snowbench", "snowbench golden files")
    group.addoption("--snowbench-regen", action="store_true", default=False,
                    help="rewrite snowbench golden files from the current code instead of comparing")
    group.addoption("--snowbench-golden-dir", default=None,
                    help="directory of snowbench golden files (overrides the ini option snowbench_golden_dir)")
    parser.addini("snowbench_golden_dir", "directory of snowbench golden files, relative to the rootdir",
                  default="tests/goldens")


class GoldenFixture:
    """What ``snowbench_golden`` returns: ``check(filter, dataset, max_scans=None, tolerance=None,
    kernel_tolerance=0.0)`` (see :mod:`snowbench.testing.golden` for the kernel tolerance)."""

    def __init__(self, directory: Path, regen: bool, nodeid: str):
        self.directory = Path(directory)
        self.regen = regen
        self.nodeid = nodeid

    def check(self, filt, dataset, max_scans=None, tolerance=None, kernel_tolerance=0.0) -> Path:
        from snowbench.testing.golden import GoldenMismatch, check_golden

        try:
            status, path = check_golden(filt, dataset, self.directory, regen=self.regen,
                                        command=f"pytest --snowbench-regen {self.nodeid}",
                                        max_scans=max_scans, tolerance=tolerance, kernel_tolerance=kernel_tolerance)
        except GoldenMismatch as exc:
            message = str(exc)
        else:
            message = None
        if message is not None:  # outside the except block: no chained traceback in the report
            pytest.fail(message, pytrace=False)
        if status == "written":
            _WRITTEN.append(str(path))
        return path


@pytest.fixture
def snowbench_golden(request):
    cfg = request.config
    d = cfg.getoption("snowbench_golden_dir") or cfg.getini("snowbench_golden_dir")
    d = Path(d)
    if not d.is_absolute():
        d = Path(cfg.rootpath) / d
    return GoldenFixture(d, bool(cfg.getoption("snowbench_regen")), request.node.nodeid)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if _WRITTEN:
        terminalreporter.write_sep("-", "snowbench goldens written")
        for p in sorted(set(_WRITTEN)):
            terminalreporter.write_line(p)
        _WRITTEN.clear()
