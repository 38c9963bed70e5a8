"""Compile the numba kernels of the available classical filters (and the kNN with indices that
the outdet plugin uses, the range-image projection of the learned filters, the per-scan counts
and the workers' numba warm-up) once, on a toy scan. numba caches them on disk (``cache=True``), so the first test run or benchmark after
``make setup`` does not pay for the compilation: measured on a 2-core AMD EPYC, ``make test`` took
254 s with a cold cache and 221 s with a warm one."""

from __future__ import annotations

import time

import numpy as np
from snowbench.datasets.toy import make_toy_scan

import snowbench
from snowbench._numba_warm import warm_numba
from snowbench.evaluate import binned_counts
from snowbench.neighbors import knn_self
from snowbench.projection import project_points, project_subset
from snowbench.sensors import WADS64

SKIP = {"lisnownet", "liornet"}  # torch networks: nothing for numba to compile


def main() -> int:
    t0 = time.monotonic()
    scan = make_toy_scan()
    names = [e.name for e in snowbench.list_filters() if e.available and e.name not in SKIP]
    for name in names:
        snowbench.create_filter(name).predict_snow(scan)
    knn_self(scan.xyz, 9, return_index=True)
    # the range-image projection of the learned filters (float32 and float64 points, one image each)
    for xyz in (scan.xyz, scan.xyz.astype("float64")):
        proj = project_points(xyz, WADS64.elevation_table(), 2048)
        sub = project_subset(proj, xyz, [0])
        proj.image(xyz.astype("float32"))
        sub.image(xyz[[0], 0].astype("float64"))
    warm_numba()  # the process executor's workers load it before they say they are ready
    # the per-scan counts (labels int8 or none; float32 and float64 ranges)
    pred = np.zeros(3, bool)
    for rng in (np.zeros(3, np.float32), np.zeros(3)):
        binned_counts(pred, np.zeros(3, np.int8), rng)
        binned_counts(pred, None, rng)
    print(f"numba kernels ready for {', '.join(names)} ({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
