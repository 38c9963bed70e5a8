"""D-LIOR — Dynamic Low-Intensity Outlier Removal (a documented design).

Paper: "D-LIOR", a dynamic LIOR by the LIOR / LIORNet authors (2025), cited by the LIORNet
paper (``dlior2025``): it replaces LIOR's fixed intensity threshold by one "estimated
adaptively via regression" of intensity against range over sampled snow points, updated
from frame to frame, with "reclassification and parallelization"; reported on WADS at
P 0.918, R 0.875, 115.6 ms (LIORNet paper; docs/sources.md#d-lior). Official code: none public (none found).
The exact regression, sampling and update rule of the paper are **unverified**: everything
below is this project's design, chosen to fit that description, deterministic, and stated
exactly so that it can be compared with the paper once its details are known.

Model
-----
Per frame (3-D range r in metres, intensity I on the scan's scale, ε = one intensity quantum:
1 on raw 0–255 scans, 1/255 on unit scans):

1. **Cap and pool.** LIOR's physics threshold ``cap(r) = C · ρ · cosθ / r²`` (constants as in
   :mod:`snowbench.filters.lior`, 4DenoiseNet's 0.0469 · 126455 on the raw scale) bounds the
   intensity a snow particle can return. The *pool* is the points with ``r < R_det`` and
   ``I < cap(r)``.
2. **Confident snow samples.** A deterministic, order-independent 1-in-``sample_stride`` subset
   of the pool (a hash of each point's float32 coordinates) is tested for isolation: a sample is
   confident snow when its nearest other point is at least ``max(R, κ · r · Δθ)`` away
   (Δθ = the sensor's azimuth step, κ = ``sample_isolation_factor``). The range-scaled term is
   there because a spinning LiDAR's own point spacing grows as r · Δθ: far structure points
   are sparse but still have a neighbour near r · Δθ, while a flake is isolated by many
   spacings.
3. **Robust regression.** With x = ln r and y = ln(I + ε), the samples are put in
   ``n_range_bins`` log-spaced range bins between ``fit_min_range_m`` and R_det; each bin with
   at least ``min_bin_samples`` samples gives its ``quantile``-quantile of y. A weighted least
   squares line y = a + b·x through those bin quantiles (weights = bin counts) models the upper
   envelope of snow intensity, I_snow(r) + ε ≈ exp(a) · r^b — the range equation's power law,
   fitted in log–log space. Binned quantiles make the fit robust to the minority of structure
   points left in the sample; the slope is clamped to [``slope_min``, ``slope_max``] =
   [−4, 0] because a particle's return cannot brighten with range (the range equation gives
   −2); with a clamped slope the intercept is refitted as the weighted mean of y − b·x.
   Frames with fewer than ``min_samples`` confident samples do not update the model.
4. **Smoothing across frames.** (a, b) are smoothed exponentially: ``θ ← (1 − λ) θ + λ θ_frame``
   with λ = ``smoothing``; the first fitted frame of a sequence initialises θ. The state
   (``fit_intercept_``, ``fit_slope_``, ``frames_fitted_``) is cleared by ``reset()``, which the
   runner calls at every new sequence.
5. **Dynamic threshold and reclassification.** ``T(r) = min(γ · exp(a + b · ln r) − ε, cap(r))``
   with headroom γ = ``headroom``; the frame's points are re-classified with T by LIOR's own
   rule (candidate iff ``I < T(r)`` and ``r < R_det``; RIS restores candidates with >= k points
   within R_i, the point itself counted). R_i = max(R, β · r_xy · Δθ) (LIOR's ``"range"`` RIS
   mode, β = 3 as DROR's multiplier) because with a fixed R = 0.1 m RIS cannot restore anything
   where the sensor's own spacing exceeds R (beyond ~28 m at 0.2°), so any threshold raised by
   the fit would strip far low-intensity structure (``ris_radius_mode="fixed"`` restores the
   paper's RIS). Until a sequence has a fit, T is LIOR's fixed sensor
   threshold (2 raw / 2/255 unit). With ``use_current_frame=True`` (default) the frame's own
   fit enters θ before it is classified (the "reclassification" reading); ``False`` classifies
   each frame with the state of the previous frames only (strictly causal).

Why this model: the range-equation power law is the physics LIOR already relies on; fitting
its two parameters in log–log space by binned quantiles is linear, cheap, deterministic and
robust; exponential smoothing gives the "updated frame to frame" behaviour without storing
past frames; the cap keeps the threshold physical when a fit is poor. κ = 5 and the
range-scaled RIS default were chosen with labelled wads-mini frames (and cadc-mini point
counts); the card declares them as seen data (``DLIOR_DEFAULTS_SEEN``), so runs on those
frames mark D-LIOR rows in-sample. History and measurements (sample purity, where the fit
settles, fixed vs range-scaled RIS): docs/classical-lior.md#d-lior-2025-regression-details-unverified-this-is-the-projects-design.

State and determinism: the same frames in the same order after ``reset()`` give identical
masks. A scan processed twice in a row (e.g. ``predict_snow`` then ``score_snow`` on the same
frame) updates the state once: the second call reuses that frame's threshold.
"""

