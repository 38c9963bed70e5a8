"""Does the built-in synthetic set depend on the last bit of numpy's transcendental functions?

Other CPUs (for example numpy's AVX-512 kernels) may round ``sin``/``cos``/``exp``/``expm1`` one or
a few ulps differently. This script regenerates the default set with every result of those four
functions moved one ulp up (or down) and compares the set's SHA-256 with the reference recorded
in ``datasets/synthetic.py``. Run it also with ``NPY_DISABLE_CPU_FEATURES=X86_V3`` to use numpy's
baseline (SSE) kernels instead of its AVX2 ones.

Usage (from the repository root)::

    .venv/bin/python benchmarks/synth_rounding.py up
    .venv/bin/python benchmarks/synth_rounding.py down
"""

from __future__ import annotations

import sys
import tempfile

import numpy as np

FUNCTIONS = ("sin", "cos", "exp", "expm1")


def main(direction: str) -> int:
    if direction not in ("up", "down", "none"):
        raise SystemExit("usage: synth_rounding.py up|down|none")
    moved = [0]
    towards = np.inf if direction == "up" else -np.inf

    def wrap(f):
        def g(x, *a, **k):
            y = f(x, *a, **k)
            if direction != "none" and isinstance(y, np.ndarray) and y.dtype in (np.float32, np.float64):
                moved[0] += y.size
                return np.nextafter(y, y.dtype.type(towards))
            return y
        return g

    for name in FUNCTIONS:  # the generator calls them as np.NAME, so this reaches every call
        setattr(np, name, wrap(getattr(np, name)))
    from snowbench.datasets import synthetic as syn

    with tempfile.TemporaryDirectory() as d:
        syn.DefaultSyntheticDataset(cache_dir=d).ensure()
        digest = open(f"{d}/sha256.txt").read().strip()
    same = digest == syn.DEFAULT_SET_SHA256
    print(f"{direction}: {moved[0]:,} results moved by one ulp; set sha256 {digest[:12]} "
          f"{'==' if same else '!='} reference {syn.DEFAULT_SET_SHA256[:12]}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1] if len(sys.argv) > 1 else "up"))
