"""Faults, round 3 (issue 25): non-finite checkpoints and scores, and the minor one-line cases.

Each test reproduces a reported failure and checks the behaviour the issue asks for."""

from __future__ import annotations

from pathlib import Path

import pytest

from snowbench.cli import main
from snowbench.registry import filters as filter_registry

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
