"""The numba grid kNN (``filters/_gridknn.py``) against its own version at another git revision.

For a change to the kernel that must keep the neighbours and not cost speed: loads the file as
it is at ``--rev`` (``git show``) beside the working tree's, checks that both give the same
squared distances (and indices) on de-duplicated wads-mini frames, and times them in the same
process, in alternating order each round. Cases: k = 9 with indices (3D-OutDet), k = 5 (DSOR),
k = 6 (DDIOR), k = 3 with a 0.3 m bound (DROR-like).

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_knn_ab.py --rev main --rounds 15
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
CASES = {"k=9 with indices": (9, {"return_index": True}), "k=5": (5, {}), "k=6": (6, {}),
         "k=3 bound 0.3 m": (3, {"distance_upper_bound": 0.3})}


def load_at(rev: str, tmp: str):
    """The module ``filters/_gridknn.py`` as it is at git revision ``rev``."""
    src = subprocess.run(["git", "show", f"{rev}:filters/_gridknn.py"], cwd=HERE.parent, capture_output=True, text=True)
    if src.returncode != 0:
        raise SystemExit(f"bench_knn_ab: cannot read filters/_gridknn.py at {rev!r}: {src.stderr.strip()}")
    path = Path(tmp) / "gridknn_at_rev.py"
    path.write_text(src.stdout)
    spec = importlib.util.spec_from_file_location("gridknn_at_rev", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)) if isinstance(a, tuple) else np.array_equal(a, b)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default="main", help="git revision to compare with (default main)")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--frames", nargs="*", default=["042223", "042231"])
    args = ap.parse_args()
    import snowbench.filters._gridknn as new
    from _wads import wads_scans

    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    with tempfile.TemporaryDirectory() as tmp:
        old = load_at(args.rev, tmp)
        print(f"CPU {cpu}, numba threads {__import__('numba').get_num_threads()}, load before {os.getloadavg()[0]:.2f}; "
              f"median ms of {args.rounds} rounds, alternating order")
        print(f"\n| frame | case | {args.rev} | working tree | tree / {args.rev} | outputs |\n|---|---|---:|---:|---:|---|")
        for fr in args.frames:
            xyz = np.ascontiguousarray(wads_scans(frames=[fr])[0].xyz, dtype=np.float32)  # (N, 3)
            for name, (k, kw) in CASES.items():
                if not same(old.grid_knn_sqdist(xyz, k, **kw), new.grid_knn_sqdist(xyz, k, **kw)):
                    raise SystemExit(f"bench_knn_ab: {fr} {name}: the outputs differ")
                t = {"old": [], "new": []}
                for r in range(args.rounds):
                    for label, mod in ((("old", old), ("new", new)) if r % 2 == 0 else (("new", new), ("old", old))):
                        t0 = time.perf_counter()
                        mod.grid_knn_sqdist(xyz, k, **kw)
                        t[label].append(1e3 * (time.perf_counter() - t0))
                mo, mn = statistics.median(t["old"]), statistics.median(t["new"])
                print(f"| {fr} | {name} | {mo:.1f} | {mn:.1f} | {mn / mo:.2f} | equal |", flush=True)
    print(f"\nload after {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
