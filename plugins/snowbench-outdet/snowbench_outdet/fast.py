"""Eval-mode 3D-OutDet forward on the CPU with numba (the filter's inference path).

The same operations as :meth:`snowbench_outdet.model.OutDetNet.forward` in eval mode, fused
per point: each point reads its 9 neighbours' rows and accumulates the per-rank products
directly, so the (N, 9, C) neighbour tensors the reference path gathers are never built
(they are ~140 MB per WADS frame and memory traffic, not arithmetic, bounds that path).
BatchNorm is applied as a per-channel scale and shift. Float32 throughout; sums run in
another order than torch's (and may use fused multiply-adds), so logits agree to rounding.
Imports numba (compiled on first use, cached on disk); the filter imports this on use.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numba
import numpy as np
from numba import njit, prange

__all__ = ["EvalWeights", "logits", "numba_threads"]


@contextmanager
def numba_threads(n: int) -> Iterator[int]:
    """numba's thread count set to ``n`` (capped at its pool size) for the block, then restored."""
    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield numba.get_num_threads()
    finally:
        numba.set_num_threads(old)

_BLOCK = 512
_FM = {"contract"}  # fused multiply-add allowed; no reassociation


@njit(parallel=True, cache=True, nogil=True, fastmath=_FM)
def _forward(x, ind, dist, w1x, dwv, b1, s1, t1, w2, s2, t2, wds, wfc, bfc, out):
    n, k = ind.shape
    c = b1.shape[0]
    cin = x.shape[1]
    h1 = np.empty((n, c), dtype=np.float32)
    n_blocks = (n + _BLOCK - 1) // _BLOCK
    for blk in prange(n_blocks):
        acc = np.empty(c, dtype=np.float32)
        for i in range(blk * _BLOCK, min(n, (blk + 1) * _BLOCK)):
            for o in range(c):
                acc[o] = b1[o]
            for j in range(k):
                src = ind[i, j]
                dj = dist[i, j]
                for o in range(c):
                    acc[o] += dj * dwv[j, o]
                for q in range(cin):
                    v = x[src, q]
                    for o in range(c):
                        acc[o] += v * w1x[j, q, o]
            for o in range(c):
                v = acc[o] * s1[o] + t1[o]
                h1[i, o] = v if v >= 0 else np.float32(0.2) * v
    n_cls = bfc.shape[0]
    for blk in prange(n_blocks):
        acc = np.empty(c, dtype=np.float32)
        skip = np.empty(c, dtype=np.float32)
        for i in range(blk * _BLOCK, min(n, (blk + 1) * _BLOCK)):
            for o in range(c):
                acc[o] = 0.0
                skip[o] = 0.0
            for j in range(k):
                src = ind[i, j]
                for q in range(c):
                    v = h1[src, q]
                    for o in range(c):
                        acc[o] += v * w2[j, q, o]
            for q in range(cin):
                v = x[i, q]
                for o in range(c):
                    skip[o] += v * wds[q, o]
            for o in range(c):
                v = acc[o] * s2[o] + t2[o] + skip[o]
                acc[o] = v if v >= 0 else np.float32(0.2) * v
            for m in range(n_cls):
                z = bfc[m]
                for o in range(c):
                    z += acc[o] * wfc[o, m]
                out[i, m] = z


class EvalWeights:
    """The network's eval-mode constants as float32 numpy arrays (BatchNorm as scale/shift)."""

    def __init__(self, net):
        blk = net.convs[0]

        def a(t):
            return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32)

        w1 = a(blk.conv1.weight)  # (5, 32, K): 4 input channels + the distance channel
        self.w1x = np.ascontiguousarray(w1[:4].transpose(2, 0, 1))  # (K, 4, 32)
        self.dwv = np.ascontiguousarray(a(blk.conv1.dw)[:, None] * w1[4].T)  # (K, 32): dw_j * W[d, :, j]
        self.b1 = a(blk.conv1.b)
        self.w2 = np.ascontiguousarray(a(blk.conv2.weight).transpose(2, 0, 1))  # (K, 32, 32)
        self.wds = np.ascontiguousarray(a(blk.downsample.weight)[:, :, 0].T)  # (4, 32)
        self.s1, self.t1 = _bn(blk.bn1, a)
        self.s2, self.t2 = _bn(blk.bn2, a)
        self.wfc = np.ascontiguousarray(a(net.fc.weight).T)  # (32, 2)
        self.bfc = a(net.fc.bias)


def _bn(bn, a):
    scale = a(bn.weight) / np.sqrt(a(bn.running_var) + np.float32(bn.eps))
    return scale.astype(np.float32), (a(bn.bias) - a(bn.running_mean) * scale).astype(np.float32)


def logits(w: EvalWeights, x: np.ndarray, dist: np.ndarray, ind: np.ndarray) -> np.ndarray:
    """(N, 2) float32 logits from x (N, 4), dist + 1 (N, K) and ind (N, K) int64."""
    out = np.empty((len(x), w.bfc.shape[0]), dtype=np.float32)
    _forward(x, ind, dist, w.w1x, w.dwv, w.b1, w.s1, w.t1, w.w2, w.s2, w.t2, w.wds, w.wfc, w.bfc, out)
    return out
