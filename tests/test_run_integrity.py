"""Run integrity: one writer per run, resume from the directory alone, pre-flight, exit codes,
isolation of misbehaving filters, one-line errors. Each case reproduces a reported failure."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from runkit import InterruptAfter

from snowbench.cli import main
from snowbench.runner import DatasetSpec, FilterSpec, RunError, run_benchmark

ROOT = Path(__file__).resolve().parents[1]
WADS = ROOT.parent / "shared" / "data" / "wads-mini"
COUNTS = ["filter_key", "scan_index", "tp", "fp", "fn", "tn", "n_pred_snow", "status"]

needs_wads = pytest.mark.skipif(not WADS.is_dir(), reason=f"real WADS scans not found at {WADS}")


def sb(args, env=None, cwd=None, timeout=300, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "snowbench.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=timeout, **kw)


def err_lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("snowbench") and ": error: " in ln]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def wads_copy(tmp_path: Path, frames=("042223", "042224")) -> Path:
    """A small WADS tree (copied into the test's temporary folder) that a test may damage."""
    root = tmp_path / "wads"
    for sub, ext in (("velodyne", ".bin"), ("labels", ".label")):
        d = root / "sequences" / "36" / sub
        d.mkdir(parents=True)
        for f in frames:
            shutil.copy(WADS / "sequences" / "36" / sub / f"{f}{ext}", d / f"{f}{ext}")
    return root


# ---- one writer per run directory ------------------------------------------------------------
@pytest.mark.slow
def test_second_writer_is_refused_and_the_first_run_is_complete(tmp_path, faulty_env):
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "snowbench.cli", "run", "--filters", "faulty_sleepy,none",
                              "--dataset", "toy", "--dataset-param", "n_scans=6", "--out", str(out), "--quiet"],
                             env=faulty_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not (out / "manifest.json").exists() and time.time() < deadline:
        time.sleep(0.05)
    assert (out / "manifest.json").exists(), "the first run never started"
    second = sb(["run", "--filters", "none", "--dataset", "toy", "--out", out, "--quiet"], env=faulty_env)
    assert first.poll() is None, "the first run must still be running for this test to mean anything"
    assert second.returncode == 2
    assert "being written by another snowbench process (pid" in second.stderr, second.stderr
    assert "Traceback" not in second.stderr
    _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    rec = pd.read_csv(out / "records.csv")
    assert len(rec) == 2 * 6 and (rec["status"] == "ok").all()
    # Once it is done, the same --out is an existing run: refused with the resume hint.
    again = sb(["run", "--filters", "none", "--dataset", "toy", "--out", out, "--quiet"])
    assert again.returncode == 2 and f"--resume {out}" in again.stderr


