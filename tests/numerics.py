"""Comparisons of float results whose last bits depend on the CPU's kernels.

A decision ``score > threshold`` computed by two paths (or on two CPUs) whose scores agree only
to rounding can differ where the score lies within that rounding of the threshold, and nowhere
else. These helpers say so exactly: masks must be equal everywhere except at such points.
"""

from __future__ import annotations

import numpy as np


def assert_masks_agree_off_threshold(mask: np.ndarray, ref_mask: np.ndarray, ref_score: np.ndarray,
                                     threshold: float, atol: float) -> None:
    """``mask == ref_mask`` wherever ``|ref_score - threshold| > atol``; within ``atol`` of the
    threshold either decision is accepted. (N,) bool, (N,) bool, (N,) float."""
    mask, ref_mask = np.asarray(mask, bool), np.asarray(ref_mask, bool)
    assert mask.shape == ref_mask.shape == np.shape(ref_score)
    differ = mask != ref_mask
    near = np.abs(np.asarray(ref_score, np.float64) - float(threshold)) <= atol
    bad = differ & ~near
    assert not bad.any(), (f"{int(bad.sum())} of {mask.size} decisions differ although their score lies more than "
                           f"{atol:g} from the threshold {threshold:g} (first at index {int(np.flatnonzero(bad)[0])})")
