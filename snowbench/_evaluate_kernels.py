"""numba kernel of :func:`snowbench.evaluate.binned_counts`: the (range bin, label class,
prediction) table of a scan in one pass over its points.

The numpy formulation (``searchsorted`` of the ranges, three label comparisons, an index
array, ``bincount``) took 9.6 ms per WADS frame on the 2-core AMD EPYC VM, with the test suite
running beside it, for each of a run's scans; this loop took 0.76 ms there. Same bins as ``np.searchsorted(edges, range,
side="right")`` (a range equal to an edge goes to the bin above it; the comparisons are in
float64, as numpy's), NaN, negative and infinite ranges in the last slot; ``tests/test_evaluate.py``
checks the table against the per-bin confusion counts by brute force. Only
:mod:`snowbench.evaluate` imports this module, and only in a process that has imported numba
already, so ``import snowbench`` never imports numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def binned_table(pred, label, has_label, rng, edges, snow, not_snow, ignored, out):
    """out[bin, class, pred] += 1 for every point; ``out`` (len(edges) + 2, 4, 2) int64 zeros.
    Classes: 0 snow, 1 not snow, 2 ignored, 3 any other value (every point when not
    ``has_label``)."""
    n_edges = edges.shape[0]
    no_bin = n_edges + 1
    for i in range(pred.shape[0]):
        r = np.float64(rng[i])
        if r >= 0.0 and r < np.inf:
            b = 0
            for e in range(n_edges):
                if edges[e] <= r:
                    b += 1
        else:
            b = no_bin
        c = 3
        if has_label:
            v = label[i]
            if v == snow:
                c = 0
            elif v == not_snow:
                c = 1
            elif v == ignored:
                c = 2
        out[b, c, 1 if pred[i] else 0] += 1
