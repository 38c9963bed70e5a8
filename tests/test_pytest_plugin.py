"""The snowbench pytest plugin, exercised on a throw-away project via pytester."""

import json

pytest_plugins = ["pytester"]

CONFTEST = '''
import os
import numpy as np
from snowbench.base import FilterCard, SnowFilter


class DarkPoints(SnowFilter):
    """Flags points darker than a threshold (test filter)."""

    card = FilterCard(name="darkpoints", title="Dark", inputs=("intensity",),
                      deterministic=os.environ.get("SB_DET", "1") == "1")

    def __init__(self, max_intensity: float = 2.0):
        self.max_intensity = max_intensity

    def _predict(self, scan):
        extra = int(os.environ.get("SB_FLIP", "0"))  # simulates a behaviour change
        mask = np.asarray(scan.intensity) < self.max_intensity
        mask[:extra] = ~mask[:extra]
        return mask
'''

TEST = '''
import snowbench
from conftest import DarkPoints


def test_dark_points_golden(snowbench_golden):
    path = snowbench_golden.check(DarkPoints(), snowbench.create_dataset("toy", n_scans=2))
    assert path.name == "darkpoints-v1.json"
'''


def _project(pytester):
    pytester.makeconftest(CONFTEST)
    pytester.makepyfile(test_golden=TEST)


def test_missing_golden_fails_with_regen_hint(pytester):
    _project(pytester)
    res = pytester.runpytest("-p", "no:cacheprovider")
    res.assert_outcomes(failed=1)
    res.stdout.fnmatch_lines(["*no golden file*darkpoints-v1.json*--snowbench-regen*"])


def test_regen_writes_golden_with_provenance_then_passes(pytester):
    _project(pytester)
    res = pytester.runpytest("--snowbench-regen")
    res.assert_outcomes(passed=1)
    res.stdout.fnmatch_lines(["*snowbench goldens written*", "*tests/goldens/darkpoints-v1.json"])
    data = json.loads((pytester.path / "tests/goldens/darkpoints-v1.json").read_text())
    (case,) = data["cases"].values()
    assert case["params"] == {"max_intensity": 2.0}
    assert set(case["provenance"]) >= {"commit", "command", "environment", "created_at"}
    assert "--snowbench-regen" in case["provenance"]["command"]
    # Counts are the filter's real counts on the toy scans (independent recomputation).
    import numpy as np

    import snowbench
    ds = snowbench.create_dataset("toy", n_scans=2)
    for row, scan in zip(case["scans"], ds, strict=True):
        mask = np.asarray(scan.intensity) < 2.0
        lab = np.asarray(scan.label)
        assert row["tp"] == int((mask & (lab == 1)).sum()) and row["fp"] == int((mask & (lab == 0)).sum())
    pytester.runpytest().assert_outcomes(passed=1)


def test_one_changed_point_fails_a_deterministic_filter(pytester, monkeypatch):
    _project(pytester)
    pytester.runpytest("--snowbench-regen").assert_outcomes(passed=1)
    monkeypatch.setenv("SB_FLIP", "1")
    res = pytester.runpytest()
    res.assert_outcomes(failed=1)
    res.stdout.fnmatch_lines(["*darkpoints drifted from*scan toy/000*"])


def test_nondeterministic_filter_uses_tolerance(pytester, monkeypatch):
    _project(pytester)
    monkeypatch.setenv("SB_DET", "0")
    pytester.runpytest("--snowbench-regen").assert_outcomes(passed=1)
    monkeypatch.setenv("SB_FLIP", "3")   # 3 of ~8600 points: well inside |Δ| ≤ 0.01
    pytester.runpytest().assert_outcomes(passed=1)
    monkeypatch.setenv("SB_FLIP", "800")  # a real change: pooled metrics move by > 0.01
    res = pytester.runpytest()
    res.assert_outcomes(failed=1)
    res.stdout.fnmatch_lines(["*pooled*tolerance*"])


