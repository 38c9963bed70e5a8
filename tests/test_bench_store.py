"""benchmarks/bench_store.py end to end in its --quick mode (20 synthetic scans, one filter):
every command of the path runs and the figures it prints are the files it measured. No timings
are asserted; the figures themselves go in docs/scale.md."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "benchmarks" / "bench_store.py"


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_quick_mode_measures_the_run_it_made(tmp_path):
    out = tmp_path / "rows.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--workdir", str(tmp_path / "w"), "--json", str(out),
                           "--label", "here"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    (row,) = json.loads(out.read_text())["rows"]
    run_dir = tmp_path / "w" / "runs" / "here-20"
    records = pd.read_csv(run_dir / "records.csv")
    assert row["scans"] == 20 and len(records) == 20 and set(records["filter"]) == {"dror"}
    assert (records["status"] == "ok").all()
    size = sum(p.stat().st_size for p in run_dir.rglob("*") if p.is_file())
    assert row["run_dir_mib"] == pytest.approx(size / (1 << 20), rel=1e-9)
    assert (tmp_path / "w" / "reports" / "here-20" / "report.html").is_file()
    for key in ("coordinator_peak_mib", "report_peak_mib", "show_peak_mib"):
        assert row[key] > 10  # a Python process with numpy imported; 0 would mean nothing was measured
    table = [line for line in proc.stdout.splitlines() if line.startswith("| here |")]
    assert len(table) == 1 and f"| {row['coordinator_peak_mib']:.0f} |" in table[0]


def test_workdir_inside_the_repository_is_refused():
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--workdir", str(REPO / "tmp-bench")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "inside the repository" in proc.stderr
    assert not (REPO / "tmp-bench").exists()


def test_commands_import_the_snowbench_of_python_not_of_the_callers_folder(tmp_path):
    """`python -c` puts its working folder first on sys.path: started from a checkout, the
    checkout's snowbench would be measured instead of the one ``--python`` has installed."""
    fake = tmp_path / "site"
    (fake / "snowbench").mkdir(parents=True)
    (fake / "snowbench" / "__init__.py").write_text("")
    (fake / "snowbench" / "cli.py").write_text("def main(argv):\n    return 0\n")  # every command "succeeds"
    out = tmp_path / "rows.json"
    env = {**os.environ, "PYTHONPATH": str(fake)}
    proc = subprocess.run([sys.executable, str(SCRIPT), "--scans", "1", "--filters", "dror", "--workdir", str(tmp_path / "w"),
                           "--json", str(out)], cwd=REPO, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    (row,) = json.loads(out.read_text())["rows"]
    assert Path(row["snowbench"]) == fake / "snowbench" / "__init__.py"  # not REPO / "snowbench"
