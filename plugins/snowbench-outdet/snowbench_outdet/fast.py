"""Eval-mode 3D-OutDet forward on the CPU (the filter's inference path): numba gathers and
torch matrix products, chunk by chunk.

The same operations as :meth:`snowbench_outdet.model.OutDetNet.forward` in eval mode, over
chunks of :data:`CHUNK` points (the whole (N, 9, 32) tensor of the reference path, ~140 MB
per WADS frame, is never built):

- conv1: numba gathers each point's 9 (distance + 1, x, y, z, intensity) rows into a reused
  (chunk, 45) buffer; ``torch.addmm`` multiplies it by the (45, 32) weight (the per-rank
  ``dw`` folded into the distance rows) and adds the bias; one numba pass applies BatchNorm
  as a per-channel scale and shift and LeakyReLU(0.2) (the same float32 operations as torch's
  three in-place ones, bit for bit);
- conv2 (288 products per output channel, ~90 % of the arithmetic): numba gathers the 9
  neighbours' conv1 rows and the point's 4 inputs into a reused (chunk, 292) buffer;
  ``torch.addmm`` multiplies it by one (292, 32) matrix, conv2's weight times BatchNorm's
  scale over the skip projection's weight, and adds BatchNorm's shift; LeakyReLU; the linear
  layer as a (2, 32) @ (32, chunk) product (:func:`logits`), or, for the filter's decision,
  as one output channel, logit 1 minus logit 0, a (1, 32) @ (32, chunk) product
  (:func:`margins`).

The numba kernels are serial and, like torch's operations, release the GIL; :func:`logits`
and :func:`margins` run the chunks on a pool of Python threads with torch's intra-op threads
set to 1 (numba's parallel loops and torch's threads are two OpenMP pools that, on a loaded
2-core machine, spin against each other: several times slower). The pool and each thread's
buffers are kept between calls. The rows may come in any order (the filter passes them in
the kNN's grid order, :func:`snowbench.neighbors.knn_self` with ``grid_order``): each point's
result depends only on its own row and its neighbours' rows.

Float32 throughout; sums run in another order than the reference modules', so logits agree
to rounding. :func:`features` computes the inputs in one numba pass with the float64
normalisation of the official code. Imports numba (kernels compiled on first use, cached on
disk); the filter imports this module on use.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from numba import njit

__all__ = ["EvalWeights", "features", "logits", "margins", "torch_threads"]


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

#: Points per chunk: a (chunk, 9 * 32) float32 gather buffer (~4.7 MB) per thread, reused
#: (2048-4096 were fastest of 512-32768 on frame 042231; speed only).
CHUNK = 4096


@njit(cache=True, nogil=True)
def _features(xyz, inten, mean, std, dist, x):
    """x[i] = float32((float64(p) - mean) / std) for p = x, y, z, intensity; dist += 1 in place.
    Serial: ~1 ms per WADS frame, less than starting numba's threads costs on a loaded machine."""
    n, k = dist.shape
    for i in range(n):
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


@njit(cache=True, nogil=True)
def _gather1(x, dist, ind, i0, i1, g):
    """g[b, j * 5 + 0] = dist[i, j] and g[b, j * 5 + 1 + q] = x[ind[i, j], q] for i = i0 + b."""
    k = ind.shape[1]
    cin = x.shape[1]
    f = cin + 1
    for b in range(i1 - i0):
        i = i0 + b
        for j in range(k):
            src = ind[i, j]
            g[b, j * f] = dist[i, j]
            for q in range(cin):
                g[b, j * f + 1 + q] = x[src, q]


@njit(cache=True, nogil=True)
def _gather(h1, x, ind, i0, i1, g):
    """g[b, j * C + q] = h1[ind[i0 + b, j], q] for the chunk i0..i1-1 (the 9 neighbours' rows),
    then g[b, K * C + q] = x[i0 + b, q] (the point's own inputs, for the skip projection)."""
    k = ind.shape[1]
    c = h1.shape[1]
    for b in range(i1 - i0):
        for j in range(k):
            src = ind[i0 + b, j]
            for q in range(c):
                g[b, j * c + q] = h1[src, q]
        for q in range(x.shape[1]):
            g[b, k * c + q] = x[i0 + b, q]