from __future__ import annotations

import math
import zlib

import numpy as np

from snowbench.base import FilterCard, FilterParamError
from snowbench.seen import (
    WADS_MINI_ALL,
    WADS_MINI_FINGERPRINT,
    SeenData,
    defaults_in_use,
    wads_frames,
)

from ._neighbors import build_tree, knn
from .lior import (
    LIOR,
    SNOW_DETECTION_RANGE_M,
    SNOW_REFLECTANCE_4DENOISENET,
    _check_number,
    intensity_max_of,
    lior_threshold,
)

__all__ = ["DLIOR", "fit_envelope", "coordinate_sample", "DLIOR_DEFAULTS_SEEN"]

# Defaults justified with wads-mini / cadc-mini data (docs/classical-lior.md): (param, default, record).
# A record applies only while its parameter keeps that default.
_CADC_MINI = tuple(f"2019_02_27/0009/{i:010d}" for i in range(7))
DLIOR_DEFAULTS_SEEN = (
    ("sample_isolation_factor", 5.0,
     SeenData("wads", wads_frames("36", 42223, 42223), "labels", "tuned",
              "sample_isolation_factor κ = 5: the confident-snow sample is ~87 % snow (label 110) on this frame")),
    ("ris_radius_mode", "range",
     SeenData("wads", WADS_MINI_ALL, "labels", "selected",
              "ris_radius_mode='range' default (card v2) chosen over 'fixed' by pooled precision on these "
              "12 frames (0.901 vs 0.795)", WADS_MINI_FINGERPRINT)),
    ("ris_radius_mode", "range",
     SeenData("cadc", _CADC_MINI, "points", "selected",
              "ris_radius_mode='range' default: flagged-point counts and ranges on cadc-mini compared with "
              "'fixed' (~1,700 vs ~7,900 points per frame; no labels)")),
    ("ris_radius_multiplier", 3.0,
     SeenData("wads", WADS_MINI_ALL, "labels", "validated",
              "ris_radius_multiplier β = 3 (DROR's published value) kept; β = 2 was also scored (P 0.855)",
              WADS_MINI_FINGERPRINT)),
)


def coordinate_sample(pts: np.ndarray, stride: int) -> np.ndarray:
    """Deterministic 1-in-``stride`` selection (N,) bool from a hash of the float32 coordinates,
    so the selection does not depend on point order."""
    if stride <= 1:
        return np.ones(len(pts), dtype=bool)
    b = np.ascontiguousarray(pts, dtype=np.float32).view(np.uint32)  # (N, 3) uint32 bit patterns
    h = b[:, 0] * np.uint32(0x9E3779B1) ^ b[:, 1] * np.uint32(0x85EBCA77) ^ b[:, 2] * np.uint32(0xC2B2AE3D)
    h ^= h >> np.uint32(15)  # mix high bits into the low ones used by the modulo
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    return (h % np.uint32(stride)) == 0


