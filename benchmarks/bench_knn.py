"""Exact kNN of every point of one de-duplicated wads-mini frame: pykdtree vs the numba grid.

Issue 4 asks DSOR and DDIOR for <= 50 ms; both spend most of it in one exact kNN query of
every point (k = 5 for DSOR, k = 6 for DDIOR; DROR: k = 3 with an upper bound). This script
compares pykdtree (build + query) with the numba grid of ``filters/_gridknn.py`` that
``knn_self`` uses when numba is installed:

1. exactness: squared float32 distances bit-equal to brute force on random clouds with exact
   duplicates and ties, and on a 3,000-point crop of the real frame; bit-equal to pykdtree on
   the full frame (the script stops if any differs);
2. first-call cost of the numba kernels: cold (empty cache dir) and from the on-disk cache, in
   fresh processes;
3. speed: median of interleaved rounds (after warm-up, so JIT is excluded), beside Open3D's
   ``remove_radius_outlier`` for the ratio, with the load average.

    nice .venv/bin/python benchmarks/bench_knn.py                  # needs numba
    nice .venv/bin/python benchmarks/bench_knn.py --repeats 21 --cells 0.4 0.8 1.2
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # _wads, bench_classical


def brute_sqdist(p: np.ndarray, k: int) -> np.ndarray:
    """(N, k) squared float32 distances by brute force, pykdtree's float32 order of operations."""
    diff = p[:, None, :] - p[None, :, :]  # (N, N, 3) float32
    d = diff[..., 0] * diff[..., 0]
    d = d + diff[..., 1] * diff[..., 1]
    d = d + diff[..., 2] * diff[..., 2]  # (N, N) float32
    d = np.sort(d, axis=1)[:, :k]
    if d.shape[1] < k:
        d = np.pad(d, ((0, 0), (0, k - d.shape[1])), constant_values=np.inf)
    return d


