"""DSOR — Dynamic Statistical Outlier Removal.

Paper: A. Kurup, J. Bos, "DSOR: A Scalable Statistical Filter for Removing Falling Snow from
LiDAR Point Clouds in Severe Winter Weather", arXiv:2109.07078, 2021 (the WADS paper).
Official code: ``include/dsor.hpp`` by A. Kurup (Michigan Tech, MIT licence), read here in the
mirror github.com/assasinXL/dsor_filter (the canonical repository address was not re-checked:
**unverified**); defaults from its ``launch/example.launch``.

PCL's statistical outlier removal with a threshold that grows with range, because a spinning
LiDAR's point spacing grows with range:

- d_i = mean distance from point i to its k − 1 nearest *other* points (the kNN query with
  k entries returns the point itself first; entries 1 … k−1 are averaged);
- μ = mean of d_i over the scan, σ = **sample** standard deviation (n − 1);
- T_g = μ + s·σ; T_i = T_g · r_m · r_i with r_i the 3-D range of point i;
- inlier iff d_i < T_i (strict); everything else is snow.

Official numerics reproduced: squared kNN distances in float32 (PCL/FLANN), their square roots
averaged in double and stored as float32; μ and σ in double from the float32 d_i (σ² by the
one-pass formula of ``dsor.hpp``); s and r_m are ``float`` arguments of ``dsor()`` and are
rounded to float32; r_i = float32(sqrt(x² + y² + z²)).

Check values (official C++ code on wads-mini frame 042223, docs/sources.md#measured): k = 5, s = 0.01,
r_m = 0.05 remove 17,444 of 121,699 de-duplicated points and 24,845 of the 209,297 raw points;
``tests/test_dror_dsor.py`` reproduces both counts.

Variants (explicit options): ``range_for_threshold="xy"`` uses the horizontal range (points it
flips on frame 042223: docs/classical-dror-dsor.md#exactness-official-numerics).
"""

from __future__ import annotations

import math

import numpy as np

from snowbench.base import FilterCard, FilterParamError, SnowFilter

from ._neighbors import check_neighbor_count, knn, knn_self

__all__ = ["DSOR", "dsor_mean_distance"]

RANGES = ("3d", "xy")


def dsor_mean_distance(xyz: np.ndarray, k: int, tree=None) -> np.ndarray:
    """d_i (N,) float32: mean distance to the k − 1 nearest other points (kNN entries 1..k−1).

    Missing neighbours (a cloud with fewer than k points) make d_i = inf.
    """
    # exact kNN, squared float32 distances (numba grid when available, else pykdtree)
    if tree is not None:
        d2 = knn(tree, int(k), sqr_dists=True)  # (N, k) float32
    else:
        d2 = knn_self(xyz, int(k), sqr_dists=True)  # (N, k) float32
    # sqrt in float32 as dsor.hpp takes sqrt of a float; summed in double in the order
    # j = 1 .. k-1 as its loop does (column by column: also ~2x faster than a row reduction)
    d = np.sqrt(d2)  # (N, k) float32
    acc = d[:, 1].astype(np.float64)  # (N,)
    for j in range(2, int(k)):
        acc += d[:, j]
    return (acc / (int(k) - 1)).astype(np.float32)


class DSOR(SnowFilter):
    """Dynamic Statistical Outlier Removal (Kurup & Bos 2021), decisions of the official code.

    Parameters
    ----------
    k : int
        Neighbours queried, **the point itself included** (``mean_k`` of ``dsor.hpp``), so d_i
        averages k − 1 other points. Default 5 (``launch/example.launch``). Must be >= 2.
    std_multiplier : float
        s, unitless, multiplies the sample std of d_i (default 0.01, launch file).
    range_multiplier : float
        r_m, 1/metre, scales the global threshold by the range (default 0.05, launch file).
    range_for_threshold : {"3d", "xy"}
        Range r_i that scales the threshold: ``"3d"`` (default, official code) or horizontal.

    Score
    -----
    ``score_snow`` gives d_i / T_i: >= 1 means snow (the mask uses the exact comparison).
    """

    score_is_free = True  # the score comes out of the same pass as the mask

    card = FilterCard(
        name="dsor",
        title="DSOR",
        citation=("Kurup, Bos, DSOR: A Scalable Statistical Filter for Removing Falling Snow from LiDAR Point Clouds "
                  "in Severe Winter Weather, arXiv:2109.07078, 2021"),
        code="include/dsor.hpp (A. Kurup, MTU), mirror github.com/assasinXL/dsor_filter",
        inputs=(),
        family="classical",
        notes="k includes the point itself; sample std; threshold scaled by 3-D range",
    )
    uses_numba = True  # the process executor warms numba in its workers (SnowFilter.uses_numba)

    def __init__(self, k: int = 5, std_multiplier: float = 0.01, range_multiplier: float = 0.05,
                 range_for_threshold: str = "3d") -> None:
        self.k = k
        self.std_multiplier = std_multiplier
        self.range_multiplier = range_multiplier
        self.range_for_threshold = range_for_threshold

    def validate_params(self) -> None:
        k = self.k
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 2:
            raise FilterParamError(f"dsor: k must be an integer >= 2 (it includes the point itself), got {k!r}")
        check_neighbor_count("dsor", "k", k)
        for name in ("std_multiplier", "range_multiplier"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise FilterParamError(f"dsor: {name} must be a finite number, got {v!r}")
        if not self.range_multiplier > 0:
            raise FilterParamError(f"dsor: range_multiplier must be > 0, got {self.range_multiplier!r}")
        if self.range_for_threshold not in RANGES:
            raise FilterParamError(f"dsor: range_for_threshold must be one of {RANGES}, got {self.range_for_threshold!r}")

    def _terms(self, scan):
        """(d_i (N,) float32, T_i (N,) float64)."""
        xyz = scan.xyz  # (N, 3) float32
        d = dsor_mean_distance(xyz, int(self.k))  # (N,) float32
        n = d.size
        dd = d.astype(np.float64)
        fin = np.isfinite(dd)
        if n >= 2 and fin.all():
            # one-pass mean and sample variance as dsor.hpp (squares of float32 in float32)
            s1 = dd.sum()
            s2 = (d * d).astype(np.float64).sum()
            mean = s1 / n
            var = (s2 - s1 * s1 / n) / (n - 1)
            std = math.sqrt(max(var, 0.0))
        else:
            # fewer than k points: d_i = inf and no point can be an inlier (C++ would read
            # unset distances); one point: the sample std is undefined — use 0
            mean = float(dd[fin].mean()) if fin.any() else math.inf
            std = 0.0
        t_g = mean + float(np.float32(self.std_multiplier)) * std
        p = xyz.astype(np.float64)
        sq = p[:, 0] ** 2 + p[:, 1] ** 2
        if self.range_for_threshold == "3d":
            sq = sq + p[:, 2] ** 2
        rng = np.sqrt(sq).astype(np.float32).astype(np.float64)  # (N,) float rounding as C++
        t = t_g * float(np.float32(self.range_multiplier)) * rng  # (N,) float64
        return d, t

    def _predict(self, scan):
        d, t = self._terms(scan)
        return ~(d.astype(np.float64) < t)  # (N,) bool, True = snow

    def _predict_and_score(self, scan):
        d, t = self._terms(scan)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            s = d.astype(np.float64) / t
        score = np.minimum(np.nan_to_num(s, nan=0.0, posinf=np.inf), np.finfo(np.float32).max).astype(np.float32)
        return ~(d.astype(np.float64) < t), score