def fit_envelope(r: np.ndarray, inten: np.ndarray, eps: float, edges: np.ndarray, quantile: float,
                 min_bin_samples: int, slope_min: float, slope_max: float):
    """Fit y = a + b·ln r through per-bin ``quantile`` quantiles of y = ln(I + eps).

    ``r``, ``inten`` (M,) are the confident samples, ``edges`` (B+1,) ascending range-bin edges in
    metres. Returns ``(a, b)`` or ``None`` when no bin has enough samples.
    """
    x = np.log(np.asarray(r, dtype=np.float64))  # (M,)
    y = np.log(np.asarray(inten, dtype=np.float64) + eps)  # (M,)
    b_idx = np.searchsorted(np.log(edges), x, side="right") - 1  # (M,) bin of each sample
    keep = (b_idx >= 0) & (b_idx < len(edges) - 1)
    b_idx, y = b_idx[keep], y[keep]
    order = np.argsort(b_idx, kind="stable")
    b_sorted, y_sorted = b_idx[order], y[order]
    bins, starts, counts = np.unique(b_sorted, return_index=True, return_counts=True)
    xs, qs, ws = [], [], []
    for bi, s, c in zip(bins, starts, counts, strict=True):  # at most n_range_bins iterations
        if c < min_bin_samples:
            continue
        xs.append(0.5 * (math.log(edges[bi]) + math.log(edges[bi + 1])))  # geometric bin centre
        qs.append(float(np.quantile(y_sorted[s:s + c], quantile)))
        ws.append(float(c))
    if not xs:
        return None
    xs, qs, ws = np.array(xs), np.array(qs), np.array(ws)
    xm, ym = np.average(xs, weights=ws), np.average(qs, weights=ws)
    sxx = float(np.sum(ws * (xs - xm) ** 2))
    slope = float(np.sum(ws * (xs - xm) * (qs - ym)) / sxx) if sxx > 0 else 0.0
    slope = min(max(slope, slope_min), slope_max)
    intercept = float(ym - slope * xm)  # weighted LS intercept for the (possibly clamped) slope
    return intercept, slope


