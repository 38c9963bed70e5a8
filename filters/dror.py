"""DROR — Dynamic Radius Outlier Removal.

Paper: N. Charron, S. Phillips, S. L. Waslander, "De-noising of Lidar Point Clouds Corrupted
by Snowfall", 15th Conference on Computer and Robot Vision (CRV), 2018.
Official code: github.com/nickcharron/lidar_snow_removal, ``include/DROR.h`` (PCL
``KdTreeFLANN::radiusSearch``); launch defaults in ``launch/filter_dynamic_radius.launch``.

A point is kept when at least ``min_neighbors`` points (the point itself included) lie within
a search radius that grows with its horizontal range, because a spinning LiDAR's points thin
out with range: two neighbouring firings of one laser are ``2·r_xy·sin(α/2)`` ≈ ``r_xy·α``
apart. Snow flakes are isolated and fail the count.

Official numerics (reproduced exactly, ``include/DROR.h``)
----------------------------------------------------------
- r_xy = float32(sqrt(x² + y²)) of the float32 coordinates, computed in double as C++'s
  ``pow(float, 2)`` does;
- SR = float32(β · 2 · r_xy · sin(α)), then SR = max(SR, SR_min) (code formula);
- a neighbour counts when its squared 3-D float32 distance < float32(SR²) (FLANN's radius
  result set is strict); the point counts itself; kept iff count >= k_min.

Fast exact form: the number of points with squared distance < SR² is >= k exactly when the
k-th smallest squared distance (self included) is < SR². One kNN query with k = k_min
(float32; the numba grid of ``_gridknn`` when numba is installed, else pykdtree with OpenMP:
the same distances bit for bit) therefore gives the ball count's decisions, bit for bit in the
comparison, at about half its cost.

Check values (official C++ code on wads-mini frame 042223, docs/sources.md#measured): β = 3, α = 0.16°,
k_min = 3, SR_min = 0.04 m, code formula remove 9,779 of 121,699 de-duplicated points and
9,801 of the 209,297 raw points; ``tests/test_dror_dsor.py`` reproduces both counts.

Variants (explicit options)
---------------------------
- ``radius_formula="code"`` (default): SR = β · 2 · r_xy · sin(α), the current ``DROR.h``.
- ``radius_formula="paper"``: SR = β · r_xy · α (α in radians), the CRV 2018 paper's form.
- ``radius_formula="cubic_2021"``: SR = β · α · (r_xy / 5)³ (α in radians), the form the
  official code carried from about 2021-02 to 2022-11 (a bug); DSOR's and LiSnowNet's DROR
  baselines were run inside that window. The window's dates are from the official repository's
  history as summarised in docs/sources.md#dror, not re-checked here (**unverified**).
- ``range_for_radius="3d"``: radius from the 3-D range instead of r_xy; ``count_self=False``:
  do not count the point itself (points each variant flips on frame 042223:
  docs/classical-dror-dsor.md#exactness-official-numerics).
"""

from __future__ import annotations

import math

import numpy as np

from snowbench.base import FilterCard, FilterParamError, MissingInputError, SnowFilter

from ._neighbors import check_neighbor_count, knn_self

__all__ = ["DROR", "dror_search_radius"]

RADIUS_FORMULAS = ("code", "paper", "cubic_2021")
RANGES = ("xy", "3d")


def dror_search_radius(xyz: np.ndarray, radius_multiplier: float, azimuth_resolution_deg: float,
                       min_search_radius_m: float, radius_formula: str = "code",
                       range_for_radius: str = "xy") -> np.ndarray:
    """Per-point search radius SR (N,) float32, metres, with the official code's rounding.

    The official code computes the range and radius in double and stores each in a float;
    that rounding is reproduced so the final comparison matches PCL bit for bit.
    """
    p = np.asarray(xyz, dtype=np.float32).astype(np.float64)  # (N, 3) float64, exact copy
    sq = p[:, 0] ** 2 + p[:, 1] ** 2
    if range_for_radius == "3d":
        sq = sq + p[:, 2] ** 2
    rng = np.sqrt(sq).astype(np.float32).astype(np.float64)  # (N,) float rounding as in C++
    alpha = float(azimuth_resolution_deg) * math.pi / 180.0  # radians (DROR.h: deg * M_PI / 180)
    beta = float(radius_multiplier)
    if radius_formula == "code":
        sr = beta * 2.0 * rng * math.sin(alpha)
    elif radius_formula == "paper":
        sr = beta * rng * alpha
    elif radius_formula == "cubic_2021":
        sr = beta * alpha * (rng / 5.0) ** 3
    else:  # validated earlier; kept for direct callers
        raise FilterParamError(f"dror: radius_formula must be one of {RADIUS_FORMULAS}, got {radius_formula!r}")
    # C++: `if (SR < min_search_radius_) SR = min_search_radius_;` compares in double, stores float.
    sr = np.where(sr < float(min_search_radius_m), float(min_search_radius_m), sr)
    return sr.astype(np.float32)  # (N,) float32


