"""Every built-in filter's per-scan counts against its golden file
(tests/goldens/<filter>-v<version>.json), through the project's own pytest plugin: on the toy
dataset (3 scans, always) and on the first wads-mini frame (skipped without ../shared/data).

Regenerate after an intended change:  .venv/bin/pytest tests/test_goldens.py --snowbench-regen
"""

import pytest

import snowbench
from snowbench.base import MissingInputError, NotFittedError
from snowbench.registry import filters as filter_registry

try:  # shipped weights may be absent in a fresh checkout
    from snowbench.nn.checkpoint import CheckpointError
except ImportError:  # pragma: no cover
    CheckpointError = NotFittedError

BUILTIN = sorted(e.name for e in snowbench.list_filters() if e.origin.startswith("snowbench.")
                 or e.name in ("liornet",))


# Learned filters' masks come from a network's float32 scores, which move by rounding between
# CPU kernel classes (AVX2 vs torch's portable kernels on the 12 wads-mini frames: scores up to
# 1.4e-6 apart, 0 of 1,486,441 decisions changed). Their goldens are exact under the kernel class
# they were written under and allow ceil(1e-5 * n_points) points to change class under another
# (2 per WADS frame, 1 per toy scan); see snowbench.testing.golden. Classical filters: exact.
LEARNED_KERNEL_TOLERANCE = 1e-5


def _check(name, golden, dataset, max_scans=None):
    entry = filter_registry.entry(name)
    if not entry.available:
        pytest.skip(f"{name} unavailable: {entry.error}")
    try:
        filt = snowbench.create_filter(name)
        kt = LEARNED_KERNEL_TOLERANCE if filt.card.family == "learned" else 0.0
        golden.check(filt, dataset, max_scans=max_scans, kernel_tolerance=kt)
    except (NotFittedError, MissingInputError, ImportError, CheckpointError) as exc:
        pytest.skip(f"{name} cannot run here: {type(exc).__name__}: {exc}")


@pytest.mark.parametrize("name", BUILTIN)
@pytest.mark.slow
def test_builtin_filter_matches_golden(name, snowbench_golden):
    _check(name, snowbench_golden, snowbench.create_dataset("toy", n_scans=3))


@pytest.mark.data
@pytest.mark.parametrize("name", BUILTIN)
@pytest.mark.slow
def test_builtin_filter_matches_golden_on_wads_mini(name, snowbench_golden, wads_root):
    _check(name, snowbench_golden, snowbench.create_dataset("wads", root=str(wads_root)), max_scans=1)