class DLIOR(LIOR):
    """Dynamic LIOR (2025): a range-dependent intensity threshold fitted by regression and
    smoothed across the frames of a sequence (design documented in the module docstring).

    Parameters
    ----------
    snow_detection_range_m, ris_radius_m, ris_min_neighbors, ris_count_self, intensity_comparison
        As in :class:`~snowbench.filters.lior.LIOR` (defaults 71.235 m, 0.1 m, 3, True, "lt").
    ris_radius_mode, ris_radius_multiplier
        As in LIOR, but the default here is ``"range"`` (R_i = max(0.1 m, 3 · r_xy · Δθ)), see
        the module docstring.
    range_constant, snow_reflectance, incidence_cos
        Constants of the physics cap(r) (defaults: from the sensor scale, 0.0469, 1; see LIOR).
    intensity_threshold : float or None
        Threshold used until the sequence has a fit, scan intensity units. ``None`` = from the
        sensor: 2 raw / 2/255 unit (LIOR's fixed default).
    azimuth_resolution_deg : float or None
        Δθ of the sample isolation test and of the range-scaled RIS radius, degrees. ``None`` =
        ``scan.profile.azimuth_resolution_deg`` (0.2° for WADS and VLP-32C); without a profile
        the filter refuses to run.
    sample_isolation_factor : float
        κ, unitless (default 5, tuned on the labels of wads-mini 042223: the sample is ~87 % snow there).
    sample_stride : int
        Use 1 in ``sample_stride`` pool points as samples (default 4, design: speed).
    n_range_bins : int
        Log-spaced range bins of the fit (default 8, design).
    fit_min_range_m : float
        Lower edge of the first bin, metres (default 1.0, design; closer samples are ignored).
    quantile : float
        Quantile of ln(I + ε) per bin, in (0, 1) (default 0.9, design: upper envelope).
    min_bin_samples : int
        Samples a bin needs to enter the fit (default 5, design).
    min_samples : int
        Confident samples a frame needs to update the model (default 30, design).
    slope_min, slope_max : float
        Bounds of the log–log slope b (defaults −4 and 0, design; the range equation gives −2).
    headroom : float
        γ >= 1, multiplies the fitted envelope exp(a)·r^b (default 1.5, design).
    smoothing : float
        λ in (0, 1], weight of the newest frame's fit (default 0.5, design).
    epsilon : float or None
        ε, scan intensity units; ``None`` = one quantum (1 raw, 1/255 unit).
    use_current_frame : bool
        Fit the frame before classifying it (default True) or classify with past frames only.
    """

    card = FilterCard(
        name="dlior",
        title="D-LIOR",
        citation="D-LIOR: dynamic LIOR (2025), cited as dlior2025 in the LIORNet paper; regression details unverified",
        code="no official code; this project's documented design",
        inputs=("intensity",),
        family="classical",
        notes="log-log binned-quantile fit of snow intensity vs range, EMA across frames, reset per sequence; range-scaled RIS",
        seen_data=tuple(r for _, _, r in DLIOR_DEFAULTS_SEEN),
        version="2",  # v2: range-scaled RIS radius by default
    )

    def seen_data(self) -> tuple:
        """The card's records whose parameter keeps its default (see ``DLIOR_DEFAULTS_SEEN``)."""
        return defaults_in_use(self, DLIOR_DEFAULTS_SEEN)

    def __init__(self, snow_detection_range_m: float = SNOW_DETECTION_RANGE_M, ris_radius_m: float = 0.1,
                 ris_min_neighbors: int = 3, ris_count_self: bool = True, ris_radius_mode: str = "range",
                 ris_radius_multiplier: float = 3.0, intensity_comparison: str = "lt",
                 range_constant: float | None = None, snow_reflectance: float = SNOW_REFLECTANCE_4DENOISENET,
                 incidence_cos: float = 1.0, intensity_threshold: float | None = None,
                 azimuth_resolution_deg: float | None = None, sample_isolation_factor: float = 5.0,
                 sample_stride: int = 4, n_range_bins: int = 8, fit_min_range_m: float = 1.0,
                 quantile: float = 0.9, min_bin_samples: int = 5, min_samples: int = 30,
                 slope_min: float = -4.0, slope_max: float = 0.0, headroom: float = 1.5,
                 smoothing: float = 0.5, epsilon: float | None = None, use_current_frame: bool = True) -> None:
        self.snow_detection_range_m = snow_detection_range_m
        self.ris_radius_m = ris_radius_m
        self.ris_min_neighbors = ris_min_neighbors
        self.ris_count_self = ris_count_self
        self.ris_radius_mode = ris_radius_mode
        self.ris_radius_multiplier = ris_radius_multiplier
        self.intensity_comparison = intensity_comparison
        self.range_constant = range_constant
        self.snow_reflectance = snow_reflectance
        self.incidence_cos = incidence_cos
        self.intensity_threshold = intensity_threshold
        self.azimuth_resolution_deg = azimuth_resolution_deg
        self.sample_isolation_factor = sample_isolation_factor
        self.sample_stride = sample_stride
        self.n_range_bins = n_range_bins
        self.fit_min_range_m = fit_min_range_m
        self.quantile = quantile
        self.min_bin_samples = min_bin_samples
        self.min_samples = min_samples
        self.slope_min = slope_min
        self.slope_max = slope_max
        self.headroom = headroom
        self.smoothing = smoothing
        self.epsilon = epsilon
        self.use_current_frame = use_current_frame

    # LIOR's threshold-mode parameter does not exist here: the fixed form is the fallback and
    # the physics form the cap.
    intensity_threshold_mode = "fixed"

    def validate_params(self) -> None:
        name = "dlior"
        super().validate_params()
        _check_number("sample_isolation_factor", self.sample_isolation_factor, lo=0.0, filt=name)
        _check_number("fit_min_range_m", self.fit_min_range_m, lo=0.0, lo_open=True, filt=name)
        if float(self.fit_min_range_m) >= float(self.snow_detection_range_m):
            raise FilterParamError(f"{name}: fit_min_range_m must be < snow_detection_range_m, got {self.fit_min_range_m!r}")
        for pname, lo in (("sample_stride", 1), ("n_range_bins", 1), ("min_bin_samples", 1), ("min_samples", 1)):
            v = getattr(self, pname)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise FilterParamError(f"{name}: {pname} must be an integer >= {lo}, got {v!r}")
        _check_number("quantile", self.quantile, lo=0.0, lo_open=True, filt=name)
        if float(self.quantile) >= 1.0:
            raise FilterParamError(f"{name}: quantile must be in (0, 1), got {self.quantile!r}")
        _check_number("slope_min", self.slope_min, filt=name)
        _check_number("slope_max", self.slope_max, filt=name)
        if float(self.slope_min) > float(self.slope_max):
            raise FilterParamError(f"{name}: slope_min must be <= slope_max, got {self.slope_min!r} > {self.slope_max!r}")
        _check_number("headroom", self.headroom, lo=1.0, filt=name)
        _check_number("smoothing", self.smoothing, lo=0.0, lo_open=True, filt=name)
        if float(self.smoothing) > 1.0:
            raise FilterParamError(f"{name}: smoothing must be in (0, 1], got {self.smoothing!r}")
        _check_number("epsilon", self.epsilon, lo=0.0, lo_open=True, allow_none=True, filt=name)
        if not isinstance(self.use_current_frame, (bool, np.bool_)):
            raise FilterParamError(f"{name}: use_current_frame must be True or False, got {self.use_current_frame!r}")

    # ---- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the fitted threshold (called by the runner at every new sequence)."""
        self.fit_intercept_ = None
        self.fit_slope_ = None
        self.frames_fitted_ = 0
        self.last_frame_key_ = None
        self.last_frame_state_ = None

    def _state(self):
        a = getattr(self, "fit_intercept_", None)
        return None if a is None else (a, self.fit_slope_)

    # ---- helpers ----------------------------------------------------------------------------
    def _eps(self, scan) -> float:
        return intensity_max_of(scan) / 255.0 if self.epsilon is None else float(self.epsilon)

    def cap(self, scan, r=None) -> np.ndarray:
        """The physics cap(r) (N,) float32 on the scan's intensity scale."""
        return lior_threshold(scan.range if r is None else r, scan, "physics", None, self.range_constant, self.snow_reflectance,
                              self.incidence_cos)

    def dynamic_threshold(self, scan, state=None, r=None, cap=None) -> np.ndarray:
        """T(r) (N,) float32 for the scan's points from ``state`` = (a, b) (default: the current
        state; LIOR's fixed sensor threshold when there is none)."""
        state = self._state() if state is None else state
        r = scan.range if r is None else r  # (N,) float32
        if state is None:
            return lior_threshold(r, scan, "fixed", self.intensity_threshold, None, 0.0, 1.0)
        a, b = state
        cap = self.cap(scan, r) if cap is None else cap  # (N,) float32
        if b == 0.0:  # flat envelope (the usual WADS case): no per-point exp/log needed
            env = np.float32(float(self.headroom) * math.exp(a) - self._eps(scan))
            return np.minimum(cap, env)
        rr = np.maximum(r.astype(np.float64), 1e-3)  # (N,) float64, clamp avoids log(0)
        env = float(self.headroom) * np.exp(a + b * np.log(rr)) - self._eps(scan)  # (N,) float64
        return np.minimum(env, cap.astype(np.float64)).astype(np.float32)

    def threshold(self, scan) -> np.ndarray:
        """The threshold the current state gives for ``scan`` (see :meth:`dynamic_threshold`)."""
        return self.dynamic_threshold(scan)

    def frame_fit(self, scan, tree=None, r=None, cap=None):
        """This frame's own (a, b) fit, or ``None`` when it has too few confident samples."""
        pts = np.ascontiguousarray(scan.xyz, dtype=np.float32)  # (N, 3) float32
        r = scan.range if r is None else r  # (N,) float32
        cap = self.cap(scan, r) if cap is None else cap  # (N,) float32
        inten = scan.intensity
        rdet = float(self.snow_detection_range_m)
        pool = (r < np.float32(rdet)) & (inten < cap)
        idx = np.flatnonzero(pool)  # pool indices
        idx = idx[coordinate_sample(pts[idx], int(self.sample_stride))]  # (S,) sample indices
        if len(idx) < int(self.min_samples):
            return None
        if tree is None:
            tree = build_tree(pts)
        dtheta = self._azimuth_rad(scan)
        need = np.maximum(np.float32(self.ris_radius_m),
                          np.float32(self.sample_isolation_factor * dtheta) * r[idx])  # (S,) metres
        bound = float(need.max()) * 1.001 + 1e-6  # prunes only; missing = farther than any need
        d = knn(tree, 2, distance_upper_bound=bound, query=pts[idx])[:, 1]  # (S,) nearest other point
        conf = idx[d >= need]
        if len(conf) < int(self.min_samples):
            return None
        edges = np.geomspace(float(self.fit_min_range_m), rdet, int(self.n_range_bins) + 1)
        return fit_envelope(r[conf], inten[conf], self._eps(scan), edges, float(self.quantile),
                            int(self.min_bin_samples), float(self.slope_min), float(self.slope_max))

    def _update(self, fit) -> None:
        if fit is None:
            return
        prev = self._state()
        if prev is None:
            a, b = fit
        else:
            lam = float(self.smoothing)
            a = (1.0 - lam) * prev[0] + lam * fit[0]
            b = (1.0 - lam) * prev[1] + lam * fit[1]
        self.fit_intercept_, self.fit_slope_ = float(a), float(b)
        self.frames_fitted_ = int(getattr(self, "frames_fitted_", 0)) + 1

    @staticmethod
    def _frame_key(scan):
        # crc32 reads the arrays' buffers directly (no copy)
        return (scan.source_id, len(scan), zlib.crc32(np.ascontiguousarray(scan.xyz)),
                zlib.crc32(np.ascontiguousarray(scan.intensity)))

    # ---- prediction -------------------------------------------------------------------------
    def _run(self, scan, threshold=None, tree=None):
        if not hasattr(self, "frames_fitted_"):
            self.reset()
        tree = build_tree(np.ascontiguousarray(scan.xyz, dtype=np.float32)) if tree is None else tree
        r = scan.range  # (N,) float32, computed once per frame
        cap = self.cap(scan, r)  # (N,) float32
        key = self._frame_key(scan)
        if key == self.last_frame_key_:  # same frame again: no second update
            state = self.last_frame_state_
        else:
            if self.use_current_frame:
                self._update(self.frame_fit(scan, tree, r, cap))
                state = self._state()
            else:
                state = self._state()
                self._update(self.frame_fit(scan, tree, r, cap))
            self.last_frame_key_, self.last_frame_state_ = key, state
        th = self.dynamic_threshold(scan, state, r, cap) if state is not None else \
            lior_threshold(r, scan, "fixed", self.intensity_threshold, None, 0.0, 1.0)  # (N,) float32
        return super()._run(scan, threshold=th, tree=tree, r=r)
