"""Faults, round 3 (issue 25): non-finite checkpoints and scores, and the minor one-line cases.

Each test reproduces a reported failure and checks the behaviour the issue asks for."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from snowbench.base import FilterCard, FilterOutputError, SnowFilter, check_score
from snowbench.cli import main
from snowbench.registry import filters as filter_registry
from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

ROOT = Path(__file__).resolve().parents[1]


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("snowbench") and ": error: " in ln]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ---- item 3: checkpoints with NaN or inf tensors ------------------------------------------
def _poison(src: Path, dst: Path, pick, value=float("nan")) -> str:
    """Copy checkpoint ``src`` to ``dst`` with ``value`` written into one element of the first
    tensor whose key satisfies ``pick``; returns that key."""
    import torch

    obj = torch.load(src, map_location="cpu", weights_only=True)
    state = obj["state_dict"] if isinstance(obj, dict) and "state_dict" in obj else obj
    key = next(k for k in state if pick(k) and state[k].is_floating_point())
    t = state[key].clone()
    t.view(-1)[t.numel() // 2] = value
    state[key] = t
    torch.save(obj, dst)
    return key


@pytest.mark.torch
@pytest.mark.slow
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_liornet_checkpoint_with_a_nan_batchnorm_stat_is_refused_at_preflight(tmp_path, capsys, value):
    pytest.importorskip("torch")
    import snowbench

    src = Path(snowbench.create_filter("liornet").weights_path())
    bad = tmp_path / "nan.pt"
    key = _poison(src, bad, lambda k: k.endswith("running_mean"), value)
    out = tmp_path / "out"
    rc = main(["run", "--filters", "none,liornet", "--set", f"liornet.weights={bad}", "--dataset", "toy",
               "--out", str(out), "--executor", "serial"])
    assert rc == 2
    line = one_line_error(capsys)
    assert "nan.pt" in line and key in line and "non-finite" in line, line
    assert not out.exists()


@pytest.mark.torch
def test_lisnownet_checkpoint_with_a_nan_weight_is_refused_at_preflight(tmp_path, capsys):
    pytest.importorskip("torch")
    import snowbench

    src = Path(snowbench.create_filter("lisnownet").weights_path())
    bad = tmp_path / "nan.pt"
    key = _poison(src, bad, lambda k: k.endswith("weight"))
    out = tmp_path / "out"
    rc = main(["run", "--filters", "lisnownet", "--set", f"lisnownet.weights={bad}", "--dataset", "toy",
               "--out", str(out), "--executor", "serial"])
    assert rc == 2
    line = one_line_error(capsys)
    assert "nan.pt" in line and key in line and "non-finite" in line, line
    assert not out.exists()


@pytest.mark.torch
def test_outdet_state_dict_with_a_nan_is_refused_at_prepare(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("snowbench_outdet")
    from snowbench.nn import CheckpointError

    src = ROOT / "plugins" / "snowbench-outdet" / "snowbench_outdet" / "weights" / "outdet.pt"
    bad = tmp_path / "nan.pt"
    key = _poison(src, bad, lambda k: True)
    f = filter_registry.create("outdet", weights=str(bad))
    with pytest.raises(CheckpointError, match=rf"nan\.pt: tensor {key} has 1 non-finite"):
        f.prepare()


@pytest.mark.torch
def test_check_finite_names_the_first_bad_tensor_and_counts_its_values(tmp_path):
    import torch

    from snowbench.nn.checkpoint import CheckpointError, check_finite

    state = {"a.weight": torch.zeros(4), "b.running_var": torch.tensor([1.0, float("inf"), float("nan")]),
             "b.num_batches_tracked": torch.tensor(3), "c.bias": torch.tensor([float("-inf")])}
    with pytest.raises(CheckpointError, match=r"w\.pt: tensor b\.running_var has 2 non-finite value\(s\) .* of 3;"
                                              r" the weights are unusable; 1 more tensor"):
        check_finite(state, tmp_path / "w.pt")
    check_finite({"a": torch.ones(3), "n": torch.tensor(1)}, "w.pt")  # finite: no error


# ---- item 4: non-finite scores fail their scan ---------------------------------------------
class _NaNScore(SnowFilter):
    """Keeps every point; its score is NaN on every scan whose first x coordinate is negative
    (an independent, per-scan condition the test recomputes)."""

    card = FilterCard(name="test_nan_score", title="NaN score", family="baseline")

    def __init__(self, value: float = float("nan")) -> None:
        self.value = value

    def _predict(self, scan):
        return np.zeros(len(scan), dtype=bool)

    def _score(self, scan):
        s = np.zeros(len(scan), dtype=np.float64)  # 1e39 becomes inf only in float32
        if scan.xyz[0, 0] < 0:
            s[3] = self.value
        return s


class _RawScore(_NaNScore):
    """Overrides the public ``predict_with_score`` (bypassing the base class's checks), as a
    plugin might, and returns a float64 NaN score on the same scans."""

    card = FilterCard(name="test_raw_score", title="raw score", family="baseline")
    score_is_free = True

    def predict_with_score(self, scan):
        s = np.zeros(len(scan), dtype=np.float64)
        if scan.xyz[0, 0] < 0:
            s[-1] = self.value
        return np.zeros(len(scan), dtype=bool), s


@pytest.fixture
def score_plugins():
    filter_registry.names()
    for cls in (_NaNScore, _RawScore):
        filter_registry.unregister(cls.card.name)
        filter_registry.register(cls.card.name, cls)
    yield
    for cls in (_NaNScore, _RawScore):
        filter_registry.unregister(cls.card.name)


def _toy_bad_scans(n: int) -> set[int]:
    ds = DatasetSpec.of("toy", n_scans=n).build()
    return {i for i in range(n) if ds.load(i).xyz[0, 0] < 0}


@pytest.mark.parametrize("name", ["test_nan_score", "test_raw_score"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), 1e39])
def test_non_finite_scores_fail_their_scan(tmp_path, score_plugins, name, value):
    n = 6
    want_bad = _toy_bad_scans(n)
    assert 0 < len(want_bad) < n, "the toy data should give both kinds of scan"
    run = run_benchmark([FilterSpec.of(name, value=value)], [DatasetSpec.of("toy", n_scans=n)], run_dir=tmp_path / "r")
    rec = pd.read_csv(run / "records.csv")
    failed = set(rec.loc[rec["status"] == "error", "scan_index"])
    assert failed == want_bad
    assert rec.loc[rec["status"] == "error", "error"].str.contains("FilterOutputError: .* non-finite").all()
    assert json.loads((run / "manifest.json").read_text())["status"] == "complete_with_errors"


def test_non_finite_scores_are_listed_under_the_table_and_exit_3(tmp_path, score_plugins, capsys):
    rc = main(["run", "--filters", "none,test_raw_score", "--dataset", "toy", "--dataset-param", "n_scans=6",
               "--out", str(tmp_path / "r"), "--executor", "serial", "--quiet"])
    out, err = capsys.readouterr()
    assert rc == 3
    bad = sorted(_toy_bad_scans(6))
    listed = [ln for ln in err.splitlines() if ln.startswith("  test_raw_score on toy/")]
    assert [int(ln.split("toy/")[1][:3]) for ln in listed] == bad, err
    assert all("FilterOutputError: test_raw_score: the score holds 1 non-finite value(s)" in ln for ln in listed)
    assert f"error: {len(bad)} of 12 scan result(s) failed" in err
    assert "test_raw_score" in out  # its other scans are in the table


def test_check_score_against_numpy():
    s = np.array([0.0, 1.0, np.nan, 2.0, np.inf], dtype=np.float64)
    with pytest.raises(FilterOutputError, match=r"f: the score holds 2 non-finite value\(s\) .* of 5, first at point 2"):
        check_score("f", s, 5)
    with pytest.raises(TypeError, match="shape"):
        check_score("f", np.zeros(4), 5)
    with pytest.raises(TypeError, match="dtype"):
        check_score("f", np.array(["a"] * 5), 5)
    ok = check_score("f", np.arange(5, dtype=np.float64), 5)
    assert ok.dtype == np.float32 and np.array_equal(ok, np.arange(5, dtype=np.float32))
