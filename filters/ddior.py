"""DDIOR — Dynamic Distance–Intensity Outlier Removal.

Paper: Wang et al., "A Scalable and Accurate De-Snowing Algorithm for LiDAR Point Clouds in
Winter", Remote Sensing 14(6):1468, 2022 (doi:10.3390/rs14061468). Official code: none public
(none found; **unverified** that none exists). The paper's equations were not available here
(**unverified**).

The rule implemented is the only concrete public form (docs/sources.md#ddior), from a public Python
re-implementation of the classical filters (``DDIOR_fn`` in a ``pointcloud_filters.py``,
repository not identified); its constants are **unverified** against the paper:

- d_i = mean distance from point i to its k nearest *other* points (k = 5, self excluded);
- μ = mean of d_i over the cloud;
- α(r) = 0.016 for r < 10 m, + 0.002 per further 10 m, 0.034 for r >= 90 m (3-D range r);
- T_i = (α(r_i) + 0.1 · I_i) · μ · r_i;
- inlier iff d_i < T_i (strict); every other point is snow.

It is DSOR-like (a global mean neighbour distance scaled by range), with a threshold that
grows with range in steps and with intensity, so bright returns are kept.

Intensity scale of the 0.1·I term
---------------------------------
The re-implementation adds 0.1·I to α ≈ 0.02 with I read straight from WADS ``.bin`` files,
i.e. raw 0–255 intensity (that it ran on raw WADS values is our reading of its loader-free
code: **unverified**). On that scale any return with I >= 1 gets a threshold at least 6× that
of an I = 0 point, which is the intended "bright points are structure" effect; on unit
intensity the same 0.1 would be 255× weaker and DDIOR would collapse to a much stricter
range-only test. So by default (``intensity_term_scale="raw255"``) the term uses the
intensity converted to the raw 0–255 scale, whatever ``scan.intensity_scale`` is (unit scans
are multiplied by 255). ``intensity_term_scale="unit"`` applies 0.1 to unit intensity instead.

Variants and edge cases
-----------------------
- ``range_bin_closed="left"`` (default): bins [0, 10), [10, 20), … as docs/sources.md#ddior writes
  α(r); ``"right"``: (0, 10], (10, 20], … as the re-implementation's vectorised
  ``np.searchsorted(side="left")`` assigns ranges exactly on an edge (its if-chain version
  uses the left-closed form).
- Points with fewer than k other points in the cloud have no d_i: they are snow and are left
  out of μ. A cloud of exact duplicates has d_i = 0 = μ, so T_i = 0 and, with the strict
  comparison, every point is snow (as the definition says; de-duplicate first).
"""

from __future__ import annotations

import math

import numpy as np

from snowbench.base import FilterCard, FilterParamError, SnowFilter

from ._neighbors import check_neighbor_count, knn_self

__all__ = ["DDIOR", "ddior_alpha"]

BIN_CLOSED = ("left", "right")
TERM_SCALES = ("raw255", "unit")


def ddior_alpha(r: np.ndarray, alpha_base: float = 0.016, alpha_step: float = 0.002,
                range_bin_m: float = 10.0, alpha_max: float = 0.034, closed: str = "left") -> np.ndarray:
    """α(r) (N,) float64: ``alpha_base + alpha_step · bin(r)``, capped at ``alpha_max``.

    ``closed="left"``: bin = floor(r / range_bin_m); ``"right"``: bin = ceil(r / range_bin_m) − 1
    (so a range exactly on an edge falls in the lower bin), never below 0.
    """
    x = np.asarray(r, dtype=np.float64) / float(range_bin_m)  # (N,) float64
    b = np.floor(x) if closed == "left" else np.maximum(np.ceil(x) - 1.0, 0.0)
    return np.minimum(float(alpha_base) + float(alpha_step) * b, float(alpha_max))


