"""3D-OutDet (plugin ``snowbench-outdet``) end to end against Open3D ROR, in one process.

One de-duplicated wads-mini frame; each round runs both jobs once, in turn (load changes hit
both alike); figures are medians over rounds, and the ratio outdet / ROR is the figure to
compare across machines. outdet end to end = kNN (9 nearest, with indices) + features +
forward + decision + score (``predict_with_score``, what runs time); ROR = the ``ror`` filter
with its defaults. Threads: ``OMP_NUM_THREADS`` (set it to 2 for the README figure).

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
    times = {k: [] for k in jobs}
    print("load before:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    for _ in range(args.rounds):
        for name, f in jobs.items():
            t = time.perf_counter()
            f.predict_with_score(scan) if f.has_score else f.predict_snow(scan)
            times[name].append(1e3 * (time.perf_counter() - t))
    print("load after: ", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"frame 36/{FRAME}, {len(scan)} points (de-duplicated), {args.rounds} rounds, median ms:")
    for k, v in med.items():
        print(f"  {k:<12} {v:8.1f}")
    print(f"  ratio outdet / ROR: {med['outdet'] / med['Open3D ROR']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