def check_exact(grid_knn, xyz: np.ndarray) -> list[str]:
    from pykdtree.kdtree import KDTree

    rng = np.random.default_rng(4)
    lines = []
    for n in (1, 2, 5, 40, 700):
        p = (rng.random((n, 3)) * 4).astype(np.float32)  # (n, 3) float32
        p[n // 2:n // 2 + n // 4] = p[:n // 4]  # exact duplicates
        p[:n // 5, 2] = np.float32(1.0)  # a plane: many equal coordinates, ties
        for k in (1, 3, 5, 8):
            for cell in (0.05, 0.4, 10.0):
                if not np.array_equal(grid_knn(p, k, cell_m=cell), brute_sqdist(p, k)):
                    raise SystemExit(f"grid kNN differs from brute force: n={n} k={k} cell={cell}")
    lines.append("random clouds with duplicates/ties (n 1..700, k 1..8, 3 cell sizes): equal to brute force")
    c = xyz[np.argsort(np.linalg.norm(xyz - xyz[0], axis=1))[:3000]]  # (3000, 3) real crop
    for k in (3, 5, 6):
        if not np.array_equal(grid_knn(c, k), brute_sqdist(c, k)):
            raise SystemExit(f"grid kNN differs from brute force on the real crop, k={k}")
    lines.append("3,000-point crop of the frame (k 3, 5, 6): equal to brute force")
    for k in (5, 6):
        ref = KDTree(xyz, leafsize=16).query(xyz, k=k, sqr_dists=True)[0]
        if not np.array_equal(grid_knn(xyz, k), ref):
            raise SystemExit(f"grid kNN differs from pykdtree on the full frame, k={k}")
    lines.append(f"full frame ({len(xyz)} points, k 5, 6): equal to pykdtree")
    return lines


def first_call_cost() -> dict:
    """Seconds from import to the first result, in fresh processes: cold cache, then cached."""
    code = ("import sys,time; t=time.perf_counter(); "
            "import numpy as np; import snowbench.filters._gridknn as g; "
            "g.grid_knn_sqdist(np.random.default_rng(0).random((1000, 3)).astype(np.float32), 5); "
            "print(time.perf_counter()-t)")
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for name in ("cold (compile)", "cached"):
            r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            out[name] = float(r.stdout.strip().splitlines()[-1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frame", default="042223")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--cells", type=float, nargs="*", default=[0.4, 0.8],
                    help="level-0 column sides, metres (default 0.8 is the library's)")
    args = ap.parse_args()
    try:
        import snowbench.filters._gridknn as g
    except ImportError as e:
        raise SystemExit(f"needs numba ({e}); pip install numba") from None
    from _wads import wads_scans
    from bench_classical import machine_info, time_round_robin
    from pykdtree.kdtree import KDTree

    scan = wads_scans(frames=[args.frame], dedup=True)[0]
    xyz = np.ascontiguousarray(scan.xyz, dtype=np.float32)  # (N, 3) float32
    print("## Exact kNN of every point: pykdtree vs numba grid (experiment)")
    info = machine_info()
    info["numba"] = __import__("numba").__version__
    info["numba threads"] = __import__("numba").get_num_threads()
    info["frame"] = f"{scan.source_id} ({len(xyz)} points, de-duplicated)"
    for k, v in info.items():
        print(f"- {k}: {v}")
    print("\nExactness:")
    for line in check_exact(g.grid_knn_sqdist, xyz):
        print(f"- {line}")
    print("\nFirst call (fresh process, import + compile or cache load + a 1,000-point query):")
    for k, v in first_call_cost().items():
        print(f"- {k}: {v:.2f} s")

    jobs = {}
    try:
        from snowbench.filters.open3d_ref import to_open3d

        pcd = to_open3d(xyz)
        jobs["open3d remove_radius_outlier (baseline)"] = lambda: pcd.remove_radius_outlier(nb_points=3, radius=0.08)
    except ImportError:
        pass
    from snowbench.filters.dror import dror_search_radius

    # DROR's bound on frame 042223 with WADS alpha 0.2 deg, as bench_classical.py's breakdown
    bound = float(dror_search_radius(xyz, 3.0, 0.2, 0.04).max()) * 1.00001 + 1e-6
    jobs["pykdtree build + query k=3 bounded"] = lambda: KDTree(xyz, leafsize=16).query(
        xyz, k=3, sqr_dists=True, distance_upper_bound=bound)
    jobs["numba grid k=3 bounded"] = lambda: g.grid_knn_sqdist(xyz, 3, bound)
    for k in (5, 6):
        jobs[f"pykdtree build + query k={k}"] = lambda k=k: KDTree(xyz, leafsize=16).query(xyz, k=k, sqr_dists=True)
        for cell in args.cells:
            jobs[f"numba grid k={k} cell {cell} m"] = lambda k=k, c=cell: g.grid_knn_sqdist(xyz, k, cell_m=c)
    res = time_round_robin(jobs, args.repeats, args.warmup)
    base = res.get("open3d remove_radius_outlier (baseline)", {}).get("median_ms")
    print(f"\nSpeed: median of {args.repeats} interleaved rounds after {args.warmup} warm-up rounds")
    print("\n| job | median ms | IQR ms | × Open3D ROR | × pykdtree (same k) |")
    print("|---|---:|---:|---:|---:|")
    for name, v in res.items():
        m = v["median_ms"]
        kk = next((t for t in ("k=3 bounded", "k=5", "k=6") if t in name), None)
        ref = res[f"pykdtree build + query {kk}"]["median_ms"] if kk else None
        print(f"| {name} | {m:.1f} | {v['q25_ms']:.1f}–{v['q75_ms']:.1f} | "
              f"{m / base:.2f} | {m / ref:.2f} |" if base and ref else
              f"| {name} | {m:.1f} | {v['q25_ms']:.1f}–{v['q75_ms']:.1f} | {m / base if base else float('nan'):.2f} | – |")
    print(f"\nloadavg (1 min) after the run: {os.getloadavg()[0]:.2f} (before: {info['loadavg_1min']:.2f})")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"(script wall time {time.perf_counter() - t0:.0f} s)")
