"""The CLI explains itself: --version, method help, per-dataset --data-root (issue 15)."""

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

import snowbench
from snowbench.cli import CLIError, _dataset_specs, main

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _cli(*argv):
    return subprocess.run([sys.executable, "-m", "snowbench.cli", *argv], capture_output=True, text=True)


def test_version():
    proc = _cli("--version")
    assert proc.returncode == 0
    assert proc.stdout.split()[:2] == ["snowbench", snowbench.__version__]


@pytest.mark.parametrize("command", ["train", "study"])
def test_method_help_lists_methods_on_several_lines(command, capsys):
    from snowbench.registry import studies, trainers

    assert main([command, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: snowbench {command} METHOD")
    assert len(out.strip().splitlines()) >= 5
    names = (trainers if command == "train" else studies).names()
    assert {"liornet"} <= set(names)
    for name in names:
        assert f"\n  {name} " in out
    assert main([command]) == 2  # no method: usage on stderr, usage error
    assert "METHOD" in capsys.readouterr().err


@pytest.mark.slow
def test_pseudolabels_usage_names_scan_once():
    pytest.importorskip("torch")
    proc = _cli("pseudolabels", "--help")
    assert proc.returncode == 0, proc.stderr
    usage = proc.stdout.split("\n\n")[0]
    assert usage.startswith("usage: snowbench pseudolabels ")
    assert usage.count("SCAN") == 1, usage


def _args(dataset, roots, **kw):
    return argparse.Namespace(dataset=dataset, data_root=roots, dataset_param=kw.get("dataset_param"),
                              no_dedup=False, split=kw.get("split"))


def test_plain_data_root_is_the_root_of_the_only_dataset(tmp_path):
    (spec,) = _dataset_specs(_args("wads", [str(tmp_path)]))
    assert dict(spec.params)["root"] == str(tmp_path)


def test_data_root_per_dataset(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    specs = _dataset_specs(_args("wads,cadc", [f"cadc={b}", f"wads={a}"]))
    assert [s.name for s in specs] == ["wads", "cadc"]
    assert [dict(s.params)["root"] for s in specs] == [str(a), str(b)]


@pytest.mark.parametrize("roots, needle", [
    (["{p}"], "several datasets (wads, cadc); give each its root as NAME=PATH"),
    (["kitti={p}"], "dataset 'kitti' is not in this run"),
    (["wads={p}", "wads={p}"], "two roots"),
    (["wads=/definitely/missing"], "dataset path /definitely/missing does not exist"),
])
def test_data_root_errors(roots, needle, tmp_path):
    with pytest.raises(CLIError) as exc:
        _dataset_specs(_args("wads,cadc", [r.format(p=tmp_path) for r in roots]))
    assert needle in str(exc.value)


def test_data_root_per_dataset_end_to_end(tmp_path, capsys):
    wads, cadc = DATA / "wads-mini", DATA / "cadc-mini"
    if not (wads.exists() and cadc.exists()):
        pytest.skip(f"needs the real scans in {DATA} (wads-mini, cadc-mini)")
    rc = main(["run", "--filters", "none", "--dataset", "wads,cadc", "--data-root", f"wads={wads}",
               "--data-root", f"cadc={cadc}", "--max-scans", "1", "--quiet", "--out", str(tmp_path / "run"),
               "--executor", "serial", "--no-scores"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "wads" in out and "cadc" in out


# ---- table titles: the dataset's name and what picks its scans, not the hash key ----------
def test_dataset_title_names_root_and_non_default_params():
    from snowbench.tables import dataset_title, dataset_titles

    meta = {"name": "wads", "params": {"root": "../shared/data/wads-mini", "split": "val", "subset": "test",
                                       "dedup": True, "frames": None, "sequences": None}}
    assert dataset_title(meta, "wads-123abc") == "wads (wads-mini, split val)"  # the root's last folder
    assert dataset_title(meta, "wads-123abc", full_root=True) == "wads (../shared/data/wads-mini, split val)"
    meta2 = {"name": "wads", "params": dict(meta["params"], split=None, dedup=False)}
    assert dataset_title(meta2, "wads-456def") == "wads (wads-mini, no dedup)"
    assert dataset_title({}, "toy-1") == "dataset"  # no manifest entry: never the hash key
    # two keys whose titles would coincide are numbered, not named by their keys
    same = {"name": "toy", "params": {}}
    assert dataset_titles({"toy-a": same, "toy-b": same}) == {"toy-a": "toy #1", "toy-b": "toy #2"}


def test_run_table_titled_by_dataset_csv_keeps_key(tmp_path, capsys):
    import pandas as pd

    out = tmp_path / "run"
    assert main(["run", "--filters", "none", "--dataset", "toy", "--dataset-param", "n_scans=5",
                 "--out", str(out), "--quiet", "--executor", "serial"]) == 0
    text = capsys.readouterr().out
    key = pd.read_csv(out / "records.csv")["dataset_key"].iloc[0]
    assert key.startswith("toy-") and key not in text
    assert "toy (n_scans 5): 5 scans, per-frame" in text
    assert main(["show", str(out)]) == 0
    assert "toy (n_scans 5): 5 scans" in capsys.readouterr().out


@pytest.mark.slow
def test_building_the_synthetic_default_set_says_so(tmp_path, capsys):
    from snowbench.registry import datasets

    datasets.create("synthetic-default", cache_dir=str(tmp_path / "c")).ensure()
    err = capsys.readouterr().err
    assert "synthetic-default: generating" in err and str(tmp_path / "c") in err and "scans written in" in err
    datasets.create("synthetic-default", cache_dir=str(tmp_path / "c")).ensure()
    assert "generating" not in capsys.readouterr().err  # once: later uses read the files quietly


@pytest.mark.slow
def test_report_titles_name_the_dataset_and_keep_the_key(tmp_path, capsys):
    import pandas as pd

    from snowbench.report.build import build_report

    out = tmp_path / "run"
    assert main(["run", "--filters", "none,all", "--dataset", "toy", "--dataset-param", "n_scans=4",
                 "--out", str(out), "--quiet", "--executor", "serial"]) == 0
    key = pd.read_csv(out / "records.csv")["dataset_key"].iloc[0]
    res = build_report([out], tmp_path / "r", n_resamples=20, quiet=True, html=False)
    md = Path(res["markdown"]).read_text()
    assert "## Dataset toy (n_scans 4)" in md and f"Key `{key}`" in md
    assert "*toy (n_scans 4): 4 scans — per-frame (macro) metrics" in md
    assert f"{key}: 4 scans" not in md
