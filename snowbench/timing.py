"""Timing protocol: warm-up, then only the filter call is timed, one scan at a time.

``perf_counter`` brackets the call; where the filter runs on CUDA the device is synchronised
before and after, so asynchronous kernels are not reported as free. Per-scan latencies are
stored; tables report the median in ms and Hz = 1000 / median ms.
"""

from __future__ import annotations

import sys
import time

import numpy as np

__all__ = ["timed_call", "cuda_sync", "on_warmup_done", "warmup_done", "set_before_timed_calls", "before_timed_calls"]

_WARMUP_DONE: list = []  # one-shot callbacks of this process, run when a unit's warm-up has ended
_BEFORE_TIMED: list = [None]  # this process's hook before a unit's first timed call (or None)


def cuda_sync(device: str) -> None:
    if device.startswith("cuda") and "torch" in sys.modules:
        sys.modules["torch"].cuda.synchronize()


def timed_call(fn, *args, device: str = "cpu"):
    """Run ``fn(*args)`` and return ``(result, elapsed_ms)``."""
    cuda_sync(device)
    t0 = time.perf_counter()
    out = fn(*args)
    cuda_sync(device)
    return out, (time.perf_counter() - t0) * 1e3


def on_warmup_done(fn) -> None:
    """Call ``fn()`` once, the next time a unit of this process ends its warm-up (before its first
    timed call; :func:`warmup_done`). The process executor's workers use it to turn the cyclic
    garbage collector back on (:mod:`snowbench.executors.local`)."""
    _WARMUP_DONE.append(fn)


def warmup_done() -> None:
    """Run (and forget) the callbacks of :func:`on_warmup_done`; the runner calls it after the
    untimed warm-up calls of a unit's first scan, none included."""
    while _WARMUP_DONE:
        _WARMUP_DONE.pop(0)()


def set_before_timed_calls(fn) -> None:
    """Call ``fn(unit_id)`` before the first timed call of every unit this process runs, from
    now on (``None``: nothing). The process executor's workers use it to wait until their
    coordinator has stored the previous unit's result, so that no storage work of the
    coordinator overlaps a timed call (:mod:`snowbench.executors.local`)."""
    _BEFORE_TIMED[0] = fn


def before_timed_calls(unit_id: str) -> None:
    """The hook of :func:`set_before_timed_calls`; the runner calls it once a unit, after the
    warm-up and before the first timed call."""
    if _BEFORE_TIMED[0] is not None:
        _BEFORE_TIMED[0](unit_id)


def median_ms(latencies_ms) -> float:
    lat = np.asarray(latencies_ms, dtype=float)
    return float(np.median(lat)) if lat.size else float("nan")