@njit(cache=True, nogil=True)
def _bn_lrelu(h, s, t):
    """h = LeakyReLU_0.2(h * s + t) in place, per channel (BatchNorm as scale and shift): the
    separate float32 multiply, add and select of torch's ``mul_``, ``add_``, ``leaky_relu_``."""
    slope = np.float32(0.2)
    for b in range(h.shape[0]):
        for c in range(h.shape[1]):
            v = h[b, c] * s[c] + t[c]
            h[b, c] = v if v > 0 else v * slope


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
        # conv1 as one (K * 5, 32) matrix: row j * 5 the distance channel, j * 5 + 1 + q input q
        self.w1flat = np.ascontiguousarray(np.concatenate([self.dwv[:, None, :], self.w1x], axis=1).reshape(-1, w1.shape[1]))
        self.w2 = np.ascontiguousarray(a(blk.conv2.weight).transpose(2, 0, 1))  # (K, 32, 32)
        self.w2flat = self.w2.reshape(-1, self.w2.shape[2])  # (K * 32, 32): row j * 32 + q
        self.wds = np.ascontiguousarray(a(blk.downsample.weight)[:, :, 0].T)  # (4, 32)
        self.s1, self.t1 = _bn(blk.bn1, a)
        self.s2, self.t2 = _bn(blk.bn2, a)
        # conv2 with BN2's scale folded in, then the skip projection's rows: ((K * 32) + 4, 32)
        self.w2skip = np.ascontiguousarray(np.concatenate([self.w2flat * self.s2[None, :], self.wds]))
        self.wfc = np.ascontiguousarray(a(net.fc.weight).T)  # (32, 2)
        self.bfc = a(net.fc.bias)
        # the decision head: the class-1 logit minus the class-0 logit as one output channel
        # (argmax of 2 classes = the sign of that difference; float32 weights, rounded once)
        self.wmargin = np.ascontiguousarray((self.wfc[:, 1] - self.wfc[:, 0])[None, :])  # (1, 32)
        self.bmargin = self.bfc[1:] - self.bfc[:1]  # (1,)


def _bn(bn, a):
    scale = a(bn.weight) / np.sqrt(a(bn.running_var) + np.float32(bn.eps))
    return scale.astype(np.float32), (a(bn.bias) - a(bn.running_mean) * scale).astype(np.float32)


def logits(w: EvalWeights, x: np.ndarray, dist: np.ndarray, ind: np.ndarray, threads: int = 1) -> np.ndarray:
    """(N, 2) float32 logits from x (N, 4), dist + 1 (N, K) and ind (N, K) int64.

    ``threads`` Python threads take chunks of :data:`CHUNK` points in turn (conv1 for every
    chunk, then conv2 and the head); the numba kernels and torch release the GIL, and torch's
    own intra-op threads are set to 1 meanwhile, so one pool of ``threads`` threads does all
    the work (no second OpenMP pool spinning against it)."""
    return _forward(w, x, dist, ind, threads, w.wfc.T, w.bfc).T


def margins(w: EvalWeights, x: np.ndarray, dist: np.ndarray, ind: np.ndarray, threads: int = 1) -> np.ndarray:
    """(N,) float32 class-1 logit minus class-0 logit, the filter's decision (``> 0``: snow)
    and score (its logistic function), from the same inputs as :func:`logits`.

    The head is one output channel, ``(w_1 - w_0) . h + (b_1 - b_0)``, instead of two logits
    subtracted: the same number up to float32 rounding (the sign, and so the decision, was the
    same at every point of the 12 wads-mini frames with both published checkpoints; the plugin
    README, "Speed", gives the check)."""
    return _forward(w, x, dist, ind, threads, w.wmargin, w.bmargin)[0]