def test_changed_params_have_no_golden_case(pytester):
    _project(pytester)
    pytester.runpytest("--snowbench-regen").assert_outcomes(passed=1)
    pytester.makepyfile(test_golden=TEST.replace("DarkPoints()", "DarkPoints(max_intensity=3.0)"))
    res = pytester.runpytest()
    res.assert_outcomes(failed=1)
    res.stdout.fnmatch_lines(["*no golden case*max_intensity*3.0*"])


def test_golden_dir_option(pytester):
    _project(pytester)
    pytester.runpytest("--snowbench-regen", "--snowbench-golden-dir", "elsewhere").assert_outcomes(passed=1)
    assert (pytester.path / "elsewhere/darkpoints-v1.json").is_file()
    res = pytester.runpytest("--help")
    res.stdout.fnmatch_lines(["*--snowbench-regen*"])


def test_case_id_ignores_where_the_data_lives_but_not_what_it_is():
    from snowbench.testing.golden import case_id

    def case(**params):
        return {"dataset": {"name": "wads", "params": params}, "params_hash": "abc"}

    assert case_id(case(root="../shared/data/wads-mini", dedup=True)) == case_id(case(root="/ci/data/wads-mini", dedup=True))
    assert case_id(case(root="x", dedup=True)) != case_id(case(root="x", dedup=False))


def _scan_counts(tp, fp, fn, tn, ignored=0):
    return {"scan_id": "s/0", "n_points": tp + fp + fn + tn + ignored, "n_pred_snow": tp + fp,
            "tp": tp, "fp": fp, "fn": fn, "tn": tn, "ignored": ignored}


def _case(scan, kernels, kernel_tolerance=None):
    case = {"dataset": {"fingerprint": "f", "scan_ids": ["s/0"]}, "deterministic": True, "scans": [scan],
            "pooled": {}, "kernels": kernels}
    if kernel_tolerance is not None:
        case["kernel_tolerance"] = kernel_tolerance
    return case


def test_kernel_tolerance_is_exact_on_the_recorded_kernels_and_bounded_elsewhere():
    from snowbench.testing.golden import compare_case

    golden = _case(_scan_counts(100, 10, 20, 9870), "x86_64 torch-2.13.0 aten-AVX2 onednn-AVX2", 1e-3)  # 10 of 10,000
    two_moved = _scan_counts(101, 9, 19, 9871)  # one fn -> tp, one fp -> tn
    # the kernels it was written under: exact, even within the tolerance
    assert compare_case(golden, _case(two_moved, golden["kernels"]))
    assert not compare_case(golden, _case(_scan_counts(100, 10, 20, 9870), golden["kernels"]))
    # other kernels: up to ceil(1e-3 * 10,000) = 10 points may change class
    other = "x86_64 torch-2.13.0 aten-DEFAULT onednn-SSE4.1"
    assert not compare_case(golden, _case(two_moved, other))
    assert not compare_case(golden, _case(_scan_counts(105, 5, 15, 9875), other))  # exactly 10
    (why,) = compare_case(golden, _case(_scan_counts(106, 5, 14, 9875), other))  # 11
    assert "11 points moved, more than the kernel tolerance 10" in why and "aten-DEFAULT" in why
    # every moved point must be accounted for: tp + fn and fp + tn stay, as does n_points
    (why,) = compare_case(golden, _case({**two_moved, "fn": 20}, other))
    assert "n_points" in why or "do not balance" in why
    # no tolerance, or a golden written before kernels were recorded: exact everywhere
    assert compare_case({**golden, "kernel_tolerance": 0.0}, _case(two_moved, other))
    old = {k: v for k, v in golden.items() if k != "kernels"}
    assert compare_case(old, _case(two_moved, other))


def test_kernel_tolerance_is_written_into_the_golden(pytester):
    pytester.makeconftest(CONFTEST)
    pytester.makepyfile(test_golden=TEST.replace("n_scans=2))", "n_scans=2), kernel_tolerance=1e-4)"))
    pytester.runpytest("--snowbench-regen").assert_outcomes(passed=1)
    data = json.loads((pytester.path / "tests/goldens/darkpoints-v1.json").read_text())
    (case,) = data["cases"].values()
    assert case["kernel_tolerance"] == 1e-4 and case["kernels"].split()[0]
    pytester.runpytest().assert_outcomes(passed=1)
