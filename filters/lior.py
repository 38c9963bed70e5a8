"""LIOR — Low-Intensity Outlier Removal.

Paper: J.-I. Park et al., "Fast and Accurate Desnowing Algorithm for LiDAR Point
Clouds", IEEE Access 8, 2020.
Official code: none public (none found; **unverified** that none exists). This module follows
the paper's description as summarised in docs/sources.md#lior and the public re-implementations
named there, whose conventions are kept as explicit options:

- 4DenoiseNet (github.com/alvariseppanen/4DenoiseNet,
  ``networks/train/tasks/semantic/LIOR_infer.py``): range-dependent threshold
  ``0.0469 · 126455 / r²``, snow iff ``I <= threshold`` (it uses a DROR-style range-image test
  instead of RIS);
- CRFOR (github.com/dut-mdmu/CRFOR, ``CRFOR.py``, "follows LIOR"): candidate iff ``I <= 2``
  and ``r <= 30 m`` on raw WADS intensity;
- an unattributed public Python set of classical filters (``LIOR_fn`` in a
  ``pointcloud_filters.py``; repository not identified): ``I <= 5``, ``r <= 71.2 m``, RIS
  restores a candidate when its (k+1)-th nearest point, self included, is closer than R
  (i.e. the point itself is *not* counted).

Algorithm
---------
1. Intensity gate: a point is a snow *candidate* iff ``I < I_th(r)`` (``"lt"``, the method's
   description; ``intensity_comparison="le"`` gives the re-implementations' ``I <= I_th``).
2. Detection-range gate: only points with 3-D range ``r < R_det`` can be candidates (snow is
   too small to return light from far away).
3. Radius Inlier Saving (RIS): a candidate with at least ``k`` points within radius ``R``
   (strictly closer than R, counted in the *full* cloud, the point itself included by
   default as PCL's ``radiusSearch`` returns it) is restored as an inlier; the remaining
   candidates are snow. Only candidates are queried (they are few), through one bounded kNN
   query of the shared float32 pykdtree helpers: "count >= k" is exactly "k-th nearest
   distance (self included) < R".

How I_th is obtained (``intensity_threshold_mode``)
---------------------------------------------------
- ``"fixed"`` (default): one threshold on the scan's intensity scale. ``None`` = from the
  sensor: **2** on the raw 0–255 scale (the value CRFOR uses "following LIOR"; docs/sources.md#lior
  lists 1–5 in re-implementations) and the same return strength on the unit scale,
  **2/255**. Default because it is what the WADS literature runs and because the physics form
  below, with the only published constants, flags most near-range points as candidates on
  WADS (measurements: docs/classical-lior.md#lior-park-et-al-ieee-access-8-2020-no-official-code-found).
- ``"physics"``: the LiDAR range equation for a diffuse target, I ∝ ρ·cosθ / r², gives a
  snow particle's largest expected intensity ``I_th(r) = C · ρ_snow · cosθ / r²``.
  ``C`` (``range_constant``, intensity·m²) is the sensor's calibration constant, ``ρ_snow``
  (``snow_reflectance``) the particle's effective reflectance, ``cosθ`` (``incidence_cos``) the
  incidence cosine (1: a particle faces the beam). The only concrete published instance is
  4DenoiseNet's ``0.0469 · 126455 / r²``: ρ_snow = 0.0469, C = 126455. Which intensity scale
  C = 126455 was written for is **unverified**: 4DenoiseNet compares it with remissions read
  unscaled from its SnowyKITTI ``.bin`` files (``common/laserscan.py``), KITTI-style and so
  probably in [0, 1], where the threshold exceeds 1 for every r < 77 m and the gate passes
  almost everything (its DROR-style test then decides). Here C is taken on the raw 0–255
  scale, where the gate still selects (the threshold exceeds 255 only below 4.8 m), and is
  divided by 255 on unit-intensity scans; pass ``range_constant=126455`` on a unit scan to
  reproduce 4DenoiseNet literally. The paper's own derivation and constants: **unverified**.

RIS radius (``ris_radius_mode``)
--------------------------------
- ``"fixed"`` (default, the paper's form): one radius R for every candidate.
- ``"range"``: ``R_i = max(R, β · r_xy,i · Δθ)`` with β = ``ris_radius_multiplier`` (default 3,
  DROR's launch-file multiplier) and Δθ the sensor's azimuth step (``scan.profile``): the
  neighbourhood follows the sensor's own point spacing, as DROR's radius does, so RIS can still
  restore structure beyond the range where the spacing exceeds R (~28 m for 0.2° and R = 0.1 m).
  A project variant, not in the paper.

R_det: 71.235 m is the seed paper's (LIORNet) sensing-range constant, "determined by LiDAR
mounting height and ground geometry"; its derivation is **unverified**, so it is used as a
sensor-independent default (it is not recomputed from ``scan.profile``).

Score
-----
``score_snow`` is the intensity margin ``I_th(r) − I`` (scan intensity units) for points
inside the range gate that RIS does not restore; points outside the range gate or restored by
RIS get ``−(I_max + 1)`` (I_max = 255 or 1), below every attainable margin. The mask equals
``score > 0`` (``"lt"``) or ``score >= 0`` (``"le"``). A threshold ``t >= 0`` on the score is
exactly LIOR with I_th lowered by t (RIS status does not depend on the threshold);
negative t only re-admits non-candidates without an RIS check.
"""

