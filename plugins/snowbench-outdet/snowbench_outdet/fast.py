"""Eval-mode 3D-OutDet forward on the CPU (the filter's inference path): numba and one torch
matrix product.

The same operations as :meth:`snowbench_outdet.model.OutDetNet.forward` in eval mode:

- conv1 (45 products per output channel) in a numba kernel per point, reading its 9
  neighbours' input rows directly;
- conv2 (288 products per output channel, ~90 % of the arithmetic) as one matrix product
  per chunk of :data:`CHUNK` points: numba gathers the chunk's (chunk, 9 * 32) neighbour rows
  into a reused buffer, ``torch.mm`` multiplies it by the (288, 32) weight (the whole
  (N, 9, 32) tensor of the reference path, ~140 MB per WADS frame, is never built);
- BatchNorm as a per-channel scale and shift, the skip projection, LeakyReLU and the linear
  layer in a numba kernel per point.

The kernels are serial and release the GIL; :func:`logits` runs them on a pool of Python
threads (numba's parallel loops and torch's intra-op threads are two OpenMP pools that, on
a loaded 2-core machine, spin against each other: several times slower).

Float32 throughout; sums run in another order than the reference modules' (numba may use
fused multiply-adds), so logits agree to rounding. :func:`features` computes the inputs in
one numba pass with the float64 normalisation of the official code. Imports numba (compiled
on first use, cached on disk); the filter imports this module on use.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from numba import njit, prange

__all__ = ["EvalWeights", "features", "logits", "torch_threads"]


@contextmanager
def torch_threads(n: int) -> Iterator[int]:
    """torch's intra-op thread count set to ``n`` for the block, then restored."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(old)

_BLOCK = 512
_FM = {"contract"}  # fused multiply-add allowed; no reassociation
#: Points per layer-2 chunk: a (chunk, 9 * 32) float32 gather buffer (~9 MB), reused.
CHUNK = 8192


@njit(parallel=True, cache=True, nogil=True)
def _features(xyz, inten, mean, std, dist, x):
    """x[i] = float32((float64(p) - mean) / std) for p = x, y, z, intensity; dist += 1 in place."""
    n, k = dist.shape
    for i in prange(n):
        for q in range(3):
            x[i, q] = np.float32((np.float64(xyz[i, q]) - mean[q]) / std[q])
        x[i, 3] = np.float32((np.float64(inten[i]) - mean[3]) / std[3])
        for j in range(k):
            dist[i, j] = dist[i, j] + np.float32(1.0)


