"""numba's one-time start-up (its import, the LLVM target, the runtime library), paid by loading
one trivial cached kernel: when a filter of the run says :attr:`snowbench.SnowFilter.uses_numba`,
the process executor's workers call :func:`warm_numba` before they say they are ready, while
the coordinator is still setting up the run, so that the first filter call of the first unit
loads only its own kernels. Measured on the 2-core AMD EPYC VM (fresh
processes, frame 042231): DROR's first call took 1.03-1.42 s cold and 0.16-0.20 s after this
warm-up, which itself took 0.88-1.16 s. Only :mod:`snowbench.executors.local` imports this
module, so ``import snowbench`` never imports numba."""

from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True)
def _touch(x):
    return x + 1


def warm_numba() -> None:
    """Load (on the first call ever: compile and cache) a trivial kernel."""
    _touch(1)