from __future__ import annotations

import math

import numpy as np

from snowbench.base import FilterCard, FilterParamError, MissingInputError, SnowFilter

from ._neighbors import build_tree, knn

__all__ = ["LIOR", "lior_threshold", "ris_restored", "intensity_max_of", "FIXED_THRESHOLD_RAW255",
           "PHYSICS_CONSTANT_RAW255", "SNOW_REFLECTANCE_4DENOISENET", "SNOW_DETECTION_RANGE_M"]

# Defaults and where they come from (see the module docstring).
FIXED_THRESHOLD_RAW255 = 2.0          # CRFOR "follows LIOR" (raw 0..255)
PHYSICS_CONSTANT_RAW255 = 126455.0    # 4DenoiseNet LIOR_infer.py i_constant (scale unverified)
SNOW_REFLECTANCE_4DENOISENET = 0.0469  # 4DenoiseNet LIOR_infer.py i2_constant
SNOW_DETECTION_RANGE_M = 71.235       # seed paper (LIORNet) sensing-range constant
THRESHOLD_MODES = ("fixed", "physics")
RIS_RADIUS_MODES = ("fixed", "range")
COMPARISONS = ("lt", "le")
_R_FLOOR_M = 1e-3  # ranges below 1 mm are clamped so I_th(r) stays finite


def intensity_max_of(scan) -> float:
    """Full-scale intensity of the scan's own scale: 255 (raw255) or 1 (unit)."""
    return 255.0 if scan.intensity_scale == "raw255" else 1.0


def _check_number(name, v, *, lo=None, lo_open=False, allow_none=False, filt="lior"):
    if v is None and allow_none:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(float(v)):
        raise FilterParamError(f"{filt}: {name} must be a finite number, got {v!r}")
    if lo is not None and (float(v) <= lo if lo_open else float(v) < lo):
        raise FilterParamError(f"{filt}: {name} must be {'>' if lo_open else '>='} {lo}, got {v!r}")