@pytest.mark.slow
def test_kill_9_then_resume_from_the_directory_alone(tmp_path, faulty_env):
    out = tmp_path / "run"
    args = ["--filters", "none,faulty_sleepy,random", "--dataset", "toy", "--dataset-param", "n_scans=4",
            "--seed", "3", "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "snowbench.cli", "run", *args, "--out", str(out)],
                            env=faulty_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 60
    while not list((out / "parts").glob("*.json")) and time.time() < deadline:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert json.loads((out / "manifest.json").read_text())["status"] == "incomplete"
    resumed = sb(["run", "--resume", out, "--quiet"], env=faulty_env)
    assert resumed.returncode == 0, resumed.stderr
    fresh = sb(["run", *args, "--out", tmp_path / "fresh"], env=faulty_env)
    assert fresh.returncode == 0, fresh.stderr
    a = pd.read_csv(out / "records.csv")[COUNTS]
    b = pd.read_csv(tmp_path / "fresh" / "records.csv")[COUNTS]
    pd.testing.assert_frame_equal(a, b)
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"


def _interrupted_run(out, datasets, filters=("none", "all"), **kw):
    with pytest.raises(KeyboardInterrupt):
        run_benchmark([FilterSpec.of(f) for f in filters], datasets, run_dir=out, executor=InterruptAfter(1), **kw)


def test_resume_refusals(tmp_path, capsys):
    assert main(["run", "--resume", str(tmp_path / "missing")]) == 2
    assert "does not exist" in one_line_error(capsys)
    (tmp_path / "plain").mkdir()
    assert main(["run", "--resume", str(tmp_path / "plain")]) == 2
    assert "is not a snowbench run" in one_line_error(capsys)
    out = tmp_path / "run"
    _interrupted_run(out, [DatasetSpec.of("toy", n_scans=3)], max_scans=3)
    assert main(["run", "--resume", str(out), "--max-scans", "2"]) == 2
    assert "differs from the stored run in max_scans (stored 3, given 2)" in one_line_error(capsys)
    assert main(["run", "--resume", str(out), "--filters", "none"]) == 2
    assert "differs from the stored run in filters" in one_line_error(capsys)
    assert main(["run", "--resume", str(out), "--out", str(tmp_path / "x")]) == 2
    one_line_error(capsys)
    # Nothing was lost by the refusals: the run still resumes as stored.
    assert main(["run", "--resume", str(out), "--quiet"]) == 0
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"


def test_interrupt_message_prints_the_resume_command(tmp_path, capsys, monkeypatch):
    import snowbench.cli as cli

    def fake(*a, **k):
        from snowbench.runner import RunInterrupted

        raise RunInterrupted(tmp_path / "r", 1, 3)

    monkeypatch.setattr("snowbench.runner.run_benchmark", fake)
    assert cli.main(["run", "--filters", "none", "--dataset", "toy", "--quiet"]) == 130
    assert f"snowbench run --resume {tmp_path / 'r'}" in capsys.readouterr().err


@needs_wads
def test_resume_after_the_data_changed_is_refused(tmp_path, capsys):
    root = wads_copy(tmp_path)
    out = tmp_path / "run"
    _interrupted_run(out, [DatasetSpec.of("wads", root=str(root))])
    for name in ("velodyne/042224.bin", "labels/042224.label"):  # a rewritten frame, one point more
        p = root / "sequences" / "36" / name
        p.write_bytes(p.read_bytes() + bytes(16 if name.endswith(".bin") else 4))
    assert main(["run", "--resume", str(out)]) == 2
    assert "the data of dataset 'wads' changed" in one_line_error(capsys)


# ---- pre-flight: bad input refused before anything is written --------------------------------
@needs_wads
@pytest.mark.parametrize("damage, needle", [
    ("truncate_bin", "truncated"),
    ("label_mismatch", "labels but its point file has"),
    ("missing_label", "label file not found"),
    ("empty_bin", "empty (0 bytes)"),
])
def test_bad_data_file_refused_before_any_write(tmp_path, capsys, damage, needle):
    root = wads_copy(tmp_path)
    seq = root / "sequences" / "36"
    b, lab = seq / "velodyne" / "042224.bin", seq / "labels" / "042224.label"
    if damage == "truncate_bin":
        b.write_bytes(b.read_bytes()[:-3])
    elif damage == "label_mismatch":
        lab.write_bytes(lab.read_bytes()[:-8])
    elif damage == "missing_label":
        lab.unlink()
    elif damage == "empty_bin":
        b.write_bytes(b"")
    out = tmp_path / "out"
    assert main(["run", "--filters", "none", "--dataset", "wads", "--data-root", str(root), "--out", str(out)]) == 2
    line = one_line_error(capsys)
    assert needle in line and "042224" in line, line
    assert not out.exists(), "nothing may be written for a run refused in pre-flight"


@needs_wads
def test_nan_is_a_per_scan_error_with_exit_3(tmp_path, capsys):
    import numpy as np

    root = wads_copy(tmp_path)
    b = root / "sequences" / "36" / "velodyne" / "042224.bin"
    pts = np.fromfile(b, dtype=np.float32)
    pts[5] = np.nan
    pts.tofile(b)
    out = tmp_path / "out"
    rc = main(["run", "--filters", "none", "--dataset", "wads", "--data-root", str(root), "--out", str(out),
               "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3
    assert "none on 36/042224: DatasetError: point file holds 1 point(s) with NaN" in err, err
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete_with_errors" and m["n_errors"] == 1
    assert main(["run", "--filters", "none", "--dataset", "wads", "--data-root", str(root), "--out",
                 str(tmp_path / "o2"), "--quiet", "--allow-errors"]) == 0


@pytest.mark.torch
@pytest.mark.parametrize("content", ["missing", "empty", "garbage", "truncated", "wrong_arch"])
def test_bad_checkpoint_refused_before_any_work(tmp_path, capsys, content):
    pytest.importorskip("torch")
    import snowbench

    ckpt = tmp_path / "w.pt"
    if content == "empty":
        ckpt.write_bytes(b"")
    elif content == "garbage":
        ckpt.write_bytes(b"not a checkpoint at all" * 10)
    elif content == "truncated":
        good = snowbench.create_filter("lisnownet").weights_path()
        ckpt.write_bytes(Path(good).read_bytes()[:5000])
    elif content == "wrong_arch":
        other = snowbench.create_filter("liornet").weights_path()  # a LIORNet file given to LiSnowNet
        shutil.copy(other, ckpt)
    out = tmp_path / "out"
    rc = main(["run", "--filters", "none,lisnownet", "--set", f"lisnownet.weights={ckpt}", "--dataset", "toy",
               "--out", str(out)])
    assert rc == 2
    line = one_line_error(capsys)
    assert "lisnownet" in line and "cannot be prepared" in line and "w.pt" in line, line
    assert not out.exists()


@pytest.mark.parametrize("argv, needle", [
    (["--set", "dsor.k=1000000000", "--filters", "dsor"], "above the cap of 1000"),
    (["--set", "random.seed=-5", "--filters", "random"], "seed must be an integer >= 0"),
    (["--seed", "-5", "--filters", "random"], "--seed: must be >= 0"),
    (["--max-scans", "0", "--filters", "none"], "--max-scans: must be >= 1"),
    (["--max-scans", "-1", "--filters", "none"], "--max-scans: must be >= 1"),
    (["--jobs", "0", "--filters", "none"], "--jobs: must be >= 1"),
    (["--jobs", "-3", "--filters", "none"], "--jobs: must be >= 1"),
    (["--warmup", "-1", "--filters", "none"], "--warmup: must be >= 0"),
    (["--keep-arrays", "-1", "--filters", "none"], "--keep-arrays: must be >= 0"),
    (["--timeout-s", "-2", "--filters", "none"], "--timeout-s"),
    (["--filters", "none", "--executor", "serial", "--jobs", "2"], "serial executor runs one unit at a time"),
])
def test_numeric_options_are_range_checked(tmp_path, capsys, argv, needle):
    out = tmp_path / "out"
    try:
        rc = main(["run", "--dataset", "toy", "--out", str(out), *argv])
    except SystemExit as exc:  # argparse reports its own usage errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and "Traceback" not in err, err
    assert not out.exists()


def test_duplicate_filter_names_run_once(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", "--filters", "none,none", "--dataset", "toy", "--out", str(out), "--quiet"]) == 0
    assert "named twice" in capsys.readouterr().err
    assert len(pd.read_csv(out / "records.csv")) == 3
    with pytest.raises(RunError, match="given twice"):
        run_benchmark([FilterSpec.of("none"), FilterSpec.of("none")], [DatasetSpec.of("toy")], run_dir=tmp_path / "x")


@needs_wads
def test_leading_zero_frame_ids_stay_strings(tmp_path):
    out = tmp_path / "out"
    assert main(["run", "--filters", "none", "--dataset", "wads", "--data-root", str(WADS), "--dataset-param",
                 "frames=042231", "--out", str(out), "--quiet"]) == 0
    assert pd.read_csv(out / "records.csv")["scan_id"].tolist() == ["wads/36/042231"]


# ---- exit codes, show ------------------------------------------------------------------------
def test_every_scan_failed_exits_3_and_show_says_so(tmp_path, monkeypatch, capsys):
    import snowbench.filters.baselines as B

    def broken(self, scan):
        raise RuntimeError("kaboom")

    monkeypatch.setattr(B.AllFilter, "_predict", broken)
    out = tmp_path / "out"
    rc = main(["run", "--filters", "all", "--dataset", "toy", "--out", str(out), "--executor", "serial", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3 and "3 of 3 scan result(s) failed" in err and "all on " in err and "kaboom" in err
    assert main(["show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "complete_with_errors, 3 failed scan result(s)" in shown and "kaboom" in shown


# ---- isolation: a misbehaving filter costs its own unit only ---------------------------------
@pytest.mark.parametrize("jobs", [1, 2])
@pytest.mark.parametrize("bad, needle", [
    ("faulty_exit", "SystemExit: the filter called sys.exit(3)"),
    ("faulty_hard_exit", "exited with code 3"),
    ("faulty_segfault", "was killed by SIGSEGV"),
])
@pytest.mark.slow
def test_crashing_plugin_fails_only_its_unit(tmp_path, faulty_env, jobs, bad, needle):
    out = tmp_path / "out"
    r = sb(["run", "--filters", f"none,{bad},random", "--dataset", "toy", "--out", out, "--jobs", jobs, "--quiet"],
           env=faulty_env)
    assert r.returncode == 3, r.stderr
    assert needle in r.stderr and bad in r.stderr, r.stderr
    rec = pd.read_csv(out / "records.csv")
    assert (rec[rec["filter"] == bad]["status"] == "error").all()
    healthy = rec[rec["filter"] != bad]
    assert len(healthy) == 2 * 3 and (healthy["status"] == "ok").all()
    if bad == "faulty_exit":  # sys.exit is caught in-process too
        s = sb(["run", "--filters", f"none,{bad}", "--dataset", "toy", "--out", tmp_path / "serial",
                "--executor", "serial", "--quiet"], env=faulty_env)
        assert s.returncode == 3 and needle in s.stderr, s.stderr


@pytest.mark.slow
def test_hanging_plugin_is_killed_by_the_timeout(tmp_path, faulty_env):
    out = tmp_path / "out"
    # The subprocess's own timeout only guards against a hang; the behaviour is the message.
    r = sb(["run", "--filters", "none,faulty_hang,random", "--dataset", "toy", "--out", out, "--timeout-s", "3",
            "--quiet"], env=faulty_env, timeout=120)
    assert r.returncode == 3, r.stderr
    assert "faulty_hang" in r.stderr and "made no progress for 3 s" in r.stderr, r.stderr
    rec = pd.read_csv(out / "records.csv")
    assert (rec[rec["filter"] != "faulty_hang"]["status"] == "ok").sum() == 6
    m = json.loads((out / "manifest.json").read_text())
    assert m["executor"]["timeout_s"] == 3.0 and m["status"] == "complete_with_errors"


def test_plain_run_leaves_third_party_plugins_out(faulty_env):
    code = ("import argparse; from snowbench.cli import _filter_specs; "
            "ns = argparse.Namespace(filters=None, set=None, seed=None); "
            "print(','.join(s.name for s in _filter_specs(ns))); "
            "ns.filters = 'all-installed'; print(','.join(s.name for s in _filter_specs(ns)))")
    out = subprocess.run([sys.executable, "-c", code], env=faulty_env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    default, everything = (set(line.split(",")) for line in out.stdout.split())
    assert not any(n.startswith("faulty_") for n in default)
    assert {"dror", "dsor", "liornet"} <= default
    assert {"faulty_hang", "faulty_segfault"} <= everything


# ---- one-line errors -------------------------------------------------------------------------
def test_unwritable_output_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["run", "--filters", "none", "--dataset", "toy", "--runs-dir", str(blocker / "sub")]) == 2
    assert "Not a directory" in one_line_error(capsys)


def test_full_disk_during_a_run_is_one_line_and_keeps_finished_parts(tmp_path, capsys, monkeypatch):
    import errno

    import snowbench.store as S

    real = S.write_csv_batches

    def flaky(parquet, csv, fmt):  # records.csv is written from records.parquet at finalize
        if Path(csv).name == "records.csv":
            raise OSError(errno.ENOSPC, "No space left on device", str(csv))
        return real(parquet, csv, fmt)

    monkeypatch.setattr(S, "write_csv_batches", flaky)
    out = tmp_path / "out"
    rc = main(["run", "--filters", "none,all", "--dataset", "toy", "--out", str(out), "--executor", "serial", "--quiet"])
    assert rc == 1
    assert "No space left on device" in one_line_error(capsys)
    assert len(list((out / "parts").glob("*.json"))) == 2, "finished units stay for a resume"
    monkeypatch.undo()
    assert main(["run", "--resume", str(out), "--quiet"]) == 0


@pytest.mark.slow
def test_broken_pipe_is_quiet(tmp_path):
    out = tmp_path / "out"
    assert sb(["run", "--filters", "none,all,random", "--dataset", "toy", "--out", out, "--quiet"]).returncode == 0
    shell = f"{sys.executable} -m snowbench.cli show {out} | head -1"
    r = subprocess.run(shell, shell=True, capture_output=True, text=True, timeout=120)
    assert "Traceback" not in r.stderr and "BrokenPipe" not in r.stderr, r.stderr


@pytest.mark.parametrize("argv, codes", [
    (["report", "{run}", "--out", "{blocker}/rep"], (1, 2)),
    (["compare", "{run}", "{run}", "--json", "{blocker}/c.json"], (4,)),  # compare's own status: 1 is drift
])
def test_other_commands_report_unwritable_outputs_in_one_line(tmp_path, capsys, argv, codes):
    out = tmp_path / "run"
    assert main(["run", "--filters", "none,all", "--dataset", "toy", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = main([a.format(run=out, blocker=blocker) for a in argv])
    assert rc in codes
    assert "Not a directory" in one_line_error(capsys)


def test_synth_never_leaves_a_half_written_scan(tmp_path, monkeypatch, capsys):
    import errno

    import snowbench.results as R

    real_replace = os.replace

    def full_disk(src, dst):
        if str(dst).endswith(".bin"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(R.os, "replace", full_disk)
    rc = main(["synth", "--out", str(tmp_path / "s"), "--scans", "1"])
    assert rc == 1
    assert "No space left on device" in one_line_error(capsys)
    assert not list((tmp_path / "s").rglob("*.bin")), "no scan file may exist after a failed write"
    assert not list((tmp_path / "s").rglob("*.tmp"))


# ---- registry: the exact built-ins, optional dependencies --------------------------------------
def test_builtin_names_are_pinned():
    from snowbench.registry import _BUILTIN_DATASETS, _BUILTIN_FILTERS, datasets, filters

    assert set(_BUILTIN_FILTERS) == {"none", "all", "random", "zero_intensity", "dror", "dsor", "lior", "dlior", "ddior", "ror", "sor",
                                     "lisnownet", "liornet"}
    assert set(_BUILTIN_DATASETS) == {"toy", "synthetic", "synthetic-default", "wads", "cadc", "kitti", "pointfiles"}
    assert set(_BUILTIN_FILTERS) <= set(filters.names())
    assert set(_BUILTIN_DATASETS) <= set(datasets.names())
    assert all(filters.is_builtin(n) for n in _BUILTIN_FILTERS)


def test_missing_builtin_module_is_listed_unavailable():
    from snowbench.registry import Registry

    reg = Registry("filter", "snowbench.no-such-group")
    reg.register("gone", "snowbench.filters.no_such_module:Gone")
    (entry,) = reg.list()
    assert not entry.available and "no_such_module" in entry.error


def test_open3d_filters_unavailable_without_open3d(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "open3d", None)  # `import open3d` now raises ImportError
    assert main(["list", "filters"]) == 0
    out = capsys.readouterr().out
    for name in ("ror", "sor"):
        line = next(ln for ln in out.splitlines() if ln.split()[0] == name)
        assert "UNAVAILABLE" in line and "pip install open3d-cpu" in line
    assert main(["run", "--filters", "ror", "--dataset", "toy", "--out", str(tmp_path / "o")]) == 2
    assert "open3d" in one_line_error(capsys)


@pytest.mark.torch
def test_pseudolabels_bad_scan_and_unwritable_figure_are_one_line(tmp_path, capsys):
    pytest.importorskip("torch")
    assert main(["pseudolabels", "toy:99"]) == 2
    assert "scan index 99 out of range" in one_line_error(capsys)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["pseudolabels", "toy:0", "--figure", str(blocker / "f.png")]) == 2
    assert "Not a directory" in one_line_error(capsys)


@pytest.mark.torch
@pytest.mark.parametrize("setting, needle", [
    ("liornet.threads=0", "threads must be a positive integer"),
    ("lisnownet.threads=0", "threads must be a positive integer"),
    ("lisnownet.device=cuda", "cuda"),
])
def test_learned_filter_settings_refused_before_any_work(tmp_path, capsys, setting, needle):
    torch = pytest.importorskip("torch")
    if "cuda" in setting and torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    out = tmp_path / "out"
    assert main(["run", "--filters", setting.split(".")[0], "--set", setting, "--dataset", "toy",
                 "--out", str(out)]) == 2
    assert needle in one_line_error(capsys).lower()
    assert not out.exists()


@pytest.mark.torch
@pytest.mark.parametrize("method, extra", [
    ("liornet", ["--dataset", "toy", "--epochs", "1"]),
    ("lisnownet", ["--dataset", "toy", "--epochs", "1"]),
])
def test_train_unwritable_out_fails_before_training(tmp_path, capsys, monkeypatch, method, extra):
    pytest.importorskip("torch")
    import snowbench.nn.training as training

    epochs_run = []
    monkeypatch.setattr(training, "run_epochs", lambda *a, **k: epochs_run.append(1) or pytest.fail("trained"))
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = main(["train", method, *extra, "--out", str(blocker / "w.pt")])
    assert rc in (1, 2)
    line = one_line_error(capsys)
    assert "cannot write there" in line and "Not a directory" in line, line
    assert not epochs_run  # refused before any training
