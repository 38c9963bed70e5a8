"""Sweep wall time: serial executor vs a Dask LocalCluster, side by side in one process.

    python benchmarks/bench_sweep.py [--data-root ../shared/data/wads-mini] [--filters dror,dsor]
                                     [--configs 5] [--max-scans 4] [--workers 2]

Each filter gets a sweep of ``--configs`` configurations on wads-mini's ``train`` split (first
``--max-scans`` scans) and the choice is run on ``val``. Both executors run the same sweeps in
turn (serial first, then Dask, then serial again, so drift of a shared machine shows). Per-unit
cost is serial wall time / units; overhead per Dask task is
``(dask wall - cluster start) * workers / units - serial cost per unit``. Prints ``uptime``
before and after: this machine is shared, so the figures are ratios under that load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GRIDS = {  # 5 configurations each (defaults added when not on the grid)
    "dror": {"radius_multiplier": [2.0, 2.5, 3.0, 3.5, 4.0]},
    "dsor": {"k": [3, 4, 5, 6, 8]},
    "ddior": {"k_neighbors": [3, 4, 5, 6, 8]},
    "dlior": {"ris_radius_multiplier": [2.0, 2.5, 3.0, 3.5, 4.0]},
    "lior": {"snow_reflectance": [0.03, 0.04, 0.05, 0.06, 0.08]},
}


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "(uptime unavailable)"


def sweeps(filters, root, max_scans, executor, out):
    from snowbench.runner import DatasetSpec
    from snowbench.sweep import Objective, run_sweep

    n_units = 0
    for name in filters:
        (param, values), = GRIDS[name].items()
        res = run_sweep(name, DatasetSpec.of("wads", root=root), tune_split="train", eval_split="val",
                        configs=[{param: v} for v in values], objective=Objective("f1"), out=out / name,
                        executor=executor, max_scans=max_scans)
        n_units += len(res.spec["configs"]) + len(json.loads((res.eval_run / "manifest.json").read_text())["filters"])
    return n_units


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data" / "wads-mini"))
    ap.add_argument("--filters", default="dror,dsor")
    ap.add_argument("--max-scans", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from snowbench.executors import DaskExecutor, SerialExecutor

    filters = [f for f in args.filters.split(",") if f]
    for f in filters:
        if f not in GRIDS:
            sys.exit(f"no grid for {f!r}; known: {', '.join(GRIDS)}")
    print("load before:", uptime())
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        n_units = sweeps(filters, args.data_root, args.max_scans, SerialExecutor(), tmp / "serial1")
        serial1 = time.perf_counter() - t
        t = time.perf_counter()
        ex = DaskExecutor(n_workers=args.workers)
        ex.__enter__()
        start = time.perf_counter() - t
        try:
            sweeps(filters, args.data_root, args.max_scans, ex, tmp / "dask")
        finally:
            ex.__exit__()
        dask = time.perf_counter() - t
        t = time.perf_counter()
        sweeps(filters, args.data_root, args.max_scans, SerialExecutor(), tmp / "serial2")
        serial2 = time.perf_counter() - t
    serial = (serial1 + serial2) / 2
    per_unit = serial / n_units
    overhead = (dask - start) * args.workers / n_units - per_unit
    print(f"load after:  {uptime()}")
    print(f"{len(filters)} filters x sweeps of {args.max_scans} train scans (+ val), {n_units} work units, "
          f"{os.cpu_count()} cores")
    print(f"serial wall      {serial1:7.1f} s, again {serial2:7.1f} s (mean {serial:.1f} s; {per_unit:.2f} s per unit)")
    print(f"dask x{args.workers} wall    {dask:7.1f} s (cluster start {start:.1f} s); speed-up {serial / dask:.2f}x")
    print(f"overhead per Dask task: {overhead:+.2f} s ((wall - start) x workers / units - serial cost per unit)")
    scan_s = per_unit / args.max_scans
    print(f"per-scan cost incl. setup: {scan_s:.3f} s; projection for F frames x C configurations on N workers: "
          f"F*C*{scan_s:.3f}/N s (+ {max(overhead, 0):.2f} s per unit of {args.max_scans} scans)")


if __name__ == "__main__":
    main()