class DROR(SnowFilter):
    """Dynamic Radius Outlier Removal (Charron et al., CRV 2018), decisions of the official code.

    Parameters
    ----------
    radius_multiplier : float
        β, unitless (default 3: launch file ``filter_dynamic_radius.launch`` and ``DROR.h``).
    azimuth_resolution_deg : float or None
        α, degrees: the angle between two firings of one laser. ``None`` (default) takes the
        scan's sensor profile (``scan.profile.azimuth_resolution_deg``: 0.2° for WADS,
        docs/sources.md#wads), as the paper intends α to be the sensor's resolution. The official
        launch file sets 0.16° (the official code's check values use it); pass it explicitly to
        reproduce them. Without a profile and without an explicit α the filter refuses to run.
    min_neighbors : int
        k_min, points within SR needed to keep a point, **the point itself included** (PCL's
        radiusSearch returns the query point), default 3 (launch file; "3 means 2 neighbours").
    min_search_radius_m : float
        SR_min, metres, floor on SR so that close points are not all removed (default 0.04,
        launch file).
    radius_formula : {"code", "paper", "cubic_2021"}
        See the module docstring; default ``"code"`` (current official code).
    range_for_radius : {"xy", "3d"}
        Range that scales SR: ``"xy"`` (default, official code) or the 3-D range.
    count_self : bool
        Count the point itself among its neighbours (default True, as PCL does). False
        reproduces re-implementations that exclude it (needs k_min other points).

    Score
    -----
    ``score_snow`` gives d_k / SR, with d_k the distance to the k_min-th nearest point (self
    included): >= 1 means snow (up to float rounding at exactly 1; the mask uses the exact
    squared comparison). Missing neighbours give float32 max.
    """

    score_is_free = True  # the score comes out of the same pass as the mask

    card = FilterCard(
        name="dror",
        title="DROR",
        citation="Charron, Phillips, Waslander, De-noising of Lidar Point Clouds Corrupted by Snowfall, CRV 2018",
        code="github.com/nickcharron/lidar_snow_removal include/DROR.h",
        inputs=(),
        family="classical",
        notes="radius_formula='code' (official) or 'paper'; neighbour counts include the point itself",
    )
    uses_numba = True  # the process executor warms numba in its workers (SnowFilter.uses_numba)

    def __init__(self, radius_multiplier: float = 3.0, azimuth_resolution_deg: float | None = None,
                 min_neighbors: int = 3, min_search_radius_m: float = 0.04,
                 radius_formula: str = "code", range_for_radius: str = "xy",
                 count_self: bool = True) -> None:
        self.radius_multiplier = radius_multiplier
        self.azimuth_resolution_deg = azimuth_resolution_deg
        self.min_neighbors = min_neighbors
        self.min_search_radius_m = min_search_radius_m
        self.radius_formula = radius_formula
        self.range_for_radius = range_for_radius
        self.count_self = count_self

    def validate_params(self) -> None:
        def pos(name, allow_zero=False):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v) \
                    or (v < 0 if allow_zero else v <= 0):
                raise FilterParamError(f"dror: {name} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {v!r}")

        pos("radius_multiplier")
        pos("min_search_radius_m", allow_zero=True)
        if self.azimuth_resolution_deg is not None:
            pos("azimuth_resolution_deg")
        k = self.min_neighbors
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise FilterParamError(f"dror: min_neighbors must be an integer >= 1 (the point itself counts), got {k!r}")
        check_neighbor_count("dror", "min_neighbors", k)
        if self.radius_formula not in RADIUS_FORMULAS:
            raise FilterParamError(f"dror: radius_formula must be one of {RADIUS_FORMULAS}, got {self.radius_formula!r}")
        if self.range_for_radius not in RANGES:
            raise FilterParamError(f"dror: range_for_radius must be one of {RANGES}, got {self.range_for_radius!r}")
        if not isinstance(self.count_self, (bool, np.bool_)):
            raise FilterParamError(f"dror: count_self must be True or False, got {self.count_self!r}")

    # ---- helpers ---------------------------------------------------------------------------
    def resolved_azimuth_deg(self, scan) -> float:
        """α in degrees: the explicit parameter, else the scan's sensor profile."""
        if self.azimuth_resolution_deg is not None:
            return float(self.azimuth_resolution_deg)
        if scan.profile is None:
            raise MissingInputError(
                f"dror needs azimuth_resolution_deg or scan.profile, but scan {scan.source_id!r} has no sensor profile"
            )
        return float(scan.profile.azimuth_resolution_deg)

    def _kth(self, scan):
        """(k-th smallest squared distance (N,) float32, SR (N,) float32)."""
        xyz = scan.xyz  # (N, 3) float32
        sr = dror_search_radius(xyz, self.radius_multiplier, self.resolved_azimuth_deg(scan),
                                self.min_search_radius_m, self.radius_formula, self.range_for_radius)
        # float32(SR²) as PCL's radiusSearch passes `static_cast<float>(radius * radius)` to FLANN
        # (a search radius above ~1.8e19 m, from a coordinate near float32's limit, gives inf as the C++ cast does)
        with np.errstate(over="ignore"):
            sr2 = (sr.astype(np.float64) ** 2).astype(np.float32)  # (N,) float32
        k = int(self.min_neighbors) + (0 if self.count_self else 1)
        # Prune at the largest radius, a little wider so no neighbour with d² < SR² is missed.
        bound = float(np.sqrt(float(sr2.max()))) * (1.0 + 1e-5) + 1e-6
        d2 = knn_self(xyz, k, distance_upper_bound=bound, sqr_dists=True)  # (N, k) float32
        return d2[:, k - 1], sr, sr2

    def _predict(self, scan):
        d2k, _, sr2 = self._kth(scan)
        # kept iff #(d² < SR²) >= k  <=>  k-th smallest d² < SR²
        return ~(d2k < sr2)  # (N,) bool, True = snow

    def _predict_and_score(self, scan):
        d2k, sr, sr2 = self._kth(scan)
        with np.errstate(over="ignore", invalid="ignore"):
            s = np.sqrt(d2k.astype(np.float64)) / sr.astype(np.float64)
        score = np.minimum(np.nan_to_num(s, nan=0.0, posinf=np.inf), np.finfo(np.float32).max).astype(np.float32)
        return ~(d2k < sr2), score