class DDIOR(SnowFilter):
    """Dynamic Distance–Intensity Outlier Removal (Wang et al., Remote Sensing 14(6):1468, 2022).

    See the module docstring for the rule and its sources.

    Parameters
    ----------
    k_neighbors : int
        k, nearest *other* points averaged into d_i (default 5, re-implementation; **unverified**).
    alpha_base : float
        α for r < ``range_bin_m``, unitless (default 0.016, re-implementation; **unverified**).
    alpha_step : float
        Increase of α per range bin, unitless (default 0.002, re-implementation; **unverified**).
    range_bin_m : float
        Width of a range bin, metres (default 10, re-implementation; **unverified**).
    alpha_max : float
        Cap of α, reached at r >= 90 m with the defaults (default 0.034, re-implementation;
        **unverified**).
    intensity_coefficient : float
        Weight of the intensity term, per intensity unit of ``intensity_term_scale``
        (default 0.1, re-implementation; **unverified**).
    intensity_term_scale : {"raw255", "unit"}
        Scale the intensity is converted to before the 0.1·I term (default ``"raw255"``, see the
        module docstring).
    range_bin_closed : {"left", "right"}
        Which edge of a range bin is closed (default ``"left"``: r < 10 m gets 0.016).
    """

    score_is_free = True  # the score comes out of the same pass as the mask

    card = FilterCard(
        name="ddior",
        title="DDIOR",
        citation=("Wang et al., A Scalable and Accurate De-Snowing Algorithm for LiDAR Point Clouds in Winter, "
                  "Remote Sensing 14(6):1468, 2022"),
        code="no official code; constants from a public Python re-implementation (unverified)",
        inputs=("intensity",),
        family="classical",
        notes="T_i = (alpha(r) + 0.1 I_raw255) mu r; inlier iff d_i < T_i; constants unverified",
    )
    uses_numba = True  # the process executor warms numba in its workers (SnowFilter.uses_numba)

    def __init__(self, k_neighbors: int = 5, alpha_base: float = 0.016, alpha_step: float = 0.002,
                 range_bin_m: float = 10.0, alpha_max: float = 0.034, intensity_coefficient: float = 0.1,
                 intensity_term_scale: str = "raw255", range_bin_closed: str = "left") -> None:
        self.k_neighbors = k_neighbors
        self.alpha_base = alpha_base
        self.alpha_step = alpha_step
        self.range_bin_m = range_bin_m
        self.alpha_max = alpha_max
        self.intensity_coefficient = intensity_coefficient
        self.intensity_term_scale = intensity_term_scale
        self.range_bin_closed = range_bin_closed

    def validate_params(self) -> None:
        k = self.k_neighbors
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise FilterParamError(f"ddior: k_neighbors must be an integer >= 1, got {k!r}")
        check_neighbor_count("ddior", "k_neighbors", k)
        for name, strict in (("alpha_base", False), ("alpha_step", False), ("range_bin_m", True),
                             ("alpha_max", False), ("intensity_coefficient", False)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(float(v)) or (v <= 0 if strict else v < 0):
                raise FilterParamError(f"ddior: {name} must be a finite number {'> 0' if strict else '>= 0'}, got {v!r}")
        if self.intensity_term_scale not in TERM_SCALES:
            raise FilterParamError(f"ddior: intensity_term_scale must be one of {TERM_SCALES}, got {self.intensity_term_scale!r}")
        if self.range_bin_closed not in BIN_CLOSED:
            raise FilterParamError(f"ddior: range_bin_closed must be one of {BIN_CLOSED}, got {self.range_bin_closed!r}")

    def _run(self, scan):
        """(mask, score): score = d_i − T_i in metres (snow iff >= 0; float32 max if d_i is undefined)."""
        pts = np.ascontiguousarray(scan.xyz, dtype=np.float32)  # (N, 3) float32
        k = int(self.k_neighbors)
        dist = knn_self(pts, k + 1)  # (N, k+1) float32, column 0 = the point itself
        if k < 8:
            # numpy sums fewer than 8 terms left to right, so this column-wise sum is the same
            # mean bit for bit, without the (N, k) float64 copy (~1.7 ms on a WADS frame)
            acc = dist[:, 1].astype(np.float64)  # (N,) float64
            for j in range(2, k + 1):
                acc += dist[:, j]
            d = acc / k  # (N,) float64, inf if < k others
        else:
            d = dist[:, 1:].astype(np.float64).mean(axis=1)  # (N,) float64, inf if < k others
        ok = np.isfinite(d)
        mu = float(d[ok].mean()) if ok.any() else 0.0
        r = scan.range.astype(np.float64)  # (N,) float64, 3-D range
        alpha = ddior_alpha(r, self.alpha_base, self.alpha_step, self.range_bin_m, self.alpha_max,
                            self.range_bin_closed)  # (N,) float64
        inten = scan.intensity_as(self.intensity_term_scale).astype(np.float64)  # (N,)
        t = (alpha + float(self.intensity_coefficient) * inten) * mu * r  # (N,) float64, metres
        inlier = ok & (d < t)
        score = np.where(ok, d - t, np.finfo(np.float32).max)
        return ~inlier, np.clip(score, -np.finfo(np.float32).max, np.finfo(np.float32).max).astype(np.float32)

    def _predict_and_score(self, scan):
        return self._run(scan)
