"""The run history (snowbench/history/): recording, import, list, trend, check, concurrency, bad files."""

from __future__ import annotations

import json
import shutil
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

pytest.importorskip("duckdb")

ROOT = Path(__file__).resolve().parent.parent
BASELINE = ROOT / "results" / "baselines" / "synthetic-default"


class HistProbe(SnowFilter):
    """Test plugin: flags the points with x above a threshold (the code path tests swap)."""

    card = FilterCard(name="histprobe", title="History probe", family="baseline", citation="test plugin")

    def __init__(self) -> None:
        pass

    def _predict(self, scan):
        return scan.xyz[:, 0] > 0.0


@pytest.fixture
def probe():
    filter_registry.register("histprobe", HistProbe)
    yield HistProbe
    filter_registry.unregister("histprobe")


def _run(tmp_path, name, *extra, filters="none,histprobe"):
    out = tmp_path / name
    rc = main(["run", "--filters", filters, "--dataset", "toy", "--max-scans", "2", "--executor", "serial",
               "--keep-arrays", "0", "--no-scores", "--quiet", "--runs-dir", str(tmp_path / "runs"), "--out", str(out), *extra])
    assert rc == 0
    return out


def _db(path):
    import duckdb

    return duckdb.connect(str(path), read_only=True)


def _copy_run(src: Path, dst: Path, run_id: str, commit: str | None = None, started_at: str | None = None) -> Path:
    """A copy of a run directory under another run id (and commit / start time)."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".lock"))
    m = json.loads((dst / "manifest.json").read_text())
    m["run_id"] = run_id
    if commit is not None:
        m["git"] = {"commit": commit, "dirty": False, "branch": "x"}
    if started_at is not None:
        m["started_at"] = started_at
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def test_two_identical_runs_check_passes_and_trend_plots(tmp_path, probe, capsys):
    hist = tmp_path / "h.duckdb"
    a = _run(tmp_path, "a", "--history", str(hist))
    b = _run(tmp_path, "b", "--history", str(hist))
    ids = [json.loads((d / "manifest.json").read_text())["run_id"] for d in (a, b)]
    with _db(hist) as con:
        assert sorted(r[0] for r in con.execute("SELECT run_id FROM runs").fetchall()) == sorted(ids)
        n = con.execute("SELECT count(*) FROM records").fetchone()[0]
    assert n == sum(len(pd.read_csv(d / "records.csv")) for d in (a, b))
    capsys.readouterr()
    assert main(["history", "check", "--history", str(hist)]) == 0
    err = capsys.readouterr().err
    assert "2 configuration(s), 0 drift(s)" in err
    png = tmp_path / "trend.png"
    assert main(["history", "trend", "--metric", "f1", "--filter", "histprobe", "--history", str(hist), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    # both runs, in the order they ran (same commit: start time decides)
    assert ids[0] in out and ids[1] in out and out.index(ids[0]) < out.index(ids[1])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_changed_code_path_is_a_drift_naming_filter_dataset_metric(tmp_path, probe, monkeypatch, capsys):
    hist = tmp_path / "h.duckdb"
    a = _run(tmp_path, "a", "--history", str(hist))
    monkeypatch.setattr(HistProbe, "_predict", lambda self, scan: scan.xyz[:, 0] > 1.0)  # the filter's code changes
    b = _run(tmp_path, "b", "--history", str(hist))
    capsys.readouterr()
    assert main(["history", "check", "--history", str(hist)]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    # what changed, computed from the two records.csv independently of the history
    ra, rb = (pd.read_csv(d / "records.csv") for d in (a, b))
    ra, rb = (r[r["filter"] == "histprobe"].set_index("scan_index").sort_index() for r in (ra, rb))
    changed = [c for c in ("n_pred_snow", "tp", "fp", "fn", "tn") if (ra[c] != rb[c]).any()]
    assert changed, "the altered code path should change some count"
    dkey = ra["dataset_key"].iloc[0]
    fkey = ra["filter_key"].iloc[0]
    for c in changed:
        hits = [line for line in out if f": {c} differs" in line]
        assert len(hits) == 1 and fkey in hits[0] and dkey in hits[0]
        assert f"total {ra[c].sum()} -> {rb[c].sum()}" in hits[0]
    assert all("none-" not in line for line in out), "the unchanged filter is not a drift"
    assert main(["history", "check", "--history", str(hist), "--filter", "none"]) == 0


def test_trend_in_commit_order(tmp_path, monkeypatch, capsys):
    """Runs sorted by their commit's time, not by when they ran."""
    repo = tmp_path / "repo"
    repo.mkdir()
    env = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}
    commits = []
    for i, date in enumerate(("2020-01-01T00:00:00", "2021-01-01T00:00:00")):
        subprocess.run(["git", "init", "-q"] if i == 0 else ["true"], cwd=repo, check=True)
        (repo / "f").write_text(str(i))
        subprocess.run(["git", "add", "f"], cwd=repo, check=True)
        subprocess.run(["git", "commit", "-q", "-m", str(i)], cwd=repo, check=True,
                       env={**env, "GIT_COMMITTER_DATE": date, "GIT_AUTHOR_DATE": date, "PATH": "/usr/bin:/bin"})
        commits.append(subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True).stdout.strip())
    monkeypatch.chdir(repo)
    # the run of the newer commit started first
    old = _copy_run(BASELINE, tmp_path / "old", "run-old", commits[0], "2026-01-02T00:00:00+00:00")
    new = _copy_run(BASELINE, tmp_path / "new", "run-new", commits[1], "2026-01-01T00:00:00+00:00")
    hist = tmp_path / "h.duckdb"
    assert main(["history", "import", str(new), str(old), "--history", str(hist)]) == 0
    capsys.readouterr()
    assert main(["history", "trend", "--filter", "dror", "--history", str(hist), "--no-plot"]) == 0
    out = capsys.readouterr().out
    assert out.index("run-old") < out.index("run-new")
    assert main(["history", "list", "--history", str(hist), "--commits", f"{commits[0]}..{commits[1]}"]) == 0
    out = capsys.readouterr().out
    assert "run-new" in out and "run-old" not in out