def features(xyz: np.ndarray, intensity: np.ndarray, dist: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """(N, 4) float32 normalised inputs of xyz (N, 3) and intensity (N,); turns the (N, K)
    float32 neighbour distances ``dist`` into ``dist + 1`` in place."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    inten = np.ascontiguousarray(intensity, dtype=np.float32)
    x = np.empty((len(xyz), 4), dtype=np.float32)
    _features(xyz, inten, np.asarray(mean, np.float64), np.asarray(std, np.float64), dist, x)
    return x


@njit(cache=True, nogil=True, fastmath=_FM)
def _layer1(x, ind, dist, w1x, dwv, b1, s1, t1, i0, i1, h1):
    """h1[i] = LeakyReLU(BN1(conv1)) for i0 <= i < i1: bias, then per rank the distance term and
    the input channels, accumulated in that order per output channel."""
    k = ind.shape[1]
    c = b1.shape[0]
    cin = x.shape[1]
    acc = np.empty(c, dtype=np.float32)
    for i in range(i0, i1):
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


@njit(cache=True, nogil=True)
def _gather(h1, ind, i0, i1, g):
    """g[b, j * C + q] = h1[ind[i0 + b, j], q] for the chunk i0..i1-1 (the 9 neighbours' rows)."""
    k = ind.shape[1]
    c = h1.shape[1]
    for b in range(i1 - i0):
        for j in range(k):
            src = ind[i0 + b, j]
            for q in range(c):
                g[b, j * c + q] = h1[src, q]


@njit(cache=True, nogil=True, fastmath=_FM)
def _head(a, x, i0, s2, t2, wds, wfc, bfc, out):
    """out[i0 + b] = fc(LeakyReLU(BN2(a[b]) + downsample(x))) for the chunk's conv2 sums a."""
    nb, c = a.shape
    cin = x.shape[1]
    n_cls = bfc.shape[0]
    z = np.empty(n_cls, dtype=np.float32)
    for b in range(nb):
        i = i0 + b
        for m in range(n_cls):
            z[m] = bfc[m]
        for o in range(c):
            p = np.float32(0.0)
            for q in range(cin):
                p += x[i, q] * wds[q, o]
            v = a[b, o] * s2[o] + t2[o] + p
            v = v if v >= 0 else np.float32(0.2) * v
            for m in range(n_cls):
                z[m] += v * wfc[o, m]
        for m in range(n_cls):
            out[i, m] = z[m]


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
        self.w2flat = self.w2.reshape(-1, self.w2.shape[2])  # (K * 32, 32): row j * 32 + q
        self.wds = np.ascontiguousarray(a(blk.downsample.weight)[:, :, 0].T)  # (4, 32)
        self.s1, self.t1 = _bn(blk.bn1, a)
        self.s2, self.t2 = _bn(blk.bn2, a)
        self.wfc = np.ascontiguousarray(a(net.fc.weight).T)  # (32, 2)
        self.bfc = a(net.fc.bias)


def _bn(bn, a):
    scale = a(bn.weight) / np.sqrt(a(bn.running_var) + np.float32(bn.eps))
    return scale.astype(np.float32), (a(bn.bias) - a(bn.running_mean) * scale).astype(np.float32)


def logits(w: EvalWeights, x: np.ndarray, dist: np.ndarray, ind: np.ndarray, threads: int = 1) -> np.ndarray:
    """(N, 2) float32 logits from x (N, 4), dist + 1 (N, K) and ind (N, K) int64.

    ``threads`` Python threads share the points (conv1 over ranges of them; then conv2 and the
    head over chunks of :data:`CHUNK`); the numba kernels and ``torch.mm`` release the GIL, and
    torch's own intra-op threads are set to 1 meanwhile, so one pool of ``threads`` threads
    does all the work (no second OpenMP pool spinning against it)."""
    from concurrent.futures import ThreadPoolExecutor

    import torch

    n = len(x)
    c = w.b1.shape[0]
    threads = max(1, min(int(threads), (n + CHUNK - 1) // CHUNK or 1))
    h1 = np.empty((n, c), dtype=np.float32)  # (N, C) conv1 features of every point
    out = np.empty((n, w.bfc.shape[0]), dtype=np.float32)
    w2 = torch.from_numpy(w.w2flat)
    cuts = [n * t // threads for t in range(threads + 1)]

    def conv1(t):
        _layer1(x, ind, dist, w.w1x, w.dwv, w.b1, w.s1, w.t1, cuts[t], cuts[t + 1], h1)

    def conv2(t):
        m = min(n, CHUNK)
        g = np.empty((m, w.w2flat.shape[0]), dtype=np.float32)  # (chunk, K * C) neighbour rows
        a = np.empty((m, c), dtype=np.float32)  # (chunk, C) conv2 sums
        gt, at = torch.from_numpy(g), torch.from_numpy(a)
        for i0 in range(t * CHUNK, n, threads * CHUNK):  # chunks dealt round-robin
            i1 = min(n, i0 + CHUNK)
            _gather(h1, ind, i0, i1, g)
            torch.mm(gt[:i1 - i0], w2, out=at[:i1 - i0])
            _head(a[:i1 - i0], x, i0, w.s2, w.t2, w.wds, w.wfc, w.bfc, out)

    with torch_threads(1):
        if threads == 1:
            conv1(0)
            conv2(0)
        else:
            with ThreadPoolExecutor(threads) as pool:
                list(pool.map(conv1, range(threads)))
                list(pool.map(conv2, range(threads)))
    return out
