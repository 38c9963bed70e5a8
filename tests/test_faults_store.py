"""Issue 25, faults round 3, the run store's part: a lock that survives the unlinking of
``.lock`` (1), workers that die with their coordinator and SIGTERM handled like Ctrl-C (2),
refusals before work leave nothing behind and a sweep that meets no --min-recall has its own
outcome (7), ``--resume --retry-failed`` (8), whole-number counts in records.csv (9)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from snowbench.base import FilterCard, SnowFilter
from snowbench.cli import main
from snowbench.registry import filters as filter_registry
from snowbench.results import RunLock, RunLockedError, RunLockLostError
from snowbench.runner import DatasetSpec, FilterSpec, RunError, SerialExecutor, run_benchmark

ROOT = Path(__file__).resolve().parents[1]
WADS = ROOT.parent / "shared" / "data" / "wads-mini"
COUNTS = ["filter_key", "scan_index", "n_points", "n_pred_snow", "n_label_snow", "tp", "fp", "fn", "tn", "ignored", "status"]
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for the process tree")


class FailOnce(SnowFilter):
    """Keeps every point; the first scan it sees while ``marker`` does not exist fails (and
    creates ``marker``). Each call appends ``marker`` (or ``-``) to ``log``."""

    card = FilterCard(name="fail_once", title="Fails once", family="baseline")

    def __init__(self, marker: str = "", log: str = "", at: str = "scan") -> None:
        self.marker = marker
        self.log = log
        self.at = at

    def reset(self) -> None:  # called when a unit starts: at="reset" fails the unit as a whole
        if self.at == "reset" and self.marker and not os.path.exists(self.marker):
            Path(self.marker).touch()
            raise RuntimeError("the first attempt fails the unit")

    def _predict(self, scan):
        if self.log:
            with open(self.log, "a") as fh:
                fh.write(f"{self.marker or '-'}\n")
        if self.at == "scan" and self.marker and not os.path.exists(self.marker):
            Path(self.marker).touch()
            raise RuntimeError("the first attempt fails")
        return np.zeros(len(scan), dtype=bool)


@pytest.fixture
def fail_once():
    filter_registry.names()
    filter_registry.unregister("fail_once")
    filter_registry.register("fail_once", FailOnce)
    yield
    filter_registry.unregister("fail_once")


def sb(args, env=None, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "snowbench.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=timeout)


def _wait_for(cond, timeout: float = 60.0, step: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return cond()


# ---- 1. the lock --------------------------------------------------------------------------
def test_unlinking_the_lock_file_does_not_release_the_lock(tmp_path):
    run = tmp_path / "run"
    held = RunLock(run).acquire()
    try:
        (run / ".lock").unlink()
        with pytest.raises(RunLockedError, match="being written by another snowbench process"):
            RunLock(run).acquire()
    finally:
        held.release()
    RunLock(run).acquire().release()  # released: free again


@pytest.mark.skipif(os.name == "nt", reason="fcntl")
def test_a_writer_of_an_earlier_version_holding_the_lock_file_is_respected(tmp_path):
    import fcntl

    run = tmp_path / "run"
    run.mkdir()
    with open(run / ".lock", "a+") as old:  # what earlier versions locked, and only that
        fcntl.flock(old.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(RunLockedError, match="being written by another snowbench process"):
            RunLock(run).acquire()
    held = RunLock(run).acquire()
    try:
        with open(run / ".lock", "a+") as old, pytest.raises(OSError):
            fcntl.flock(old.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        held.release()


class _ReplaceDirAfterFirst(SerialExecutor):
    """Moves the run directory away after the first unit and puts an empty one in its place."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir

    def map_unordered(self, fn, units, on_scan=None):
        for i, u in enumerate(units):
            yield fn(u)
            if i == 0:
                self.run_dir.rename(self.run_dir.with_name("moved"))
                self.run_dir.mkdir()


def test_a_writer_whose_directory_was_replaced_never_reports_complete(tmp_path):
    run = tmp_path / "run"
    fs = [FilterSpec.of("none"), FilterSpec.of("all")]
    with pytest.raises(RunLockLostError, match="removed or replaced while this run was writing it"):
        run_benchmark(fs, [DatasetSpec.of("toy")], run_dir=run, executor=_ReplaceDirAfterFirst(run))
    assert not (run / "manifest.json").exists()
    moved = json.loads((tmp_path / "moved" / "manifest.json").read_text())
    assert moved["status"] == "incomplete"