def test_import_old_run_directories_idempotent(tmp_path, capsys):
    hist = tmp_path / "h.duckdb"
    dirs = [ROOT / "results" / "baselines" / n for n in ("synthetic-default", "wads-mini")]
    assert main(["history", "import", *map(str, dirs), "--history", str(hist)]) == 0
    assert main(["history", "import", str(dirs[0]), "--history", str(hist)]) == 0
    assert "already recorded" in capsys.readouterr().out
    with _db(hist) as con:
        for d in dirs:
            rid = json.loads((d / "manifest.json").read_text())["run_id"]
            rec = pd.read_csv(d / "records.csv")
            got = con.execute("SELECT count(*), sum(tp), sum(fp), sum(n_points) FROM records WHERE run_id = ?", [rid]).fetchone()
            assert got == (len(rec), rec["tp"].sum(), rec["fp"].sum(), rec["n_points"].sum())
            summ = pd.read_csv(d / "summary.csv").set_index("filter_key")
            got = con.execute("SELECT filter_key, value FROM summary WHERE run_id = ? AND name = 'f1_pooled'", [rid]).fetchall()
            assert sorted(fk for fk, _ in got) == sorted(summ.index)
            for fk, v in got:
                want = summ.loc[fk, "f1_pooled"]
                assert (v is None and np.isnan(want)) or v == pytest.approx(want, rel=1e-12, abs=0)


