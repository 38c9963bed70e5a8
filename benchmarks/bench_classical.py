"""Speed of the classical filters on one de-duplicated wads-mini frame, as ratios to Open3D.

Every filter is timed in the same run as Open3D's ``remove_radius_outlier`` (nb_points 3,
radius 0.08 m on a prebuilt ``PointCloud``: the call a user would make), round-robin so that
load from other processes hits all of them alike; the table reports the median ms, Hz, the
ratio to that Open3D call and whether the 50 ms (20 Hz) target is met. A breakdown of the
kd-tree work (build vs query) shows where DROR's and DSOR's time goes.

    nice .venv/bin/python benchmarks/bench_classical.py                 # all filters, frame 042223
    nice .venv/bin/python benchmarks/bench_classical.py --threads 1     # single-threaded
    .venv/bin/python benchmarks/bench_classical.py --filters dror dsor --repeats 30 --json out.json

Threads: pykdtree parallelises queries with OpenMP (``OMP_NUM_THREADS``), Open3D with TBB;
``--threads N`` sets ``OMP_NUM_THREADS`` before anything is imported (Open3D's TBB pool is not
limited by it). LIOR, D-LIOR and DDIOR are timed through the registry when they exist.
"""

from __future__ import annotations

import argparse
import os
import sys


def _parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frame", default="042223", help="wads-mini frame stem (default 042223)")
    p.add_argument("--filters", nargs="*", default=["dror", "dsor", "lior", "dlior", "ddior", "ror", "sor"])
    p.add_argument("--repeats", type=int, default=15, help="timed rounds (default 15)")
    p.add_argument("--warmup", type=int, default=2, help="untimed rounds first (default 2)")
    p.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS for pykdtree (default: all cores)")
    p.add_argument("--raw", action="store_true", help="use the raw frame with duplicates (not the protocol)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    return p.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None and ARGS.threads is not None:
    os.environ["OMP_NUM_THREADS"] = str(ARGS.threads)  # must precede pykdtree's first parallel region

import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _wads import wads_scans  # noqa: E402

TARGET_MS = 50.0  # 20 Hz (the WADS sensor spins at 10 Hz; issue 4 asks for 20 Hz headroom)


def machine_info() -> dict:
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    info = {"cpu": cpu, "logical_cpus": os.cpu_count(), "usable_cpus": usable,
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", f"unset (= {usable})"),
            "python": platform.python_version(), "numpy": np.__version__,
            "loadavg_1min": os.getloadavg()[0]}
    for mod in ("pykdtree", "scipy", "open3d"):
        try:
            from importlib.metadata import version

            info[mod] = version(mod if mod != "open3d" else "open3d-cpu")
        except Exception:
            try:
                info[mod] = __import__(mod).__version__
            except Exception:
                info[mod] = "absent"
    return info


def make_filters(names):
    from snowbench.registry import filters as registry

    out, skipped = {}, {}
    for name in names:
        if name not in registry:
            skipped[name] = "not in the registry yet"
            continue
        try:
            f = registry.create(name)
            f.prepare()
            f.reset()
            out[name] = f
        except Exception as e:  # a filter that cannot be built is reported, not fatal
            skipped[name] = f"{type(e).__name__}: {e}"
    return out, skipped


def time_round_robin(jobs: dict, repeats: int, warmup: int) -> dict:
    """Median/min/quartiles in ms of each job, interleaved round by round."""
    for _ in range(warmup):
        for fn in jobs.values():
            fn()
    times = {k: [] for k in jobs}
    cpu = {k: [] for k in jobs}
    for _ in range(repeats):
        for k, fn in jobs.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)
            cpu[k].append((time.process_time() - c0) * 1e3)
    return {k: {"median_ms": float(np.median(v)), "min_ms": float(np.min(v)),
                "q25_ms": float(np.percentile(v, 25)), "q75_ms": float(np.percentile(v, 75)),
                "cpu_ms": float(np.median(cpu[k]))}
            for k, v in times.items()}


def main(args) -> dict:
    scans = wads_scans(frames=[args.frame], dedup=not args.raw)
    if not scans:
        raise SystemExit(f"frame {args.frame} not found in wads-mini")
    scan = scans[0]
    info = machine_info()
    info["frame"] = f"{scan.source_id} ({len(scan)} points, {'raw' if args.raw else 'de-duplicated'})"

    from snowbench.filters._neighbors import build_tree, knn
    from snowbench.filters.dror import dror_search_radius

    jobs = {}
    try:
        from snowbench.filters.open3d_ref import to_open3d

        pcd = to_open3d(scan.xyz)
        jobs["open3d remove_radius_outlier (baseline)"] = lambda: pcd.remove_radius_outlier(nb_points=3, radius=0.08)
    except ImportError as e:
        print(f"note: {e}; ratios are not available", file=sys.stderr)
    flt, skipped = make_filters(args.filters)
    for name, f in flt.items():
        jobs[name] = (lambda f=f: f.predict_snow(scan))
    # breakdown of the kd-tree work shared by DROR and DSOR
    xyz = scan.xyz
    tree = build_tree(xyz)
    sr = dror_search_radius(xyz, 3.0, 0.2, 0.04)
    bound = float(sr.max()) * 1.00001 + 1e-6
    jobs["  part: pykdtree build (float32)"] = lambda: build_tree(xyz)
    jobs["  part: kNN k=3, bounded (DROR)"] = lambda: knn(tree, 3, bound, sqr_dists=True)
    jobs["  part: kNN k=5 (DSOR)"] = lambda: knn(tree, 5, sqr_dists=True)
    from scipy.spatial import cKDTree  # comparison only: what pykdtree replaced

    jobs["  part: scipy cKDTree build + kNN k=5 (comparison)"] = lambda: cKDTree(xyz).query(xyz, k=5, workers=-1)

    res = time_round_robin(jobs, args.repeats, args.warmup)
    base = res.get("open3d remove_radius_outlier (baseline)", {}).get("median_ms")

    print("## Classical filters, one frame")
    for k, v in info.items():
        print(f"- {k}: {v}")
    print(f"- repeats: {args.repeats} (median of interleaved rounds, after {args.warmup} warm-up rounds)\n")
    print("| filter | median ms | IQR ms | min ms | Hz | × Open3D ROR | CPU ms (all threads) | ≤ 50 ms |")
    print("|---|---:|---:|---:|---:|---:|---:|:---:|")
    for k, v in res.items():
        m = v["median_ms"]
        ratio = f"{m / base:.2f}" if base else "–"
        ok = "" if k.startswith("  part") else ("yes" if m <= TARGET_MS else "no")
        print(f"| {k} | {m:.1f} | {v['q25_ms']:.1f}–{v['q75_ms']:.1f} | {v['min_ms']:.1f} | {1e3 / m:.1f} | {ratio} "
              f"| {v['cpu_ms']:.1f} | {ok} |")
    for k, why in skipped.items():
        print(f"| {k} | skipped: {why} | | | | | | |")
    print(f"\nloadavg (1 min) after the run: {os.getloadavg()[0]:.2f} on {info['usable_cpus']} usable CPUs "
          "(other processes share this machine: compare the ratio column, not absolute ms, across runs)")
    out = {"machine": info, "results": res, "skipped": skipped, "baseline_ms": base, "target_ms": TARGET_MS}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main(ARGS)