def test_a_manifest_replaced_by_another_process_is_not_overwritten_as_complete(tmp_path):
    run = tmp_path / "run"

    class Clobber(SerialExecutor):
        def map_unordered(self, fn, units, on_scan=None):
            for u in units:
                yield fn(u)
            text = (run / "manifest.json").read_text()
            (run / "other.json").write_text(text)
            os.replace(run / "other.json", run / "manifest.json")  # another writer's manifest

    with pytest.raises(RunLockLostError, match="manifest of .* was replaced"):
        run_benchmark([FilterSpec.of("none")], [DatasetSpec.of("toy")], run_dir=run, executor=Clobber())
    assert json.loads((run / "manifest.json").read_text())["status"] == "incomplete"


@pytest.mark.slow
def test_rm_lock_during_a_run_refuses_the_second_writer_and_the_first_completes(tmp_path, faulty_env):
    out = tmp_path / "run"
    # about 7 s of work: longer than the second process needs to start and be refused
    first = subprocess.Popen([sys.executable, "-m", "snowbench.cli", "run", "--filters", "faulty_sleepy,none",
                              "--set", "faulty_sleepy.seconds_per_scan=1.0",
                              "--dataset", "toy", "--dataset-param", "n_scans=6", "--executor", "serial",
                              "--out", str(out), "--quiet", "--no-history"],
                             env=faulty_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert _wait_for(lambda: (out / "manifest.json").exists() and (out / ".lock").exists()), "the run never started"
    (out / ".lock").unlink()
    second = sb(["run", "--resume", out, "--quiet", "--no-history"], env=faulty_env)
    assert first.poll() is None, "the first run must still be running for this test to mean anything"
    assert second.returncode == 2, second.stderr
    assert "being written by another snowbench process" in second.stderr
    stdout, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert "(complete)" in stdout
    rec = pd.read_csv(out / "records.csv")
    assert len(rec) == 2 * 6 and (rec["status"] == "ok").all()
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"


# ---- 2. workers die with their coordinator --------------------------------------------------
def _children() -> dict[int, int]:
    """pid -> parent pid of every process visible in /proc."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            out[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    return out


def _descendants(pid: int) -> set[int]:
    tree = _children()
    found, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in tree.items() if p in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@linux_only
@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_hung_worker_dies_with_its_coordinator(tmp_path, faulty_env, sig):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "snowbench.cli", "run", "--filters", "faulty_hang", "--dataset", "toy",
                             "--executor", "process", "--jobs", "1", "--timeout-s", "0", "--out", str(out), "--quiet",
                             "--no-history"], env=faulty_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        assert _wait_for(lambda: (out / "manifest.json").exists()), "the run never started"
        assert _wait_for(lambda: len(_descendants(proc.pid)) >= 1), "no worker process started"
        time.sleep(2.0)  # the worker is inside the hanging filter by now
        workers = _descendants(proc.pid)
        os.kill(proc.pid, sig)
        _, err = proc.communicate(timeout=60)
        assert _wait_for(lambda: not any(_alive(p) for p in workers), timeout=10), \
            f"still alive after the coordinator ended: {sorted(p for p in workers if _alive(p))}"
        if sig == signal.SIGTERM:
            assert proc.returncode == 130, err
            assert f"snowbench run --resume {out}" in err
            assert json.loads((out / "manifest.json").read_text())["status"] == "incomplete"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


# ---- 7. a refusal before work leaves nothing behind -------------------------------------------
class _RefusesAtStart(SerialExecutor):
    def map_unordered(self, fn, units, on_scan=None):
        raise RunError("the workers run another snowbench (refused before any unit)")
        yield  # a generator, as the executors are


def test_a_refusal_before_any_unit_leaves_no_run_directory(tmp_path):
    out = tmp_path / "run"
    fs, ds = [FilterSpec.of("none")], [DatasetSpec.of("toy")]
    with pytest.raises(RunError, match="another snowbench"):
        run_benchmark(fs, ds, run_dir=out, executor=_RefusesAtStart())
    assert not out.exists()
    run_benchmark(fs, ds, run_dir=out, executor=SerialExecutor())  # the same command now runs
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"
    empty = tmp_path / "given"
    empty.mkdir()
    with pytest.raises(RunError):
        run_benchmark(fs, ds, run_dir=empty, executor=_RefusesAtStart())
    assert empty.is_dir() and not any(empty.iterdir())  # a folder the user made stays, emptied


@pytest.mark.slow
def test_a_dask_worker_code_mismatch_leaves_nothing_and_the_command_reruns(tmp_path, monkeypatch, capsys):
    pytest.importorskip("distributed")
    import snowbench

    out = tmp_path / "run"
    argv = ["run", "--filters", "none", "--dataset", "toy", "--executor", "dask", "--dask-workers", "1",
            "--out", str(out), "--quiet", "--no-history"]
    with monkeypatch.context() as m:
        m.setattr(snowbench, "__version__", "9.9.9")  # the coordinator's; workers import the real one
        assert main(argv) == 2
    assert "the coordinator runs 9.9.9" in capsys.readouterr().err
    assert not out.exists(), "a refusal before any unit left a run directory behind"
    assert main(argv) == 0, capsys.readouterr().err


# ---- 8. --retry-failed ----------------------------------------------------------------------
def _records(run: Path) -> pd.DataFrame:
    df = pd.read_csv(run / "records.csv", dtype={"scan_id": str})
    return df.sort_values(["filter_key", "scan_index"]).reset_index(drop=True)


def test_retry_failed_reruns_only_the_failed_unit_and_matches_a_run_that_never_failed(tmp_path, fail_once, capsys):
    marker, log = tmp_path / "marker", tmp_path / "calls.log"
    out = tmp_path / "run"
    code = main(["run", "--filters", "fail_once", "--set", f"fail_once.marker={marker}", "--set", f"fail_once.log={log}",
                 "--dataset", "toy", "--dataset-param", "n_scans=4", "--warmup", "0", "--executor", "serial",
                 "--quiet", "--no-history", "--out", str(out)])
    assert code == 3
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete_with_errors" and m["n_errors"] == 1
    assert (out / "parts").is_dir(), "a run with failed scans keeps its parts for --retry-failed"
    capsys.readouterr()
    assert main(["run", "--resume", str(out), "--quiet", "--no-history"]) == 2
    assert "--retry-failed" in capsys.readouterr().err
    assert main(["run", "--retry-failed", "--filters", "none", "--quiet"]) == 2
    assert "--retry-failed needs --resume" in capsys.readouterr().err
    calls_before = log.read_text().count("\n")
    assert calls_before == 4
    assert main(["run", "--resume", str(out), "--retry-failed", "--executor", "serial", "--quiet", "--no-history"]) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete" and m["n_errors"] == 0 and m["failed_units"] == {}
    assert len(m["resumed_at"][-1]["retry_failed"]) == 1
    assert log.read_text().count("\n") == 8  # the failed unit ran its 4 scans again
    assert not (out / "parts").exists()
    fresh = tmp_path / "fresh"  # the marker exists now: this run never fails
    assert main(["run", "--filters", "fail_once", "--set", f"fail_once.marker={marker}", "--set", f"fail_once.log={log}",
                 "--dataset", "toy", "--dataset-param", "n_scans=4", "--warmup", "0", "--executor", "serial",
                 "--quiet", "--no-history", "--out", str(fresh)]) == 0
    pd.testing.assert_frame_equal(_records(out)[COUNTS], _records(fresh)[COUNTS])


def test_retry_failed_keeps_the_units_that_did_not_fail(tmp_path, fail_once):
    marker, log = tmp_path / "marker", tmp_path / "calls.log"
    fs = [FilterSpec.of("fail_once", marker=str(marker), log=str(log)), FilterSpec.of("fail_once", log=str(log))]
    ds = [DatasetSpec.of("toy", n_scans=3)]
    out = tmp_path / "run"
    run_benchmark(fs, ds, run_dir=out, warmup=0)
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete_with_errors"
    failed_keys = set(_records(out).query("status == 'error'")["filter_key"])
    assert len(failed_keys) == 1
    log.write_text("")
    run_benchmark(fs, ds, run_dir=out, warmup=0, resume=True, retry_failed=True)
    lines = log.read_text().splitlines()
    assert lines == [str(marker)] * 3, "only the unit with the failed scan ran again"
    m = json.loads((out / "manifest.json").read_text())
    retried = m["resumed_at"][-1]["retry_failed"]
    assert len(retried) == 1 and retried[0].startswith(next(iter(failed_keys)))
    assert m["status"] == "complete" and len(_records(out)) == 6 and (_records(out)["status"] == "ok").all()


def test_retry_failed_reruns_a_unit_that_failed_as_a_whole(tmp_path, fail_once):
    fs = [FilterSpec.of("fail_once", marker=str(tmp_path / "m"), at="reset"), FilterSpec.of("none")]
    ds = [DatasetSpec.of("toy", n_scans=3)]
    out = tmp_path / "run"
    run_benchmark(fs, ds, run_dir=out, warmup=0)
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete_with_errors" and len(m["failed_units"]) == 1
    failed = list(m["failed_units"])
    run_benchmark(fs, ds, run_dir=out, warmup=0, resume=True, retry_failed=True)
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "complete" and m["failed_units"] == {}
    assert m["resumed_at"][-1]["retry_failed"] == failed
    rec = _records(out)
    assert len(rec) == 6 and (rec["status"] == "ok").all()


def test_a_retried_run_replaces_its_entry_in_the_history(tmp_path, fail_once):
    from snowbench.history.store import open_history

    hist, out = tmp_path / "history.duckdb", tmp_path / "run"
    base = ["--executor", "serial", "--quiet", "--history", str(hist)]
    assert main(["run", "--filters", "fail_once", "--set", f"fail_once.marker={tmp_path / 'm'}", "--dataset", "toy",
                 "--dataset-param", "n_scans=3", "--warmup", "0", "--out", str(out), *base]) == 3
    assert main(["run", "--resume", str(out), "--retry-failed", *base]) == 0
    with open_history(hist) as h:
        runs = h.con.execute("SELECT run_id, status FROM runs").fetchall()
        n_err = h.con.execute("SELECT count(*) FROM records WHERE status = 'error'").fetchone()[0]
        n_rec = h.con.execute("SELECT count(*) FROM records").fetchone()[0]
    rid = json.loads((out / "manifest.json").read_text())["run_id"]
    assert runs == [(rid, "complete")] and n_err == 0 and n_rec == 3


# ---- 9. whole-number counts in records.csv ----------------------------------------------------
def test_counts_are_whole_numbers_in_records_csv_when_a_scan_failed(tmp_path, fail_once):
    out = tmp_path / "run"
    run_benchmark([FilterSpec.of("fail_once", marker=str(tmp_path / "m")), FilterSpec.of("none")],
                  [DatasetSpec.of("toy", n_scans=2)], run_dir=out, warmup=0)
    text = pd.read_csv(out / "records.csv", dtype=str, keep_default_na=False)
    assert (text["status"] == "error").sum() == 1
    for col in ("scan_index", "n_points", "n_pred_snow", "n_label_snow", "tp", "fp", "fn", "tn", "ignored"):
        ok = text.loc[text["status"] == "ok", col]
        assert ok.map(lambda v: re.fullmatch(r"\d+", v) is not None).all(), (col, list(ok))
    err = text[text["status"] == "error"].iloc[0]
    assert err["tp"] == "" and re.fullmatch(r"\d+", err["scan_index"])
    # the numbers themselves: tp + fp + fn + tn + ignored is every point of an ok scan
    ok = pd.read_csv(out / "records.csv").query("status == 'ok'")
    assert (ok[["tp", "fp", "fn", "tn", "ignored"]].sum(axis=1) == ok["n_points"]).all()


# ---- 7. a sweep with no configuration meeting --min-recall -----------------------------------
@pytest.mark.slow
@pytest.mark.skipif(not WADS.is_dir(), reason=f"real WADS scans not found at {WADS}")
def test_sweep_with_no_configuration_meeting_min_recall_has_its_own_exit_status(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(["sweep", "dror", "--dataset", "wads", "--data-root", str(WADS), "--tune-split", "train",
                 "--eval-split", "val", "--grid", "dror.radius_multiplier=2,3", "--min-recall", "1.0",
                 "--max-scans", "1", "--executor", "serial", "--out", str(out), "--quiet", "--no-history"])
    err = capsys.readouterr().err
    front = pd.read_csv(out / "frontier.csv")
    assert (front["n_errors"] == 0).all() and (front["recall"] < 1.0).all()  # the premise, from the stored table
    assert code == 5, err
    assert "no configuration reached recall >= 1 on the tuning split" in err and "no scan failed" in err
