"""Cost of isolation: the supervised process executor (the default) against in-process serial.

Two measurements, interleaved round by round so that load from other processes hits both alike:

1. wall time of ``snowbench run --filters dror,dsor --dataset wads --data-root DATA`` with
   ``--executor process`` and with ``--executor serial`` (fresh interpreter each, as a user runs it);
2. wall time of ``run_benchmark`` (none + dror on the toy dataset) from one Python process, which
   isolates the fixed cost of starting a worker process (interpreter, imports, numba kernels).

    nice .venv/bin/python benchmarks/bench_isolation.py                     # 3 rounds
    .venv/bin/python benchmarks/bench_isolation.py --rounds 5 --data ../shared/data/wads-mini

To compare with an older commit, put its source tree first on PYTHONPATH and time the same
``snowbench run`` command (the README's table did this for commit 8de950f).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _cli_wall(data: Path, executor: str, runs_dir: Path) -> float:
    cmd = [sys.executable, "-m", "snowbench.cli", "run", "--filters", "dror,dsor", "--dataset", "wads",
           "--data-root", str(data), "--quiet", "--runs-dir", str(runs_dir), "--executor", executor]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _api_wall(kind: str) -> float:
    from snowbench.executors import ProcessExecutor, SerialExecutor
    from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

    ex = SerialExecutor() if kind == "serial" else ProcessExecutor(1)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        run_benchmark([FilterSpec.of("none"), FilterSpec.of("dror")], [DatasetSpec.of("toy")],
                      run_dir=Path(d) / "r", executor=ex)
        return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared/data/wads-mini")
    args = ap.parse_args()
    if not args.data.is_dir():
        print(f"wads-mini not found at {args.data}; pass --data", file=sys.stderr)
        return 2
    _api_wall("serial")  # warm numba's cache and the imports once
    cli = {"process": [], "serial": []}
    api = {"process": [], "serial": []}
    with tempfile.TemporaryDirectory() as runs:
        for _ in range(args.rounds):
            for kind in ("process", "serial"):
                cli[kind].append(_cli_wall(args.data, kind, Path(runs)))
                api[kind].append(_api_wall(kind))
    load = os.getloadavg()[0]
    print(f"load average {load:.1f}, {args.rounds} interleaved rounds, median [all]")
    for name, table in (("snowbench run dror,dsor on wads-mini", cli), ("run_benchmark none+dror on toy", api)):
        for kind, vals in table.items():
            print(f"  {name:<40} {kind:<8} {statistics.median(vals):6.2f} s  {[round(v, 2) for v in vals]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