def lior_threshold(r: np.ndarray, scan, mode: str, intensity_threshold, range_constant,
                   snow_reflectance: float, incidence_cos: float) -> np.ndarray:
    """I_th per point (N,) float32 on the scan's intensity scale.

    ``r`` (N,) float32 is the 3-D range in metres. Sensor-dependent defaults (``None``) are
    resolved from ``scan.intensity_scale``.
    """
    scale = intensity_max_of(scan) / 255.0  # raw255 -> 1, unit -> 1/255
    if mode == "fixed":
        th = FIXED_THRESHOLD_RAW255 * scale if intensity_threshold is None else float(intensity_threshold)
        return np.full(r.shape, th, dtype=np.float32)
    c = PHYSICS_CONSTANT_RAW255 * scale if range_constant is None else float(range_constant)
    rr = np.maximum(r.astype(np.float64), _R_FLOOR_M)  # (N,) float64, clamp avoids 1/0
    return (c * float(snow_reflectance) * float(incidence_cos) / (rr * rr)).astype(np.float32)


def ris_restored(tree, points: np.ndarray, query_index: np.ndarray, radius_m,
                 min_neighbors: int, count_self: bool) -> np.ndarray:
    """Radius Inlier Saving for the query points: True where at least ``min_neighbors`` points
    of the full cloud lie strictly within ``radius_m`` (the point itself counted iff
    ``count_self``). ``query_index`` (M,) int indexes ``points`` (N, 3) float32; ``radius_m`` is
    a scalar or one radius per query point (M,), metres.

    "count >= k" is evaluated as "k-th nearest squared distance (self included) < R²" in
    float32, one bounded kNN query for the M points only.
    """
    m = len(query_index)
    if m == 0:
        return np.zeros(0, dtype=bool)
    k = int(min_neighbors) + (0 if count_self else 1)  # kNN rank, self included
    if k <= 1:  # self alone satisfies the count
        return np.ones(m, dtype=bool)
    rad = np.asarray(radius_m, dtype=np.float32)  # () or (M,) float32
    r2 = rad * rad
    # The bound only prunes the search; the exact comparison is done below on squared float32.
    d2 = knn(tree, k, distance_upper_bound=float(rad.max()) * 1.001 + 1e-6, query=points[query_index],
             sqr_dists=True)  # (M, k) float32, inf where missing
    return d2[:, k - 1] < r2


