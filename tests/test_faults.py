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


# ---- item 9: the minor cases, one line each --------------------------------------------------
def _wads_pair(root: Path, wads_root: Path) -> Path:
    """Two frames of wads-mini copied under ``root`` (a tree a test may damage)."""
    import shutil

    for sub, ext in (("velodyne", ".bin"), ("labels", ".label")):
        d = root / "sequences" / "36" / sub
        d.mkdir(parents=True)
        for f in ("042223", "042224"):
            shutil.copy(wads_root / "sequences" / "36" / sub / f"{f}{ext}", d / f"{f}{ext}")
    return root


@pytest.mark.parametrize("damage, needle", [
    ("loop", "point file cannot be read: {bin} (Too many levels of symbolic links)"),
    ("directory", "point file is a directory, not a file: {bin}"),
])
def test_unreadable_point_files_are_bad_input(tmp_path, wads_root, capsys, damage, needle):
    root = _wads_pair(tmp_path / "w", wads_root)
    b = root / "sequences" / "36" / "velodyne" / "042224.bin"
    b.unlink()
    if damage == "loop":
        b.symlink_to(b.name)  # a link to itself
    else:
        b.mkdir()
    out = tmp_path / "out"
    rc = main(["run", "--filters", "none", "--dataset", "wads", "--data-root", str(root), "--out", str(out), "--quiet"])
    assert rc == 2
    assert needle.format(bin=b) in one_line_error(capsys)
    assert not out.exists()


def test_a_coordinate_near_the_float32_limit_warns_nothing_in_dror():
    import warnings
    from dataclasses import replace

    from snowbench.datasets.toy import make_toy_scan

    import snowbench

    scan = make_toy_scan()
    xyz = np.array(scan.xyz)
    xyz[0] = (3e38, 0.0, 0.0)
    far = replace(scan, xyz=xyz)
    rest = replace(scan, xyz=xyz[1:], intensity=np.asarray(scan.intensity)[1:], label=np.asarray(scan.label)[1:],
                   ring=None if scan.ring is None else np.asarray(scan.ring)[1:], meta={})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mask, score = snowbench.create_filter("dror").predict_with_score(far)
    assert mask[0] and np.isfinite(score).all()
    # the far point is nobody's neighbour: every other point is decided as without it
    assert np.array_equal(mask[1:], snowbench.create_filter("dror").predict_snow(rest))


@pytest.mark.torch
def test_a_raw_pickle_checkpoint_is_one_line_without_torch_warnings(tmp_path, capsys):
    pytest.importorskip("torch")
    import pickle

    bad = tmp_path / "raw.pt"
    bad.write_bytes(pickle.dumps({"state_dict": [1, 2, 3]}, protocol=4))
    assert main(["run", "--filters", "liornet", "--set", f"liornet.weights={bad}", "--dataset", "toy",
                 "--out", str(tmp_path / "o"), "--executor", "serial", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert [ln for ln in err.splitlines() if ln.strip()] == [ln for ln in err.splitlines() if "snowbench: error:" in ln]
    assert "raw.pt: cannot be read" in err and "weights_only loading refused it" in err and "UserWarning" not in err
    assert "weights_only` set to `False`" not in err  # torch's advice to load it unsafely is not repeated


@pytest.mark.torch
def test_liornet_on_cuda_without_cuda_is_one_line(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    assert main(["run", "--filters", "liornet", "--set", "liornet.device=cuda", "--dataset", "toy",
                 "--out", str(tmp_path / "o"), "--executor", "serial", "--quiet"]) == 2
    line = one_line_error(capsys)
    assert "FilterParamError: liornet: device 'cuda' requested but CUDA is not available" in line, line


def test_synth_on_a_full_disk_says_disk_full_and_names_the_file(tmp_path, monkeypatch, capsys):
    import contextlib

    import snowbench.datasets.synth_scan as S

    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")

    @contextlib.contextmanager
    def to_dev_full(path):  # every write goes to /dev/full, which fails as a full disk does
        yield Path("/dev/full")

    monkeypatch.setattr(S, "atomic_path", to_dev_full)
    out = tmp_path / "s"
    assert main(["synth", "--out", str(out), "--scans", "1"]) == 1
    line = one_line_error(capsys)
    assert "disk full" in line and str(out / "sequences" / "00" / "velodyne" / "000000.bin") in line, line


@pytest.mark.torch
@pytest.mark.parametrize("name", ["liornet", "lisnownet"])
def test_a_directory_as_weights_says_it_is_a_directory(tmp_path, capsys, name):
    pytest.importorskip("torch")
    d = tmp_path / "weights-dir"
    d.mkdir()
    assert main(["run", "--filters", name, "--set", f"{name}.weights={d}", "--dataset", "toy",
                 "--out", str(tmp_path / "o"), "--executor", "serial", "--quiet"]) == 2
    assert f"checkpoint {d}: is a directory, not a checkpoint file" in one_line_error(capsys)


class _Chatty(SnowFilter):
    """Keeps every point and prints a line per scan, as a debugging plugin might."""

    card = FilterCard(name="test_chatty", title="chatty", family="baseline")

    def __init__(self) -> None:
        pass

    def _predict(self, scan):
        print(f"CHATTY {scan.source_id}")
        return np.zeros(len(scan), dtype=bool)


def test_a_plugins_prints_stay_out_of_the_table(tmp_path, capsys):
    filter_registry.names()
    filter_registry.unregister("test_chatty")
    filter_registry.register("test_chatty", _Chatty)
    try:
        rc = main(["run", "--filters", "test_chatty", "--dataset", "toy", "--out", str(tmp_path / "o"),
                   "--executor", "serial", "--quiet"])
    finally:
        filter_registry.unregister("test_chatty")
    out, err = capsys.readouterr()
    assert rc == 0
    assert "CHATTY" not in out and "test_chatty" in out
    assert err.count("CHATTY toy/") >= 3  # warm-up and timed calls, on stderr


def test_compare_json_exit_codes_tell_drift_from_an_unwritable_output(tmp_path, capsys):
    base, same, other = tmp_path / "b", tmp_path / "s", tmp_path / "d"
    for d, p in ((base, 0.1), (same, 0.1), (other, 0.5)):  # another parameter set is drift
        assert main(["run", "--filters", "random", "--set", f"random.snow_probability={p}", "--dataset", "toy",
                     "--out", str(d), "--executor", "serial", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["compare", str(base), str(same), "-q", "--json", str(tmp_path / "ok.json")]) == 0
    assert json.loads((tmp_path / "ok.json").read_text())
    assert main(["compare", str(base), str(other), "-q", "--json", str(tmp_path / "drift.json")]) == 1  # drift
    capsys.readouterr()
    (tmp_path / "a-file").write_text("")
    unwritable = tmp_path / "a-file" / "x.json"  # under a regular file: cannot be created, even by root
    assert main(["compare", str(base), str(same), "-q", "--json", str(unwritable)]) == 4
    err = capsys.readouterr().err
    assert f"snowbench compare: error: cannot write --json {unwritable}" in err


def test_resume_of_a_regular_file_says_it_is_not_a_run_directory(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("not a run\n")
    assert main(["run", "--resume", str(f), "--quiet"]) == 2
    assert f"{f} is a file, not a run directory" in one_line_error(capsys)
