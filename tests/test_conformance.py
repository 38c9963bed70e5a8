"""Every built-in filter passes the conformance kit; the kit catches broken filters."""

import numpy as np
import pytest
from tinynets import TINY

import snowbench
from snowbench.base import FilterCard, SnowFilter
from snowbench.testing import check_filter, parametrize_with_checks


def _builtin_filters():
    """Every available filter with its defaults; the learned ones with tiny random networks
    (tests/tinynets.py): the kit checks contracts, not weights. With the shipped weights:
    test_learned_conformance_with_shipped_weights."""
    out = []
    for e in snowbench.list_filters():
        if e.available:
            out.append(snowbench.create_filter(e.name, **(TINY[e.name]() if e.name in TINY else {})))
    return out


@parametrize_with_checks(_builtin_filters())
def test_builtin_conformance(filter, check):
    check(filter)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TINY))
def test_learned_conformance_with_shipped_weights(name):
    entry = snowbench.registry.filters.entry(name)
    if not entry.available:
        pytest.skip(f"{name} unavailable: {entry.error}")
    report = check_filter(snowbench.create_filter(name))
    assert report.passed, report.format()


def test_every_registered_builtin_is_available():
    broken = {e.name: e.error for e in snowbench.list_filters() if not e.available}
    assert not broken, f"built-in filters failed to import: {broken}"


class _Reorders(SnowFilter):
    card = FilterCard(name="bad_order", title="sorts points", citation="test")

    def __init__(self):
        pass

    def _predict(self, scan):
        order = np.argsort(scan.xyz[:, 0])
        return (scan.xyz[order, 2] > 0)  # mask in sorted order: wrong


class _Mutates(SnowFilter):
    card = FilterCard(name="bad_state", title="changes params", citation="test")

    def __init__(self, k: int = 3):
        self.k = k + 1  # violates "store unchanged"

    def _predict(self, scan):
        return np.zeros(len(scan), bool)


class _NoIntensityCheck(SnowFilter):
    card = FilterCard(name="bad_inputs", title="forgets to declare intensity", citation="test", inputs=("intensity",))

    def __init__(self):
        pass

    def _predict(self, scan):
        return np.zeros(len(scan), bool)

    def check_inputs(self, scan):  # swallows the required-input check
        return None


@pytest.mark.parametrize("bad, failing", [(_Reorders(), "check_permutation_equivariant"),
                                          (_Mutates(), "check_params_roundtrip"),
                                          (_NoIntensityCheck(), "check_required_inputs")])
def test_kit_catches_broken_filters(bad, failing):
    report = check_filter(bad, raise_on_failure=False)
    assert report.results[failing] is not None, report.format()
    assert not report.passed
    with pytest.raises(AssertionError, match=failing):
        check_filter(bad)
    assert check_filter(bad, expected_failed_checks={failing: "known"}, raise_on_failure=False).results[failing]


class _OnePass(SnowFilter):
    """Implements only the shared hook: mask and score from one computation."""

    card = FilterCard(name="one_pass", title="one pass", citation="test")
    calls = 0

    def __init__(self, height_m: float = 0.0):
        self.height_m = height_m

    def _predict_and_score(self, scan):
        type(self).calls += 1
        score = (scan.xyz[:, 2] - np.float32(self.height_m)).astype(np.float32)
        return score > 0, score


class _PredictOnly(SnowFilter):
    card = FilterCard(name="predict_only", title="predict only", citation="test")

    def __init__(self):
        pass

    def _predict(self, scan):
        return scan.xyz[:, 0] > 0


def test_one_pass_hook_derives_predict_and_score():
    from snowbench.testing import make_check_scan

    f = _OnePass(height_m=0.5)
    scan = make_check_scan()
    assert f.has_score
    _OnePass.calls = 0
    mask, score = f.predict_with_score(scan)
    assert _OnePass.calls == 1, "predict_with_score must use the one shared pass"
    assert np.array_equal(mask, f.predict_snow(scan)) and np.array_equal(score, f.score_snow(scan))
    assert np.array_equal(mask, scan.xyz[:, 2] > 0.5)
    check_filter(f)
    g = _PredictOnly()
    assert not g.has_score
    m, s = g.predict_with_score(scan)
    assert s is None and np.array_equal(m, scan.xyz[:, 0] > 0)
    with pytest.raises(NotImplementedError, match="no per-point score"):
        g.score_snow(scan)
