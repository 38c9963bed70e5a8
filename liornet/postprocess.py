"""LIORNet post-processing (PP): predicted snow that physics rules out is restored as non-snow.

Paper ("Configuration Options", Tables model_compare and performance_compare): snow predicted
beyond the snow sensing limit, or below the ground surface, is turned back into non-snow.
Two limits appear in the paper and both are offered:

- ``71.235`` m, the "theoretical snow sensing limit" of Table model_compare (see
  :mod:`liornet.pseudolabels` for the derivation and what is unverified);
- ``20`` m, "the optimal range" of Table performance_compare (the paper does not say how it was
  chosen; most likely on WADS labels, so it is not our default).

The ground test is the pseudo-label preprocessing's: ``z <= ground_z + margin`` with the
ground height from the sensor profile's mounting height.
"""

from __future__ import annotations

import numpy as np

from snowbench.errors import InputError

__all__ = ["postprocess"]


def postprocess(is_snow: np.ndarray, r: np.ndarray, z: np.ndarray, *, range_limit_m: float,
                ground_z_m: float, ground_margin_m: float = 0.25) -> np.ndarray:
    """(N,) bool: ``is_snow`` with points beyond ``range_limit_m`` (3-D range, metres) or at/below
    ``ground_z_m + ground_margin_m`` (sensor-frame z, metres) set to non-snow."""
    is_snow = np.asarray(is_snow, dtype=bool)
    r = np.asarray(r)
    z = np.asarray(z)
    if not (is_snow.shape == r.shape == z.shape):
        raise InputError(f"postprocess(): shapes differ: mask {is_snow.shape}, range {r.shape}, z {z.shape}")
    return is_snow & (r <= range_limit_m) & (z > ground_z_m + ground_margin_m)
