"""numba kernels of :mod:`snowbench.evaluate`: :func:`binned_table` for
:func:`~snowbench.evaluate.binned_counts`, the (range bin, label class, prediction) table of a
scan in one pass over its points; :func:`append_below` and :func:`keep_at_most` for the score
sample's candidates (``evaluate._Candidates``).

For the table, the numpy formulation (``searchsorted`` of the ranges, three label comparisons, an index
array, ``bincount``) took 9.6 ms per WADS frame on the 2-core AMD EPYC VM, with the test suite
running beside it, for each of a run's scans; this loop took 0.76 ms there. Same bins as ``np.searchsorted(edges, range,
side="right")`` (a range equal to an edge goes to the bin above it; the comparisons are in
float64, as numpy's), NaN, negative and infinite ranges in the last slot; ``tests/test_evaluate.py``
checks the table against the per-bin confusion counts by brute force, and
``tests/test_columnar.py`` the sample's candidates against the numpy path, row for row. Only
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


@njit(cache=True, nogil=True)
def append_below(label, score, keys, threshold, scan_index, out_score, out_label, out_scan, out_key, start):
    """Append the scored points (``label >= 0``) whose key is below ``threshold`` to the ``out_*``
    columns from row ``start``, in point order; ``keys`` (one per scored point, in point order)
    are float64. Returns the new end row. The score sample's per-scan step
    (:func:`snowbench.evaluate._score_sample`): the same rows as its numpy path's
    ``flatnonzero``, comparison and gathers, in one pass."""
    j = 0
    m = start
    for i in range(label.shape[0]):
        if label[i] >= 0:
            k = keys[j]
            j += 1
            # written at row m whatever the key; m moves on only below the threshold (no branch
            # on a random key: a mispredicted branch per point took most of the time)
            out_score[m] = np.float32(score[i])
            out_label[m] = np.int8(label[i])
            out_scan[m] = scan_index
            out_key[m] = k
            m += k < threshold
    return m


@njit(cache=True, nogil=True)
def keep_at_most(kth, n, score, label, scan, key):
    """Move the rows ``0..n-1`` whose key is at most ``kth`` to the front, in their order; returns
    how many there are (the score sample's cut to its k smallest keys)."""
    m = 0
    for i in range(n):
        k = key[i]
        score[m] = score[i]  # m <= i: copied whatever the key, kept only at most kth (no branch)
        label[m] = label[i]
        scan[m] = scan[i]
        key[m] = k
        m += k <= kth
    return m
