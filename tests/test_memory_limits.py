"""The process executor under a memory limit (issue 25, item 5): a worker that cannot start, or
whose unit runs out of memory, is reported as such at once and names memory; nothing waits for
the per-unit timeout. The limit is a real RLIMIT_AS (``ulimit -v``) set in a subprocess."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from snowbench.executors import ProcessExecutor
from snowbench.runner import run_unit

ROOT = Path(__file__).resolve().parents[1]
SNOWBENCH = str(Path(sys.executable).with_name("snowbench"))


def _limited(kib: int):
    def preexec() -> None:
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (kib * 1024, kib * 1024))
    return preexec


def test_a_worker_that_cannot_start_for_lack_of_memory_is_reported_at_once(tmp_path, monkeypatch):
    # a module that runs out of memory when a worker process imports it (the coordinator does not)
    (tmp_path / "snowbench_oom_probe.py").write_text(
        "import multiprocessing\nif multiprocessing.parent_process() is not None:\n    raise MemoryError\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    unit = SimpleNamespace(unit_id="u1", filter=SimpleNamespace(name="none"), filter_key="none-1", dataset_key="toy-1")
    ex = ProcessExecutor(jobs=1, timeout_s=600)
    try:
        ex.start(run_unit, preload=("snowbench_oom_probe",))
        [res] = list(ex.map_unordered(run_unit, [unit]))
    finally:
        ex.shutdown()
    assert res.unit_id == "u1"
    assert res.error.startswith("WorkerDied: the worker process for filter 'none'")
    assert "could not start: out of memory in the worker process" in res.error


@pytest.mark.slow
@pytest.mark.parametrize("kib", [400_000, 300_000])
def test_a_run_under_ulimit_v_ends_and_names_memory_instead_of_timing_out(tmp_path, kib):
    """``ulimit -v 400000`` once left a process-executor worker spinning in OpenBLAS's start-up
    until the 600 s unit timeout. Now the run ends: complete, or its failure says "out of memory"."""
    out = tmp_path / "run"
    proc = subprocess.run([SNOWBENCH, "run", "--filters", "dror", "--dataset", "toy", "--dataset-param", "n_scans=1",
                           "--executor", "process", "--out", str(out), "--no-history"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, preexec_fn=_limited(kib))
    assert "TimeoutError" not in proc.stderr, proc.stderr[-2000:]
    if proc.returncode != 0:
        assert "out of memory" in proc.stderr, proc.stderr[-2000:]
        assert proc.returncode in (1, 3)
