"""3D-OutDet (plugin ``snowbench-outdet``) end to end against Open3D ROR, in one process.

One de-duplicated wads-mini frame; each round runs both jobs once, in turn (load changes hit
both alike); figures are medians over rounds, and the ratio outdet / ROR is the figure to
compare across machines. outdet end to end = kNN (9 nearest, with indices) + features +
forward + decision + score (``predict_with_score``, what runs time); ROR = the ``ror`` filter
with its defaults. Each round also times outdet's stages one by one (kNN with indices;
features; forward = conv1, gather, conv2 product, head; decision + score), so the output says
where the time goes. Threads: ``OMP_NUM_THREADS`` (set it to 2 for the README figure; the
filter runs with ``threads=2``).

Usage (from the repository root)::

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_outdet.py --rounds 9
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

FRAME = "042231"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=9)
    args = ap.parse_args()
    from _wads import wads_scans

    import snowbench

    scan = wads_scans(frames=[FRAME])[0]
    jobs = {"outdet": snowbench.create_filter("outdet", threads=2), "Open3D ROR": snowbench.create_filter("ror")}
    for f in jobs.values():
        f.prepare()
        f.predict_with_score(scan) if f.has_score else f.predict_snow(scan)  # warm-up (numba compile, caches)
    import numba
    import numpy as np
    from snowbench_outdet import fast
    from snowbench_outdet.filter import MEAN, STD

    from snowbench.neighbors import knn_self

    times = {k: [] for k in jobs}
    stages = {k: [] for k in ("kNN (9, with indices)", "features", "forward", "decision + score")}
    w = jobs["outdet"].eval_weights_
    xyz, inten = scan.xyz, scan.intensity_as("raw255")
    print("load before:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    for _ in range(args.rounds):
        for name, f in jobs.items():
            t = time.perf_counter()
            f.predict_with_score(scan) if f.has_score else f.predict_snow(scan)
            times[name].append(1e3 * (time.perf_counter() - t))
        t0 = time.perf_counter()
        d, ind = knn_self(xyz, 9, return_index=True)
        t1 = time.perf_counter()
        x = fast.features(xyz, inten, d, MEAN, STD)
        t2 = time.perf_counter()
        lg = fast.logits(w, x, d, ind, threads=2)
        t3 = time.perf_counter()
        z = (lg[:, 1] - lg[:, 0]).astype(np.float64)
        _ = lg[:, 1] > lg[:, 0], (1.0 / (1.0 + np.exp(-z))).astype(np.float32)
        t4 = time.perf_counter()
        for k, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            stages[k].append(1e3 * dt)
    print("load after: ", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"frame 36/{FRAME}, {len(scan)} points (de-duplicated), {args.rounds} rounds, numba threads "
          f"{numba.get_num_threads()} ({numba.threading_layer()}), median ms:")
    for k, v in med.items():
        print(f"  {k:<24} {v:8.1f}")
    print("  outdet stages, timed one by one in the same rounds:")
    for k, v in stages.items():
        print(f"    {k:<22} {statistics.median(v):8.1f}")
    print(f"  ratio outdet / ROR: {med['outdet'] / med['Open3D ROR']:.2f}")
    print(f"  ratio kNN alone / ROR: {statistics.median(stages['kNN (9, with indices)']) / med['Open3D ROR']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
