"""The Dask executor: same counts as the serial executor, worker loss, timeouts, identity checks
and resume. Each test starts a LocalCluster of real worker processes (a few seconds each)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

distributed = pytest.importorskip("distributed", reason="the Dask executor needs the extra snowbench[dask]")

from snowbench.executors import DaskExecutor, _worker_mismatch, code_identity  # noqa: E402
from snowbench.registry import filters as filter_registry  # noqa: E402
from snowbench.runner import DatasetSpec, FilterSpec, RunInterrupted, SerialExecutor, run_benchmark  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
WADS = ROOT.parent / "shared" / "data" / "wads-mini"
FAULTY_SRC = Path(__file__).parent / "faulty_plugin_dist"
COUNTS = ["filter_key", "dataset_key", "scan_index", "scan_id", "n_points", "n_pred_snow", "tp", "fp", "fn", "tn",
          "ignored", "status"]

pytestmark = pytest.mark.slow


def records(run_dir: Path) -> pd.DataFrame:
    df = pd.read_csv(run_dir / "records.csv", dtype={"scan_id": str})
    return df.sort_values(["filter_key", "dataset_key", "scan_index"]).reset_index(drop=True)


@pytest.fixture(scope="module")
def faulty_site(tmp_path_factory):
    """The misbehaving test plugins, installed into a temporary folder."""
    build = tmp_path_factory.mktemp("faulty")
    shutil.copytree(FAULTY_SRC, build / "src")
    target = build / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                           "--target", str(target), str(build / "src")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return target


@pytest.fixture
def faulty_plugins(faulty_site, monkeypatch):
    """Plugins visible here (sys.path) and in the cluster's worker processes (PYTHONPATH)."""
    import importlib

    monkeypatch.syspath_prepend(str(faulty_site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(faulty_site), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    mod = importlib.import_module("snowbench_faulty_plugin")
    classes = {"faulty_sleepy": mod.Sleepy, "faulty_hang": mod.Hang, "faulty_segfault": mod.Segfault}
    filter_registry.names()  # entry points found so far, then ours by class (workers find them by entry point)
    for name, cls in classes.items():
        filter_registry.unregister(name)
        filter_registry.register(name, cls)
    yield
    for name in classes:
        filter_registry.unregister(name)


@pytest.mark.skipif(not WADS.is_dir(), reason=f"real WADS scans not found at {WADS}")
def test_local_cluster_reproduces_the_serial_run_exactly(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # a relative data root, as on the command line
    fs = [FilterSpec.of("dror"), FilterSpec.of("dror", radius_multiplier=2.0), FilterSpec.of("dsor")]
    ds = [DatasetSpec.of("wads", root="../shared/data/wads-mini", frames=["042223", "042231"])]
    serial = run_benchmark(fs, ds, run_dir=tmp_path / "serial", executor=SerialExecutor())
    dask = run_benchmark(fs, ds, run_dir=tmp_path / "dask", executor=DaskExecutor(n_workers=2))
    a, b = records(serial), records(dask)
    assert len(a) == 6 and (a["status"] == "ok").all()
    pd.testing.assert_frame_equal(a[COUNTS], b[COUNTS])
    # counts per range bin and the sampled scores of the PR curves are identical too
    def bins(run):
        return pd.read_csv(run / "range_bins.csv").sort_values(["filter_key", "scan_index", "bin"]).reset_index(drop=True)

    pd.testing.assert_frame_equal(bins(serial), bins(dask))
    import numpy as np

    from snowbench.columnar import read_parquet

    samples = list((serial / "scores").rglob("*.parquet"))
    assert samples
    for p in samples:
        x, y = read_parquet(p), read_parquet(dask / p.relative_to(serial))
        for k in x.columns:
            assert np.array_equal(x[k].to_numpy(), y[k].to_numpy()), (p, k)
    # every record says where it ran: two Dask workers of this machine
    assert b["worker"].str.startswith("tcp://").all() and b["machine_id"].nunique() == 1
    man = json.loads((dask / "manifest.json").read_text())
    assert man["executor"]["kind"] == "dask" and man["executor"]["allowed_failures"] == 2
    assert man["status"] == "complete"


def test_worker_killed_mid_run_every_unit_still_completes_once(tmp_path, faulty_plugins, caplog):
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None, silence_logs=40)
    killed: dict = {}
    c = Client(cluster.scheduler_address, set_as_default=False)

    def killer():
        if True:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                busy = {a: ks for a, ks in c.processing().items() if any(str(k).startswith("snowbench-") for k in ks)}
                if busy:
                    time.sleep(0.6)  # well inside the unit (4 scans of 0.4 s and a warm-up)
                    addr, keys = next(iter(busy.items()))
                    killed["addr"], killed["keys"] = addr, [str(k) for k in keys]
                    try:
                        c.run(os._exit, 1, workers=[addr])
                    except Exception:  # noqa: BLE001 - the worker dies before it answers
                        pass
                    return
                time.sleep(0.05)

    try:
        fs = [FilterSpec.of("faulty_sleepy", seconds_per_scan=0.4 + i / 1000) for i in range(4)]
        ds = [DatasetSpec.of("toy", n_scans=4)]
        t = threading.Thread(target=killer)
        t.start()
        out = run_benchmark(fs, ds, run_dir=tmp_path / "run", executor=DaskExecutor(cluster.scheduler_address))
        t.join()
    finally:
        c.close()
        cluster.close()
    assert killed, "no unit was seen running"
    rec = records(out)
    assert len(rec) == 16 and (rec["status"] == "ok").all()
    assert not rec.duplicated(["filter_key", "scan_index"]).any()
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"
    # the unit that was running on the killed worker finished on another worker
    killed_units = [k.split("__")[0].removeprefix("snowbench-") for k in killed["keys"]]
    again = rec[rec["filter_key"].isin(killed_units)]
    assert len(again) and (again["worker"] != killed["addr"]).all()
    # the manifest names the workers that ran units (the replacement, not the dead one), the
    # dead worker as lost, and the rerun of each unit it was running; the log says so too
    ex = json.loads((out / "manifest.json").read_text())["executor"]
    assert set(ex["workers"]) == set(rec["worker"]) and killed["addr"] not in ex["workers"]
    assert killed["addr"] in ex["workers_lost"]
    by_unit = {k.split("__")[0] for k in ex["retries"]}
    assert set(killed_units) <= by_unit and all(n >= 1 for n in ex["retries"].values())
    assert sum(w["units"] for w in ex["workers"].values()) == 4
    assert all(w["host"] == "127.0.0.1" and w["nthreads"] == 1 for w in ex["workers"].values())
    assert any("was rerun" in r.getMessage() for r in caplog.records)


def test_hang_is_timed_out_and_a_crash_is_retried_then_recorded(tmp_path, faulty_plugins):
    # "none" (keeps every point) is the healthy unit: no JIT warm-up that a 3 s limit could catch
    fs = [FilterSpec.of("faulty_hang"), FilterSpec.of("faulty_segfault"), FilterSpec.of("none")]
    ds = [DatasetSpec.of("toy", n_scans=2)]
    ex = DaskExecutor(n_workers=1, timeout_s=3, retries=1)
    out = run_benchmark(fs, ds, run_dir=tmp_path / "run", executor=ex)
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete_with_errors"
    failed = man["failed_units"]
    hang = [v for k, v in failed.items() if k.startswith("faulty_hang")]
    seg = [v for k, v in failed.items() if k.startswith("faulty_segfault")]
    assert len(hang) == 1 and hang[0].startswith("TimeoutError") and "no progress for 3 s" in hang[0]
    assert len(seg) == 1 and seg[0].startswith("WorkerDied") and "died 2 time(s)" in seg[0]
    rec = records(out)
    healthy = rec[rec["filter"] == "none"]
    assert len(healthy) == 2 and (healthy["status"] == "ok").all()  # on the one worker, after a restart


def test_no_progress_deadline_stops_a_run_that_would_wait_forever(tmp_path, faulty_plugins):
    from snowbench.executors import DaskClusterError

    # No per-unit limit, so only the run's no-progress deadline can end this.
    ex = DaskExecutor(n_workers=1, timeout_s=None, stall_timeout_s=3)
    with pytest.raises(RunInterrupted, match="made no progress for 3 s") as exc:
        run_benchmark([FilterSpec.of("faulty_hang")], [DatasetSpec.of("toy", n_scans=1)], run_dir=tmp_path / "run",
                      executor=ex)
    assert isinstance(exc.value.__cause__, DaskClusterError)
    assert ex.client_ is None  # the cluster it started is closed, hung worker included
    man = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert man["status"] == "incomplete"


def test_no_worker_left_stops_the_run_instead_of_waiting(tmp_path, faulty_plugins):
    import dask
    from distributed import Client, LocalCluster

    from snowbench.executors import DaskClusterError

    with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
        cluster = LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None, silence_logs=40,
                               scheduler_kwargs={"dashboard_address": ":0"})  # any free port, never 8787
    c = Client(cluster.scheduler_address, set_as_default=False)
    removed = threading.Event()

    def remove_every_worker():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if any(any(str(k).startswith("snowbench-") for k in ks) for ks in c.processing().values()):
                cluster.scale(0)  # the worker is closed and nothing replaces it
                removed.set()
                return
            time.sleep(0.05)

    t = threading.Thread(target=remove_every_worker)
    try:
        t.start()
        with pytest.raises(RunInterrupted, match="no Dask worker left") as exc:
            run_benchmark([FilterSpec.of("faulty_sleepy", seconds_per_scan=5.0)], [DatasetSpec.of("toy", n_scans=2)],
                          run_dir=tmp_path / "run",
                          executor=DaskExecutor(cluster.scheduler_address, no_worker_grace_s=2))
        t.join()
    finally:
        c.close()
        cluster.close()
    assert removed.is_set() and isinstance(exc.value.__cause__, DaskClusterError)
    assert not json.loads((tmp_path / "run" / "manifest.json").read_text()).get("failed_units")


@pytest.mark.parametrize("timeout_s", [None, 30])
def test_per_scan_progress_reaches_the_coordinator_before_the_unit_ends(tmp_path, faulty_plugins, timeout_s):
    """Workers report each scan as a Dask event; the run's tracker sees scan i/N mid-unit."""
    from snowbench.progress import RunProgress

    seen: list[tuple] = []

    class Recorder(RunProgress):
        def track(self, units):
            tracker = super().track(units)
            real_on_scan, real_done = tracker.on_scan, tracker.unit_done

            def on_scan(uid, idx):
                seen.append(("scan", uid, idx))
                real_on_scan(uid, idx)

            def unit_done(uid):
                seen.append(("done", uid, None))
                real_done(uid)

            tracker.on_scan, tracker.unit_done = on_scan, unit_done
            return tracker

    import io

    stream = io.StringIO()
    fs = [FilterSpec.of("faulty_sleepy", seconds_per_scan=0.4)]
    ds = [DatasetSpec.of("toy", n_scans=4)]
    run_benchmark(fs, ds, run_dir=tmp_path / "run", executor=DaskExecutor(n_workers=1, timeout_s=timeout_s),
                  progress=Recorder(quiet=None, interval_s=0.0, stream=stream))  # lines, not a bar (no TTY)
    done_at = [i for i, e in enumerate(seen) if e[0] == "done"]
    assert len(done_at) == 1
    before = [e[2] for e in seen[:done_at[0]] if e[0] == "scan"]
    assert before[:1] == [0] and sorted(set(before)) == before and len(before) >= 3, seen
    lines = stream.getvalue().splitlines()
    assert any("scan 3/4" in ln or "scan 4/4" in ln for ln in lines), lines


def test_a_worker_with_another_snowbench_version_is_refused(tmp_path, monkeypatch, capsys):
    import snowbench
    from snowbench.cli import main

    monkeypatch.setattr(snowbench, "__version__", "9.9.9")  # the coordinator's; workers import 0.1.0
    code = main(["run", "--filters", "dror", "--dataset", "toy", "--executor", "dask", "--dask-workers", "1",
                 "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("snowbench: error:")]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "the coordinator runs 9.9.9" in lines[0] and "install the same snowbench" in lines[0]
    assert not list((tmp_path / "run").glob("parts/*.json"))  # no unit ran


def test_worker_identity_check_names_code_and_data_differences():
    ds = DatasetSpec.of("toy", n_scans=2)
    ident = code_identity()
    ok = {**ident, "datasets": {"toy": (ds, ds.build().fingerprint())}, "token": "t-ok"}
    assert _worker_mismatch(ok) is None
    other_code = {**ok, "code": "0" * 16, "token": "t-code"}
    assert "other source files" in _worker_mismatch(other_code)
    other_data = {**ok, "datasets": {"toy": (ds, "feedface")}, "token": "t-data"}
    assert "fingerprint" in _worker_mismatch(other_data) and "same files" in _worker_mismatch(other_data)


def test_relative_paths_are_refused_for_a_remote_scheduler(capsys):
    from snowbench.cli import main

    code = main(["run", "--filters", "dror", "--dataset", "wads", "--data-root", str(Path(os.path.relpath(ROOT))),
                 "--executor", "dask", "--dask-scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err
    assert code == 2 and "is a relative path" in err and "absolute path" in err
    ex = DaskExecutor("tcp://10.0.0.1:8786")
    ex.check_specs([FilterSpec.of("dror")], [DatasetSpec.of("wads", root="/abs/wads")])  # absolute: fine
    with pytest.raises(ValueError, match="weights='w.pt' is a relative path"):
        ex.check_specs([FilterSpec.of("lisnownet", weights="w.pt")], [])


def test_dask_run_resumes_to_the_serial_counts(tmp_path):
    fs = [FilterSpec.of("dror", radius_multiplier=r) for r in (2.0, 2.5, 3.0)]
    ds = [DatasetSpec.of("toy", n_scans=3)]

    def stop_after_one(it, total, desc):
        for i, res in enumerate(it):
            yield res
            if i == 0:
                raise KeyboardInterrupt

    with pytest.raises(RunInterrupted) as exc:
        run_benchmark(fs, ds, run_dir=tmp_path / "run", executor=DaskExecutor(n_workers=2), progress=stop_after_one)
    assert exc.value.n_done == 1
    out = run_benchmark(fs, ds, run_dir=tmp_path / "run", resume=True, executor=DaskExecutor(n_workers=2))
    serial = run_benchmark(fs, ds, run_dir=tmp_path / "serial", executor=SerialExecutor())
    pd.testing.assert_frame_equal(records(out)[COUNTS], records(serial)[COUNTS])


def test_import_snowbench_does_not_import_dask():
    code = "import sys, snowbench, snowbench.executors, snowbench.runner; print('distributed' in sys.modules or 'dask' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_tables_flag_timings_from_mixed_machines(tmp_path):
    from snowbench.results import load_run
    from snowbench.store import tables_to_parquet
    from snowbench.tables import format_summary

    out = run_benchmark([FilterSpec.of("dror"), FilterSpec.of("none")], [DatasetSpec.of("toy", n_scans=2)],
                        run_dir=tmp_path / "run", executor=SerialExecutor())
    run = load_run(out)
    assert "timings from" not in format_summary(run.summary())  # one machine: no flag
    rec = run.records
    rec.loc[rec["filter"] == "none", "machine_id"] = "othermachine"  # as if a second machine timed it
    rec.to_csv(out / "records.csv", index=False)
    tables_to_parquet(out)  # the run reads records.parquet: rewrite it from the edited CSV
    s = load_run(out).summary()
    assert sorted(s["n_machines"]) == [1, 1]
    assert "! timings from 2 machines" in format_summary(s) and "othermachine" in format_summary(s)


# ---- infrastructure faults (issue 25): the scheduler killed, a closed port, a replaced worker ----
def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, proc, what: str) -> None:
    import socket

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"{what} exited with {proc.returncode}"
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"{what} did not listen on port {port}")


def _stop_group(proc) -> None:
    import signal

    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(10)


def test_scheduler_killed_mid_run_is_an_interruption_and_resume_completes_it(tmp_path, faulty_plugins):
    """kill -9 of a separately started `dask scheduler` on loopback: the run stops as interrupted
    (RunInterrupted with the reason), keeps the finished units, records no failure; a resume on
    a LocalCluster ends with the counts of an uninterrupted serial run."""
    import signal

    from snowbench.store import RunStore

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    dask_cli = str(Path(sys.executable).with_name("dask"))
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    sched = subprocess.Popen([dask_cli, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--dashboard-address", ":0", "--no-show"], **quiet)
    workers = None
    fs = [FilterSpec.of("faulty_sleepy", seconds_per_scan=0.3 + i / 1000) for i in range(4)]
    ds = [DatasetSpec.of("toy", n_scans=3)]

    def kill_after_first(it, total, desc):
        for i, res in enumerate(it):
            yield res
            if i == 0:
                os.kill(sched.pid, signal.SIGKILL)  # units are still in flight on the other worker

    try:
        _wait_listening(port, sched, "dask scheduler")
        workers = subprocess.Popen([dask_cli, "worker", addr, "--nthreads", "1", "--nworkers", "2", "--no-dashboard"],
                                   **quiet)
        ex = DaskExecutor(addr)
        ex._connect()
        ex.client_.wait_for_workers(2, timeout=60)
        with pytest.raises(RunInterrupted) as exc:
            run_benchmark(fs, ds, run_dir=tmp_path / "run", executor=ex, progress=kill_after_first)
    finally:
        _stop_group(sched)
        if workers is not None:
            _stop_group(workers)
    assert exc.value.lost and "lost the Dask scheduler" in exc.value.lost and addr in exc.value.lost
    assert 1 <= exc.value.n_done < 4
    run = tmp_path / "run"
    man = json.loads((run / "manifest.json").read_text())
    assert man["status"] == "incomplete" and not man.get("failed_units")
    parts = list(RunStore(run).iter_parts())
    assert len(parts) == exc.value.n_done and not any(p.get("error") for p in parts)
    out = run_benchmark(fs, ds, run_dir=run, resume=True, executor=DaskExecutor(n_workers=2))
    serial = run_benchmark(fs, ds, run_dir=tmp_path / "serial", executor=SerialExecutor())
    rec = records(out)
    assert len(rec) == 12 and (rec["status"] == "ok").all()
    pd.testing.assert_frame_equal(rec[COUNTS], records(serial)[COUNTS])
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "complete" and man["failed_units"] == {}


def test_scheduler_lost_exits_75_with_the_resume_command(tmp_path, capsys):
    """The CLI's outcome of a lost cluster: its own exit status, the reason, the resume command."""
    from snowbench.cli import main
    from snowbench.executors import DaskClusterError

    def lose_the_cluster(self, fn, units, on_scan=None):
        raise DaskClusterError("lost the Dask scheduler tcp://127.0.0.1:1 (test)")
        yield  # a generator, like the real one

    run = tmp_path / "run"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SerialExecutor, "map_unordered", lose_the_cluster)
        code = main(["run", "--filters", "none", "--dataset", "toy", "--dataset-param", "n_scans=1",
                     "--executor", "serial", "--out", str(run), "--no-history"])
    err = capsys.readouterr().err
    assert code == 75
    assert "lost the Dask scheduler tcp://127.0.0.1:1" in err and f"snowbench run --resume {run}" in err
    assert json.loads((run / "manifest.json").read_text())["status"] == "incomplete"


def test_an_unreachable_scheduler_is_reported_at_once_with_its_address(tmp_path, capsys):
    from snowbench.cli import main

    addr = f"tcp://127.0.0.1:{_free_port()}"  # nothing listens there
    with pytest.raises(OSError, match=f"cannot reach the Dask scheduler at {addr}: Connection refused"):
        DaskExecutor(addr).start(None)
    code = main(["run", "--filters", "none", "--dataset", "toy", "--executor", "dask", "--dask-scheduler", addr,
                 "--runs-dir", str(tmp_path / "runs"), "--no-history"])
    assert code == 1
    assert f"cannot reach the Dask scheduler at {addr}" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
