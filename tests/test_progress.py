"""progress(): silent in CI / off a TTY / with quiet=True, a tqdm bar otherwise."""

import io

import pytest

from snowbench import progress as prog


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_items_pass_through_unchanged_when_silent(monkeypatch):
    monkeypatch.setenv("CI", "1")
    assert list(prog.progress(range(5), desc="x")) == [0, 1, 2, 3, 4]
    assert not prog.progress_enabled()


@pytest.mark.parametrize("ci,expected", [("", True), ("0", True), ("true", False), ("1", False)])
def test_ci_env_decides_when_tty(monkeypatch, ci, expected):
    monkeypatch.setattr(prog.sys, "stdout", _Tty())
    monkeypatch.setattr(prog.sys, "stderr", _Tty())
    monkeypatch.setenv("CI", ci)
    assert prog.progress_enabled() is expected


def test_not_a_tty_is_silent(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setattr(prog.sys, "stdout", io.StringIO())
    monkeypatch.setattr(prog.sys, "stderr", _Tty())
    assert prog.progress_enabled() is False


def test_quiet_overrides_environment(monkeypatch):
    monkeypatch.setattr(prog.sys, "stdout", _Tty())
    monkeypatch.setattr(prog.sys, "stderr", _Tty())
    monkeypatch.delenv("CI", raising=False)
    assert prog.progress_enabled(quiet=True) is False
    monkeypatch.setenv("CI", "1")
    assert prog.progress_enabled(quiet=False) is True


def test_forced_bar_draws_to_stderr(capsys):
    out = list(prog.progress(iter(range(3)), total=3, desc="scans", quiet=False))
    assert out == [0, 1, 2]
    err = capsys.readouterr().err
    assert "scans" in err


# ---- per-scan progress of a run (RunProgress) ----------------------------------------------
def _run(kind, rp, tmp_path, n_scans=3):
    from snowbench.executors import make_executor
    from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

    ex = make_executor(1, kind=kind)
    with ex:
        run_benchmark([FilterSpec.of("none"), FilterSpec.of("random")], [DatasetSpec.of("toy", n_scans=n_scans)],
                      run_dir=tmp_path / kind, executor=ex, progress=rp)
    return ex


@pytest.mark.parametrize("kind", ["serial", "process"])
def test_run_progress_lines_off_a_terminal_name_filter_dataset_scan(kind, tmp_path, monkeypatch):
    monkeypatch.setenv("CI", "1")  # no bar: the line mode
    stream = io.StringIO()
    _run(kind, prog.RunProgress(interval_s=0, stream=stream), tmp_path)
    lines = stream.getvalue().splitlines()
    # every scan start of both units is seen (the process executor relays its workers' messages)
    for f in ("none", "random"):
        for i in (1, 2, 3):
            assert any(f"now {f} on toy, scan {i}/3" in ln for ln in lines), (f, i, lines)
    assert lines[-1].startswith("snowbench run: 6/6 scans (100%)")
    done = [int(ln.split(": ")[1].split("/")[0]) for ln in lines]
    assert done == sorted(done)


def test_run_progress_line_interval_limits_output(tmp_path, monkeypatch):
    monkeypatch.setenv("CI", "1")
    stream = io.StringIO()
    _run("serial", prog.RunProgress(interval_s=3600, stream=stream), tmp_path)
    assert stream.getvalue() == ""  # a run shorter than the interval prints nothing


def test_run_progress_bar_counts_scans(tmp_path, capsys):
    _run("serial", prog.RunProgress(quiet=False), tmp_path)
    err = capsys.readouterr().err
    assert "6/6" in err and "scan" in err


def test_run_progress_quiet_prints_nothing(tmp_path, capsys):
    stream = io.StringIO()
    _run("serial", prog.RunProgress(quiet=True, interval_s=0, stream=stream), tmp_path)
    assert stream.getvalue() == "" and capsys.readouterr().err == ""


def test_eta_from_finished_scans():
    class U:
        def __init__(self, uid, n):
            self.unit_id, self.scan_indices = uid, tuple(range(n))
            self.filter = type("F", (), {"name": "dror"})
            self.dataset = type("D", (), {"name": "wads"})

    t = prog._RunTracker([U("a", 4), U("b", 4)], bar=False, interval_s=1e9, stream=io.StringIO(), desc="x")
    t.t0, t._time = 0.0, lambda: 40.0
    t.on_scan("a", 2)  # scans 0 and 1 of unit a finished in 40 s: 20 s per scan, 6 to go
    assert t.line().startswith("x: 2/8 scans (25%), 40s elapsed, ETA 2m00s; now dror on wads, scan 3/4")


@pytest.mark.slow
def test_cli_run_off_a_terminal_prints_progress_lines(tmp_path):
    """`snowbench run > log`: stderr is no terminal, so progress comes as lines (here every 0 s)."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, SNOWBENCH_PROGRESS_S="0")
    env.pop("CI", None)
    proc = subprocess.run([sys.executable, "-m", "snowbench.cli", "run", "--filters", "none", "--dataset", "toy",
                           "--executor", "serial", "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("snowbench run: ")]
    assert any("now none on toy, scan 1/3" in ln for ln in lines), proc.stderr
    assert lines[-1].startswith("snowbench run: 3/3 scans (100%)")
    quiet = subprocess.run([sys.executable, "-m", "snowbench.cli", "run", "--filters", "none", "--dataset", "toy",
                            "--executor", "serial", "--quiet", "--out", str(tmp_path / "run2")],
                           capture_output=True, text=True, env=env)
    assert quiet.returncode == 0 and "snowbench run: " not in quiet.stderr


def test_eta_weights_remaining_scans_by_their_filters_measured_time():
    """A slow filter first must not make the fast ones' scans look slow, nor the reverse."""
    class U:
        def __init__(self, uid, name, n):
            self.unit_id, self.scan_indices = uid, tuple(range(n))
            self.filter = type("F", (), {"name": name})
            self.dataset = type("D", (), {"name": "wads"})

    t = prog._RunTracker([U("a", "fast", 10), U("b", "slow", 10)], bar=False, interval_s=1e9, stream=io.StringIO(),
                         desc="x")
    now = [0.0]
    t.t0, t._time = 0.0, lambda: now[0]
    for i in range(10):  # unit a: 0.1 s per scan
        t.on_scan("a", i)
        now[0] += 0.1
    t.unit_done("a")
    t.on_scan("b", 0)
    now[0] += 1.0        # unit b: its first scan takes 1 s
    t.on_scan("b", 1)
    assert t.seconds_per_scan() == pytest.approx({"fast": 0.1, "slow": 1.0})
    # 9 slow scans left at 1 s each (elapsed 2 s = the weighted work done): 9 s, not 2 s / 11 * 9
    assert t.eta_s() == pytest.approx(9.0)
    assert "ETA 9s" in t.line()


@pytest.mark.slow
def test_report_prints_progress_lines_off_a_terminal(tmp_path, monkeypatch, capsys):
    """Issue 26: `snowbench report > log` was silent; off a terminal it writes lines like `run`."""
    import reportkit

    from snowbench.report.build import build_report

    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setenv("SNOWBENCH_PROGRESS_S", "0")
    build_report([reportkit.write_run(tmp_path / "run")], tmp_path / "r", n_resamples=20, html=False)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("snowbench report: ")]
    assert any("now figures" in ln and "1/2 (dataset toy)" in ln for ln in lines), lines
    assert lines[-1].startswith("snowbench report: 2/2,")
    stream = io.StringIO()
    with prog.StepProgress(2, "x", quiet=True, interval_s=0, stream=stream) as st:
        st.start("a")
        st.now("b")
    assert stream.getvalue() == "" and capsys.readouterr().err == ""
