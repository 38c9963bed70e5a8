"""CLI: one-line errors with non-zero exit, run/show/list/check end to end."""

import subprocess
import sys

import pytest

from snowbench.cli import main


def _err_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    return [ln for ln in err if ln.startswith("snowbench: error:")]


@pytest.mark.parametrize("argv, needle", [
    (["run", "--filters", "dorr", "--dataset", "toy"], "unknown filter 'dorr'. Did you mean: "),
    (["run", "--filters", "random", "--dataset", "toy", "--set", "random.snow_probability"], "malformed parameter"),
    (["run", "--filters", "random", "--dataset", "toy", "--set", "snow_probability=0.3"], "malformed parameter"),
    (["run", "--filters", "random", "--dataset", "toy", "--set", "random.snow_probability=7"], "snow_probability must be in [0, 1]"),
    (["run", "--filters", "random", "--dataset", "toy", "--set", "random.nope=1"], "no parameter"),
    (["run", "--filters", "random", "--dataset", "toy", "--set", "dror.radius_multiplier=2"], "not in this run"),
    (["run", "--filters", "none", "--dataset", "toy", "--data-root", "/definitely/missing"],
     "dataset path /definitely/missing does not exist"),
    (["run", "--filters", "none", "--dataset", "toyy"], "unknown dataset 'toyy'"),
    (["show", "/no/such/run"], "no run at"),
])
def test_bad_input_gives_one_line_error(argv, needle, capsys, tmp_path):
    rc = main(argv + (["--runs-dir", str(tmp_path)] if argv[0] == "run" else []))
    assert rc != 0
    lines = _err_line(capsys)
    assert len(lines) == 1 and needle in lines[0], lines


def test_run_show_roundtrip(capsys, tmp_path):
    out = tmp_path / "run1"
    rc = main(["run", "--filters", "none,all,random", "--dataset", "toy", "--out", str(out), "--quiet",
               "--set", "random.snow_probability=0.25"])
    assert rc == 0
    text = capsys.readouterr().out
    for col in ("Method", "Precision ± std", "Recall ± std", "F1", "F3", "F5", "IoU", "ms", "Hz"):
        assert col in text
    assert "per-frame (macro" in text and "pooled (micro" in text
    assert (out / "records.csv").exists() and (out / "manifest.json").exists()
    assert main(["show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "random" in shown and "pooled" in shown


@pytest.mark.slow
def test_default_run_uses_builtin_default_dataset(capsys, tmp_path):
    from snowbench.registry import datasets

    rc = main(["run", "--filters", "none,all", "--runs-dir", str(tmp_path), "--quiet", "--max-scans", "2"])
    assert rc == 0
    expected = "synthetic-default" if "synthetic-default" in datasets else "toy"
    assert f"{expected}: 2 scans" in capsys.readouterr().out


def test_list_and_check(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "filters:" in out and "datasets:" in out and "none" in out
    assert main(["check", "none"]) == 0
    assert "all checks passed" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["list", "--help"], ["show", "--help"], ["check", "--help"]])
def test_help_everywhere(argv):
    proc = subprocess.run([sys.executable, "-m", "snowbench.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 0 and "usage:" in proc.stdout


def test_console_script_exit_code(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "snowbench.cli", "run", "--filters", "nope"], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2 and proc.stderr.strip().startswith("snowbench: error: unknown filter 'nope'")


def test_run_and_sweep_share_one_definition_of_their_common_options():
    """Every option of snowbench.cli.options.SHARED_OPTIONS parses alike in run and sweep."""
    from snowbench.cli import build_parser
    from snowbench.cli.options import SHARED_OPTIONS

    values = {"--dataset": "toy", "--data-root": "/d", "--dataset-param": "n_scans=2", "--max-scans": "3",
              "--warmup": "0", "--seed": "7", "--out": "/o", "--resume": "/r", "--runs-dir": "/x"}
    assert set(values) | {"--allow-errors", "--quiet"} == set(SHARED_OPTIONS)
    argv = [x for flag, v in values.items() for x in (flag, v)] + ["--allow-errors", "--quiet"]
    parser = build_parser()
    run, sweep = parser.parse_args(["run", *argv]), parser.parse_args(["sweep", *argv])
    for flag in SHARED_OPTIONS:
        dest = flag[2:].replace("-", "_")
        assert getattr(run, dest) == getattr(sweep, dest), flag
    assert (run.max_scans, run.seed, run.data_root, run.quiet) == (3, 7, ["/d"], True)
    with pytest.raises(SystemExit):
        parser.parse_args(["sweep", "--max-scans", "0"])