def test_list_selects_by_params_machine_and_filter(tmp_path, capsys):
    hist = tmp_path / "h.duckdb"
    assert main(["history", "import", str(BASELINE), "--history", str(hist)]) == 0
    m = json.loads((BASELINE / "manifest.json").read_text())
    rid, machine = m["run_id"], m["machine"]["machine_id"]
    stored = m["filters"]["dror-b57caddd"]["params"]["radius_multiplier"]
    capsys.readouterr()
    for argv, hit in ([f"--param=dror.radius_multiplier={stored:g}"], True), ([f"--param=radius_multiplier={stored + 1:g}"], False), \
            (["--machine", machine], True), (["--machine", "elsewhere"], False), (["--filter", "nosuchfilter"], False):
        assert main(["history", "list", "--history", str(hist), "--filter", "dror", *argv]) == 0
        assert (rid in capsys.readouterr().out) == hit, argv
    assert main(["history", "list", "--history", str(hist), "--param", "radius_multiplier"]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err
    assert main(["history", "--history", str(hist), "--filter", "dror"]) == 0  # no subcommand: list
    assert rid in capsys.readouterr().out
    # options before the subcommand are kept
    assert main(["history", "--history", str(hist), "--machine", "elsewhere", "list"]) == 0
    assert rid not in capsys.readouterr().out
    assert main(["history", "--history", str(hist), "--filter", "nosuchfilter", "check"]) == 2


@pytest.mark.parametrize("argv, needle", [
    (["trend", "--filter", "dror", "--metric", "nosuch"], "--metric 'nosuch': not a summary column"),
    (["trend", "--filter", "nosuchfilter", "--no-plot"], "no recorded runs of filter 'nosuchfilter'"),
    (["trend", "--no-plot"], "history trend needs --filter NAME"),
    (["check", "--filter", "nosuchfilter"], "no recorded configuration matches"),
    (["list", "--commits", "0000000..1111111"], "--commits 0000000..1111111: not a commit range"),
])
def test_history_errors_are_one_line(tmp_path, capsys, argv, needle):
    hist = tmp_path / "h.duckdb"
    assert main(["history", "import", str(BASELINE), "--history", str(hist)]) == 0
    capsys.readouterr()
    assert main(["history", *argv, "--history", str(hist)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_no_history_and_env_variable(tmp_path, monkeypatch, probe):
    hist = tmp_path / "env.duckdb"
    monkeypatch.setenv("SNOWBENCH_HISTORY", str(hist))
    _run(tmp_path, "a", "--no-history")
    assert not hist.exists() and not (tmp_path / "runs" / "history.duckdb").exists()
    _run(tmp_path, "b")
    assert hist.exists()
    monkeypatch.delenv("SNOWBENCH_HISTORY")
    _run(tmp_path, "c")
    assert (tmp_path / "runs" / "history.duckdb").exists()  # the default: under --runs-dir


@pytest.mark.parametrize("kind", ["garbage", "empty", "truncated", "newer"])
def test_bad_history_file_warns_and_leaves_the_run_alone(tmp_path, probe, capsys, kind):
    import duckdb

    from snowbench.history import record_run

    hist = tmp_path / "h.duckdb"
    if kind == "garbage":
        hist.write_bytes(b"this is not a database\n" * 100)
    elif kind == "empty":
        hist.write_bytes(b"")
    else:
        record_run(BASELINE, hist)
        if kind == "truncated":
            hist.write_bytes(hist.read_bytes()[:20000])
        else:
            with duckdb.connect(str(hist)) as con:
                con.execute("UPDATE snowbench_history SET value = '99' WHERE key = 'schema_version'")
    before = hist.read_bytes()
    capsys.readouterr()
    out = _run(tmp_path, "a", "--history", str(hist))  # exit status 0 (asserted in _run)
    err = capsys.readouterr().err
    warn = [line for line in err.splitlines() if "not recorded in the history" in line]
    assert len(warn) == 1 and str(hist) in warn[0]
    assert ("newer" in warn[0]) == (kind == "newer")
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"
    assert hist.read_bytes() == before
    assert main(["history", "list", "--history", str(hist)]) == 2
    assert str(hist) in capsys.readouterr().err


def test_missing_history_is_one_line_error(tmp_path, capsys):
    assert main(["history", "check", "--history", str(tmp_path / "nope.duckdb")]) == 2
    assert "no history at" in capsys.readouterr().err


_RECORD = "import sys; from snowbench.history import record_run; print(record_run(sys.argv[1], sys.argv[2]))"


def test_concurrent_recording_waits_for_the_writer(tmp_path):
    """Two processes record while a third holds the lock: both wait, say so, then both land."""
    import fcntl

    from snowbench.history import HistoryBusyError, record_run

    hist = tmp_path / "h.duckdb"
    runs = [_copy_run(BASELINE, tmp_path / f"r{i}", f"run-{i}") for i in range(2)]
    record_run(_copy_run(BASELINE, tmp_path / "r-first", "run-first"), hist)
    with open(str(hist) + ".lock", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        procs = [subprocess.Popen([sys.executable, "-c", _RECORD, str(r), str(hist)], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True) for r in runs]
        with pytest.raises(HistoryBusyError, match="stayed locked"):
            record_run(runs[0], hist, timeout_s=0.3)
        time.sleep(1.0)
        assert all(p.poll() is None for p in procs), "writers must wait while the lock is held"
    results = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), results
    assert all("in use by another snowbench process" in err for _, err in results)
    with _db(hist) as con:
        got = sorted(r[0] for r in con.execute("SELECT run_id FROM runs").fetchall())
        n = con.execute("SELECT count(*) FROM records").fetchone()[0]
    assert got == ["run-0", "run-1", "run-first"]
    assert n == 3 * len(pd.read_csv(BASELINE / "records.csv"))


def test_latency_ratio_drift(tmp_path, capsys):
    """A filter twice as slow relative to the reference (same run) is a latency drift."""
    hist = tmp_path / "h.duckdb"
    a = _copy_run(BASELINE, tmp_path / "a", "run-a", started_at="2026-01-01T00:00:00+00:00")
    b = _copy_run(BASELINE, tmp_path / "b", "run-b", started_at="2026-01-02T00:00:00+00:00")
    rec = pd.read_csv(b / "records.csv", dtype=str, keep_default_na=False)
    slow = rec["filter"] == "dror"
    rec.loc[slow, "latency_ms"] = (rec.loc[slow, "latency_ms"].astype(float) * 2).map(repr)
    rec.to_csv(b / "records.csv", index=False)
    assert main(["history", "import", str(a), str(b), "--history", str(hist)]) == 0
    capsys.readouterr()
    assert main(["history", "check", "--history", str(hist), "--reference", "sor", "--dataset", "synthetic-default"]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "dror-" in out[0] and "latency ratio to sor" in out[0] and "+100%" in out[0]
    assert main(["history", "check", "--history", str(hist), "--reference", "sor", "--latency-tol", "1.5"]) == 0


def test_import_snowbench_history_does_not_import_duckdb():
    code = "import sys, snowbench, snowbench.history, snowbench.history.cli; print('duckdb' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"


_KILLED = """
import os, sys
import snowbench.history.store as S
S.History._insert_summary = lambda self, rid, summary: os._exit(9)   # dies inside the transaction
with S.open_history(sys.argv[2], write=True) as h:
    h.add_run(sys.argv[1])
"""


def test_writer_killed_mid_recording_leaves_the_history_as_it_was(tmp_path):
    from snowbench.history import open_history, record_run

    hist = tmp_path / "h.duckdb"
    record_run(BASELINE, hist)
    other = ROOT / "results" / "baselines" / "wads-mini"
    assert subprocess.run([sys.executable, "-c", _KILLED, str(other), str(hist)]).returncode == 9
    n_base = len(pd.read_csv(BASELINE / "records.csv"))
    with open_history(hist) as h:
        assert h.frame("SELECT count(*) AS n FROM runs")["n"].iloc[0] == 1
        assert h.frame("SELECT count(*) AS n FROM records")["n"].iloc[0] == n_base
    assert record_run(other, hist)[1] is True  # and the run can be recorded afterwards


@pytest.mark.data
@pytest.mark.slow
def test_sweep_records_its_held_out_run(tmp_path, wads_root):
    hist = tmp_path / "h.duckdb"
    assert main(["sweep", "dror", "--dataset", "wads", "--data-root", str(wads_root), "--tune-split", "train",
                 "--eval-split", "val", "--grid", "dror.radius_multiplier=2,3", "--max-scans", "1", "--executor", "serial",
                 "--quiet", "--out", str(tmp_path / "sw"), "--history", str(hist)]) == 0
    eval_id = json.loads((tmp_path / "sw" / "eval" / "manifest.json").read_text())["run_id"]
    with _db(hist) as con:
        assert [r[0] for r in con.execute("SELECT run_id FROM runs").fetchall()] == [eval_id]


def test_summary_long_form_equals_a_melt_of_its_numeric_columns(tmp_path):
    from snowbench.history.store import open_history
    from snowbench.results import load_run, summarize

    run = load_run(ROOT / "results" / "baselines" / "wads-mini")
    summary = summarize(run.records, in_sample=run.manifest.get("in_sample", {}))
    n = len(summary)
    summary["a_text"] = "abc"                      # left out
    summary["all_missing"] = np.nan                # kept (all NaN)
    summary["nullable"] = pd.array([1, None] + [3] * (n - 2), dtype="Int64")
    summary["flag"] = [True, False] * (n // 2) + [True] * (n % 2)
    summary["numbers_as_text"] = ["1.5"] * n       # numbers in text: kept as numbers
    keys = ["filter_key", "dataset_key"]
    num = summary.drop(columns=keys).apply(pd.to_numeric, errors="coerce").astype("float64")
    num = num.loc[:, num.notna().any() | summary.drop(columns=keys).isna().all()]
    want = pd.concat([summary[keys], num], axis=1).melt(id_vars=keys, var_name="name", value_name="value")
    with open_history(tmp_path / "h.duckdb", write=True) as h:
        h._insert_summary("r1", summary)
        got = h.frame("SELECT filter_key, dataset_key, name, value FROM summary WHERE run_id = 'r1'")
    assert "a_text" not in set(got["name"]) and {"all_missing", "nullable", "flag", "numbers_as_text"} <= set(got["name"])
    pd.testing.assert_frame_equal(got.reset_index(drop=True), want.reset_index(drop=True), check_dtype=False)