def _forward(w: EvalWeights, x, dist, ind, threads, w_head: np.ndarray, b_head: np.ndarray) -> np.ndarray:
    """The network on chunks of points (see :func:`logits`), its head ``w_head`` (R, C) and
    ``b_head`` (R,); returns the (R, N) float32 head outputs."""
    import itertools

    import torch
    import torch.nn.functional as fn

    n = len(x)
    c = w.b1.shape[0]
    n_chunks = (n + CHUNK - 1) // CHUNK
    threads = max(1, min(int(threads), n_chunks))
    m = min(n, CHUNK)
    t = {k: torch.from_numpy(v) for k, v in vars(w).items()}
    h1 = _scratch("h1", n, c)  # (N, C) conv1 features of every point
    h1t = torch.from_numpy(h1)
    out_t = torch.empty((w_head.shape[0], n), dtype=torch.float32)  # (R, N): the head's outputs, transposed
    w_head_t = torch.from_numpy(np.ascontiguousarray(w_head, dtype=np.float32))  # (R, C)
    b_col = torch.from_numpy(np.ascontiguousarray(b_head, dtype=np.float32))[:, None]  # (R, 1)

    def conv1(chunks):
        g = _scratch("g1", m, w.w1flat.shape[0])  # (chunk, K * 5) distances and input rows
        gt = torch.from_numpy(g)
        for ci in chunks:
            i0, i1 = ci * CHUNK, min(n, (ci + 1) * CHUNK)
            _gather1(x, dist, ind, i0, i1, g)
            h = h1t[i0:i1]
            torch.addmm(t["b1"], gt[:i1 - i0], t["w1flat"], out=h)  # conv1: bias + per-rank products
            _bn_lrelu(h1[i0:i1], w.s1, w.t1)  # BN1, LeakyReLU

    def conv2(chunks):
        g = _scratch("g2", m, w.w2skip.shape[0])  # (chunk, K * C + 4) neighbour rows, inputs
        a = torch.from_numpy(_scratch("a2", m, c))  # (chunk, C) conv2 sums
        gt = torch.from_numpy(g)
        for ci in chunks:
            i0, i1 = ci * CHUNK, min(n, (ci + 1) * CHUNK)
            _gather(h1, x, ind, i0, i1, g)
            ai = a[:i1 - i0]
            torch.addmm(t["t2"], gt[:i1 - i0], t["w2skip"], out=ai)  # conv2 * BN2 scale + skip, + BN2 shift
            fn.leaky_relu_(ai, 0.2)
            # dropout is identity in eval; the head as (R, C) @ (C, chunk): a wide product (the
            # (chunk, C) @ (C, 2) one took ~4x longer), the same sums in another rounding
            torch.addmm(b_col, w_head_t, ai.t(), out=out_t[:, i0:i1])

    with torch_threads(1):
        if threads == 1:
            conv1(range(n_chunks))
            conv2(range(n_chunks))
        else:
            pool = _pool(threads)
            for stage in (conv1, conv2):
                nxt = itertools.count()
                list(pool.map(lambda _, stage=stage, nxt=nxt: stage(_take(nxt, n_chunks)), range(threads)))
    return out_t.numpy()


_LOCAL = threading.local()  # per-thread scratch arrays (:func:`_scratch`)
_POOL = {"pool": None, "pid": None, "n": 0}
_POOL_LOCK = threading.Lock()


def _scratch(name: str, rows: int, cols: int) -> np.ndarray:
    """This thread's (rows, cols) float32 scratch array ``name``, kept for the next call: a new
    array's pages are faulted in again on every frame (~3,600 page faults and ~10 ms of system
    time per WADS frame were measured with fresh buffers)."""
    bufs = _LOCAL.__dict__.setdefault("bufs", {})
    b = bufs.get(name)
    if b is None or b.shape[0] < rows or b.shape[1] != cols:
        b = bufs[name] = np.empty((rows, cols), dtype=np.float32)
    return b[:rows]


def _pool(n: int):
    """A thread pool of ``n`` threads kept between calls (so are its threads' scratch arrays);
    made again for another ``n`` or in a forked child (whose copy has no threads)."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    with _POOL_LOCK:
        if _POOL["pool"] is None or _POOL["pid"] != os.getpid() or _POOL["n"] != n:
            if _POOL["pool"] is not None and _POOL["pid"] == os.getpid():
                _POOL["pool"].shutdown(wait=False)
            _POOL.update(pool=ThreadPoolExecutor(n, thread_name_prefix="outdet-forward"), pid=os.getpid(), n=n)
        return _POOL["pool"]


def _take(counter, n_items):
    """The items 0..n_items-1 that this thread draws from the shared ``counter``."""
    while (i := next(counter)) < n_items:
        yield i