class LIOR(SnowFilter):
    """Low-Intensity Outlier Removal (Park et al., IEEE Access 8, 2020); see the module docstring.

    Parameters
    ----------
    intensity_threshold_mode : {"fixed", "physics"}
        How I_th is obtained (default ``"fixed"``, see the module docstring for why).
    intensity_threshold : float or None
        Fixed I_th on the scan's intensity scale (``"fixed"`` mode). ``None`` (default) = from
        the sensor: 2 on raw 0–255 scans (CRFOR), 2/255 on unit-intensity scans.
    range_constant : float or None
        C of the physics threshold, scan intensity units · m². ``None`` (default) = 126455
        (4DenoiseNet) on raw scans, 126455/255 on unit scans (scale **unverified**).
    snow_reflectance : float
        ρ_snow, unitless (default 0.0469, 4DenoiseNet ``i2_constant``).
    incidence_cos : float
        cosθ, unitless in (0, 1] (default 1: a particle faces the beam; the paper's value is
        **unverified**).
    intensity_comparison : {"lt", "le"}
        Candidate iff ``I < I_th`` (default, the method's description) or ``I <= I_th`` (CRFOR,
        4DenoiseNet and the other re-implementations).
    snow_detection_range_m : float
        R_det, metres: only points with 3-D range < R_det can be snow (default 71.235, the
        seed paper's constant; derivation **unverified**).
    ris_radius_m : float
        R, metres, the RIS search radius (default 0.1, as the re-implementations, docs/sources.md#lior).
    ris_min_neighbors : int
        k, points within R that restore a candidate (default 3, as the re-implementations).
    ris_count_self : bool
        Count the candidate itself among the k (default True, as PCL's radiusSearch returns
        the query point; False = k other points, as the Python re-implementation does).
    ris_radius_mode : {"fixed", "range"}
        Fixed R (default, the paper) or ``max(R, β · r_xy · Δθ)`` (project variant, see the
        module docstring).
    ris_radius_multiplier : float
        β of the ``"range"`` mode, unitless (default 3, DROR's launch-file multiplier).
    azimuth_resolution_deg : float or None
        Δθ of the ``"range"`` mode, degrees. ``None`` = ``scan.profile.azimuth_resolution_deg``
        (0.2° for WADS and VLP-32C); unused in ``"fixed"`` mode.
    """

    score_is_free = True  # the score comes out of the same pass as the mask

    card = FilterCard(
        name="lior",
        title="LIOR",
        citation="Park et al., Fast and Accurate Desnowing Algorithm for LiDAR Point Clouds, IEEE Access 8, 2020",
        code="no official code; conventions from 4DenoiseNet LIOR_infer.py and CRFOR (see docstring)",
        inputs=("intensity",),
        family="classical",
        notes="I_th fixed per intensity scale (default) or range-equation physics form; RIS counts the point itself by default",
    )
    uses_numba = True  # the process executor warms numba in its workers (SnowFilter.uses_numba)

    def __init__(self, intensity_threshold_mode: str = "fixed", intensity_threshold: float | None = None,
                 range_constant: float | None = None, snow_reflectance: float = SNOW_REFLECTANCE_4DENOISENET,
                 incidence_cos: float = 1.0, intensity_comparison: str = "lt",
                 snow_detection_range_m: float = SNOW_DETECTION_RANGE_M, ris_radius_m: float = 0.1,
                 ris_min_neighbors: int = 3, ris_count_self: bool = True, ris_radius_mode: str = "fixed",
                 ris_radius_multiplier: float = 3.0, azimuth_resolution_deg: float | None = None) -> None:
        self.intensity_threshold_mode = intensity_threshold_mode
        self.intensity_threshold = intensity_threshold
        self.range_constant = range_constant
        self.snow_reflectance = snow_reflectance
        self.incidence_cos = incidence_cos
        self.intensity_comparison = intensity_comparison
        self.snow_detection_range_m = snow_detection_range_m
        self.ris_radius_m = ris_radius_m
        self.ris_min_neighbors = ris_min_neighbors
        self.ris_count_self = ris_count_self
        self.ris_radius_mode = ris_radius_mode
        self.ris_radius_multiplier = ris_radius_multiplier
        self.azimuth_resolution_deg = azimuth_resolution_deg

    # ---- parameters -------------------------------------------------------------------------
    def validate_params(self) -> None:
        name = self.card.name
        if self.intensity_threshold_mode not in THRESHOLD_MODES:
            raise FilterParamError(f"{name}: intensity_threshold_mode must be one of {THRESHOLD_MODES}, "
                                   f"got {self.intensity_threshold_mode!r}")
        if self.intensity_comparison not in COMPARISONS:
            raise FilterParamError(f"{name}: intensity_comparison must be one of {COMPARISONS}, got {self.intensity_comparison!r}")
        _check_number("intensity_threshold", self.intensity_threshold, allow_none=True, filt=name)
        _check_number("range_constant", self.range_constant, lo=0.0, allow_none=True, filt=name)
        _check_number("snow_reflectance", self.snow_reflectance, lo=0.0, filt=name)
        _check_number("incidence_cos", self.incidence_cos, lo=0.0, lo_open=True, filt=name)
        if float(self.incidence_cos) > 1.0:
            raise FilterParamError(f"{name}: incidence_cos must be in (0, 1], got {self.incidence_cos!r}")
        _check_number("snow_detection_range_m", self.snow_detection_range_m, lo=0.0, lo_open=True, filt=name)
        _check_number("ris_radius_m", self.ris_radius_m, lo=0.0, lo_open=True, filt=name)
        k = self.ris_min_neighbors
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise FilterParamError(f"{name}: ris_min_neighbors must be an integer >= 0, got {k!r}")
        if not isinstance(self.ris_count_self, (bool, np.bool_)):
            raise FilterParamError(f"{name}: ris_count_self must be True or False, got {self.ris_count_self!r}")
        if self.ris_radius_mode not in RIS_RADIUS_MODES:
            raise FilterParamError(f"{name}: ris_radius_mode must be one of {RIS_RADIUS_MODES}, got {self.ris_radius_mode!r}")
        _check_number("ris_radius_multiplier", self.ris_radius_multiplier, lo=0.0, filt=name)
        _check_number("azimuth_resolution_deg", self.azimuth_resolution_deg, lo=0.0, lo_open=True, allow_none=True, filt=name)

    def _azimuth_rad(self, scan) -> float:
        """Δθ in radians from the parameter or the scan's sensor profile."""
        deg = self.azimuth_resolution_deg
        if deg is None:
            if scan.profile is None:
                raise MissingInputError(
                    f"{self.card.name} needs scan.profile (for the azimuth resolution) or an explicit "
                    f"azimuth_resolution_deg, but scan {scan.source_id!r} has no profile")
            deg = scan.profile.azimuth_resolution_deg
        return math.radians(float(deg))

    def ris_radius(self, scan, index: np.ndarray):
        """RIS radius for the points ``index`` (M,): a float ("fixed") or (M,) float32 ("range"), metres."""
        if self.ris_radius_mode == "fixed":
            return float(self.ris_radius_m)
        xy = np.asarray(scan.xyz[index, :2], dtype=np.float64)  # (M, 2)
        rxy = np.sqrt((xy * xy).sum(1))  # (M,) horizontal range, as DROR scales its radius
        step = float(self.ris_radius_multiplier) * self._azimuth_rad(scan)
        return np.maximum(float(self.ris_radius_m), step * rxy).astype(np.float32)

    # ---- core -------------------------------------------------------------------------------
    def threshold(self, scan) -> np.ndarray:
        """I_th(r) (N,) float32 on the scan's intensity scale."""
        return lior_threshold(scan.range, scan, self.intensity_threshold_mode, self.intensity_threshold,
                              self.range_constant, self.snow_reflectance, self.incidence_cos)

    def _run(self, scan, threshold: np.ndarray | None = None, tree=None, r: np.ndarray | None = None):
        """(mask, score) for one scan; ``threshold`` overrides I_th, ``tree`` reuses a kd-tree over
        ``scan.xyz`` and ``r`` the scan's 3-D ranges (all three used by D-LIOR)."""
        pts = np.ascontiguousarray(scan.xyz, dtype=np.float32)  # (N, 3) float32
        r = scan.range if r is None else r  # (N,) float32, metres
        inten = scan.intensity  # (N,) float32
        if threshold is None:
            threshold = lior_threshold(r, scan, self.intensity_threshold_mode, self.intensity_threshold,
                                       self.range_constant, self.snow_reflectance, self.incidence_cos)
        th = threshold  # (N,) float32
        margin = th - inten  # (N,) float32, > 0 below the threshold
        below = margin > 0 if self.intensity_comparison == "lt" else margin >= 0
        in_range = r < np.float32(self.snow_detection_range_m)
        cand = np.flatnonzero(below & in_range)  # (M,) candidate indices
        mask = np.zeros(len(scan), dtype=bool)
        gated = in_range.copy()  # points whose score is the margin
        if len(cand):
            tree = build_tree(pts) if tree is None else tree
            saved = ris_restored(tree, pts, cand, self.ris_radius(scan, cand), self.ris_min_neighbors,
                                 self.ris_count_self)
            mask[cand[~saved]] = True
            gated[cand[saved]] = False
        floor = np.float32(-(intensity_max_of(scan) + 1.0))
        score = np.where(gated, np.maximum(margin, floor + np.float32(0.5)), floor).astype(np.float32)
        return mask, score

    def _predict_and_score(self, scan):
        return self._run(scan)
