"""LIORNet pseudo-labels (Algorithm 1 of Park & Shim, "LIORNet: Self-Supervised LiDAR Snow
Removal Framework", docs/sources.md#liornet), in numpy, one function per condition.

Algorithm 1 refines a set of snow candidates in sequence::

    preprocessing   drop p if range(p) > 71.235 m, or if p lies at/below the ground
    Cond1           snow candidate iff I_p <= I_thr (range-dependent threshold)
    Cond2           candidate back to "object" iff R_p != 0 (reflectivity)
    Cond3           candidate back to "object" iff p is a structural edge of the range map
    Cond4           candidate back to "object" iff >= n_thr neighbours within radius r

Each condition is its own function returning a boolean mask, and :func:`cascade` returns every
stage, so the refinement can be inspected and plotted (``snowbench pseudolabels``). No code of
the authors is public; every constant below is a decision, kept as a field of
:class:`PseudoLabelConfig`.

Decisions (reasons in full: docs/liornet.md#pseudo-label-decisions-algorithm-1)
-------------------------------------------------------------------------------

- ``range_limit_m`` = 71.235 m, the paper's constant (inherited from LIOR); its derivation is
  **unverified**: :func:`ground_hit_range_m` gives the one geometric reading that reproduces it
  (with an **unverified** mounting height), ``sensing_limit_m(profile)`` that form for any
  profile.
- ``ground_z_m``, ``ground_margin_m``: "height(p) <= LiDAR_H" read as "at or below the ground",
  ``z <= -H + 0.25 m`` with H the profile's ``mounting_height_m``.
- ``intensity_k_unit_m2``, ``intensity_floor_unit`` (Cond1 threshold): the range equation for
  a diffuse target gives ``I ~ rho * cos(theta) / r^2``, so the snow threshold falls as
  ``1/r^2``: ``I_thr(r) = max(k / r^2, floor)`` on the unit intensity scale. ``k`` =
  0.0469 * 126455 / 255 = 23.258 m^2 is the constant of the 4DenoiseNet LIOR re-implementation
  (``LIOR_infer.py``, docs/sources.md#4denoisenet; raw-255 units there), **unverified** against
  the LIOR paper. The floor of one raw count (1/255) keeps a candidate set at long range where
  ``k / r^2`` drops below the sensor's quantisation.

- ``reflectivity``: WADS and the VLP-32C report no calibrated reflectivity; ``"auto"`` uses
  ``scan.reflectivity`` where the scan has one, else the per-profile stand-in
  ``"intensity_r2"`` (``rho_hat = I_unit * (r / 1 m)^2``, zero exactly when the intensity is
  zero); ``"zero"`` disables Cond2, ``"scan"`` requires ``scan.reflectivity``; ``R_p != 0`` is
  tested as ``R_p > reflectivity_zero_tol`` (default 0).
- ``edge_*``: *structural* edges only (isolated snow returns are range discontinuities too):
  log-range image median-filtered over 3 x 5, log-range gradient > 0.1, and the point's own
  log range within 0.05 of the smoothed map.
- ``density_*``: at least 3 other points (exact duplicates excluded) in the whole cloud within
  ``max(0.1 m, 3 * r * azimuth_resolution_rad)`` (LIOR's RIS radius and k, DROR's multiplier).
- ``sparsity_k`` = 4: :func:`knn_mean_distance`, the ``dist_k(p_i)`` of Eq. 4.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from snowbench.errors import ConfigError, InputError

__all__ = [
    "PseudoLabelConfig",
    "PseudoLabels",
    "REFLECTIVITY_STANDIN",
    "STAGES",
    "ground_hit_range_m",
    "sensing_limit_m",
    "ground_z_of",
    "intensity_threshold",
    "reflectivity_standin",
    "preprocess_mask",
    "cond1_intensity",
    "cond2_reflectivity",
    "range_edges",
    "cond3_edge_points",
    "cond4_dense",
    "knn_mean_distance",
    "cascade",
]

#: Reflectivity stand-in chosen per sensor profile (neither WADS nor the VLP-32C has one).
REFLECTIVITY_STANDIN = {"wads64": "intensity_r2", "vlp32c": "intensity_r2"}
REFLECTIVITY_MODES = ("auto", "intensity_r2", "zero", "scan")

#: Cumulative stages of :func:`cascade`, in order.
STAGES = ("cond1", "cond2", "cond3", "cond4")

PAPER_RANGE_LIMIT_M = 71.235  # Algorithm 1 / Table model_compare


@dataclass(frozen=True)
class PseudoLabelConfig:
    """Every constant of Algorithm 1 (see the module docstring for the origin of each default).

    Units: metres, intensity on the unit scale ([0, 1] = raw / 255), log = natural log.
    ``ground_z_m`` None = ``-profile.mounting_height_m``. ``stages`` = how many conditions to
    apply (1..4), used by the cumulative ablation.
    """

    range_limit_m: float = PAPER_RANGE_LIMIT_M
    ground_z_m: float | None = None
    ground_margin_m: float = 0.25
    intensity_k_unit_m2: float = 0.0469 * 126455 / 255.0
    intensity_floor_unit: float = 1.0 / 255.0
    reflectivity: str = "auto"
    reflectivity_zero_tol: float = 0.0
    edge_window: tuple[int, int] = (3, 5)
    edge_log_jump: float = 0.1
    edge_consistency_log: float = 0.05
    density_beta: float = 3.0
    density_radius_min_m: float = 0.1
    density_n_thr: int = 3
    sparsity_k: int = 4
    stages: int = 4

    def __post_init__(self) -> None:
        if self.reflectivity not in REFLECTIVITY_MODES:
            raise ConfigError(f"pseudo-label reflectivity must be one of {REFLECTIVITY_MODES}, got {self.reflectivity!r}")
        if not 1 <= int(self.stages) <= 4:
            raise ConfigError(f"pseudo-label stages must be 1..4, got {self.stages!r}")
        for name in ("range_limit_m", "intensity_k_unit_m2", "density_radius_min_m", "edge_log_jump"):
            if not float(getattr(self, name)) > 0:
                raise ConfigError(f"pseudo-label {name} must be > 0, got {getattr(self, name)!r}")
        if int(self.density_n_thr) < 1 or int(self.sparsity_k) < 1:
            raise ConfigError("pseudo-label density_n_thr and sparsity_k must be >= 1")
        object.__setattr__(self, "edge_window", tuple(int(v) for v in self.edge_window))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["edge_window"] = list(self.edge_window)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> PseudoLabelConfig:
        known = {f for f in cls.__dataclass_fields__}
        bad = sorted(set(d) - known)
        if bad:
            raise ConfigError(f"unknown pseudo-label parameter(s) {bad}; known: {sorted(known)}")
        return cls(**d)

    def with_(self, **changes) -> PseudoLabelConfig:
        return replace(self, **changes)


# ---- constants from the sensor profile ------------------------------------------------------
def ground_hit_range_m(height_m: float, elevation_deg: float) -> float:
    """Range at which a beam at ``elevation_deg`` (< 0) from ``height_m`` meets flat ground.

    ``d = H / sin(|theta|)`` along the beam (3-D range); the horizontal distance is
    ``H / tan(|theta|)``. Returned: the horizontal form, which is what reproduces 71.235 m for
    H = 1.2434 m, theta = -1 deg (docs/liornet.md#pseudo-label-decisions-algorithm-1; **unverified**).
    """
    if elevation_deg >= 0:
        return float("inf")
    return float(height_m / np.tan(np.radians(-elevation_deg)))


def sensing_limit_m(profile, beam_deg: float = -1.0) -> float:
    """The geometric sensing limit of a profile: ground-hit distance of the beam nearest
    ``beam_deg`` from the profile's mounting height (LIOR's reading of 71.235 m; unverified)."""
    table = np.asarray(profile.elevation_table())
    theta = float(table[np.argmin(np.abs(table - beam_deg))])
    return ground_hit_range_m(profile.mounting_height_m, theta)


def ground_z_of(config: PseudoLabelConfig, profile) -> float:
    """Ground height in the sensor frame, metres (negative)."""
    if config.ground_z_m is not None:
        return float(config.ground_z_m)
    if profile is None:
        raise ConfigError("pseudo-labels need a sensor profile (mounting height) or an explicit ground_z_m")
    return -float(profile.mounting_height_m)


def intensity_threshold(r: np.ndarray, k_unit_m2: float, floor_unit: float) -> np.ndarray:
    """Cond1 threshold ``max(k / r^2, floor)`` on the unit intensity scale; ``r`` (N,) metres."""
    r = np.asarray(r, dtype=np.float64)
    with np.errstate(divide="ignore"):
        thr = k_unit_m2 / np.maximum(r, 1e-6) ** 2
    return np.maximum(thr, floor_unit).astype(np.float32)  # (N,) float32


def reflectivity_standin(scan, mode: str = "auto") -> np.ndarray:
    """The reflectivity channel of ``scan`` (N,) float32 under ``mode`` (see module docstring)."""
    if mode == "auto":
        name = scan.profile.name if scan.profile is not None else ""
        if scan.reflectivity is not None:
            mode = "scan"
        else:
            mode = REFLECTIVITY_STANDIN.get(name, "intensity_r2")
    if mode == "scan":
        if scan.reflectivity is None:
            raise InputError(f"scan {scan.source_id!r} has no reflectivity; use reflectivity='intensity_r2' or 'zero'")
        return np.asarray(scan.reflectivity, dtype=np.float32)
    if mode == "zero":
        return np.zeros(len(scan), dtype=np.float32)
    if mode == "intensity_r2":
        if scan.intensity is None:
            raise InputError(f"scan {scan.source_id!r} has no intensity; the intensity*r^2 reflectivity stand-in needs it")
        r = scan.range.astype(np.float64)
        return (scan.intensity_as("unit").astype(np.float64) * r * r).astype(np.float32)
    raise ConfigError(f"unknown reflectivity mode {mode!r}; use one of {REFLECTIVITY_MODES}")


# ---- the conditions -----------------------------------------------------------------------
def preprocess_mask(r: np.ndarray, z: np.ndarray, range_limit_m: float, ground_z_m: float,
                    ground_margin_m: float) -> np.ndarray:
    """(N,) bool: points that may be snow at all (within the sensing limit, above the ground)."""
    r = np.asarray(r)
    z = np.asarray(z)
    return (r <= range_limit_m) & (z > ground_z_m + ground_margin_m)


def cond1_intensity(intensity_unit: np.ndarray, r: np.ndarray, k_unit_m2: float,
                    floor_unit: float) -> np.ndarray:
    """Cond1: (N,) bool, ``I_p <= I_thr(r_p)``."""
    return np.asarray(intensity_unit) <= intensity_threshold(r, k_unit_m2, floor_unit)


def cond2_reflectivity(reflectivity: np.ndarray, zero_tol: float = 0.0) -> np.ndarray:
    """Cond2: (N,) bool, True where the reflectivity counts as zero (``R_p <= zero_tol``):
    such candidates stay snow, the others are reclassified as objects."""
    return np.asarray(reflectivity) <= zero_tol


def _median_wrap(img: np.ndarray, window: tuple[int, int]) -> np.ndarray:
    """Median filter: columns wrap around (azimuth is circular), rows repeat the border."""
    from scipy.ndimage import median_filter

    wr, wc = window
    pr, pc = wr // 2, wc // 2
    padded = np.pad(img, ((0, 0), (pc, pc)), mode="wrap")
    padded = np.pad(padded, ((pr, pr), (0, 0)), mode="edge")
    out = median_filter(padded, size=(wr, wc), mode="nearest")
    return out[pr:pr + img.shape[0], pc:pc + img.shape[1]]


def range_edges(range_img: np.ndarray, valid: np.ndarray, *, window=(3, 5), log_jump: float = 0.1,
                consistency_log: float = 0.05, fill_range_m: float = 200.0) -> np.ndarray:
    """Cond3 on a range image: (H, W) bool, pixels on a structural edge of the range map.

    ``range_img`` (H, W) metres, ``valid`` (H, W) bool. The map is median-filtered first because
    isolated snow returns are range discontinuities too, and the pixel must agree with the
    filtered map so that it belongs to the surface that has the edge (module docstring).
    """
    rng = np.where(valid, np.maximum(range_img, 1e-3), fill_range_m).astype(np.float64)  # (H, W)
    logr = np.log(rng)
    smooth = _median_wrap(logr, window)  # (H, W)
    gx = 0.5 * np.abs(np.roll(smooth, -1, axis=1) - np.roll(smooth, 1, axis=1))
    up = np.vstack([smooth[:1], smooth[:-1]])
    down = np.vstack([smooth[1:], smooth[-1:]])
    gy = 0.5 * np.abs(down - up)
    strength = np.maximum(gx, gy)
    on_surface = np.abs(logr - smooth) < consistency_log
    return valid & on_surface & (strength > log_jump)


def cond3_edge_points(projection, r: np.ndarray, config: PseudoLabelConfig,
                      fill_range_m: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    """Cond3 per point: ``(edge_pixels (H, W) bool, edge_points (N,) bool)``.

    A collided point (one that lost its pixel to a nearer point) is an edge point only when its
    own range also agrees with the pixel's smoothed surface; here we give it the pixel's
    decision, as every other per-pixel decision is handed back (lisnownet issue #11, docs/sources.md#evaluation-protocols).
    """
    rimg = projection.image(np.asarray(r, dtype=np.float32), fill=0.0)  # (H, W)
    edges = range_edges(rimg, projection.valid(), window=config.edge_window,
                        log_jump=config.edge_log_jump, consistency_log=config.edge_consistency_log,
                        fill_range_m=fill_range_m)
    return edges, projection.back_project(edges).astype(bool)


def _neighbour_table(xyz: np.ndarray, query_idx: np.ndarray, k: int):
    """Distances (M, k) to the k nearest *other* points (distance > 0) of the queried points."""
    from scipy.spatial import cKDTree

    pts = np.ascontiguousarray(xyz, dtype=np.float64)  # (N, 3)
    tree = cKDTree(pts)
    # Ask for extra neighbours so that exact duplicates (distance 0) can be dropped.
    kk = min(len(pts), k + 1 + 8)
    d, _ = tree.query(pts[query_idx], k=kk, workers=-1)
    d = np.asarray(d, dtype=np.float64).reshape(len(query_idx), kk)  # (M, kk)
    d = np.where(d > 1e-9, d, np.inf)  # self and duplicates
    d.sort(axis=1)
    if d.shape[1] < k:
        d = np.pad(d, ((0, 0), (0, k - d.shape[1])), constant_values=np.inf)
    return d[:, :k]


def cond4_dense(xyz: np.ndarray, query: np.ndarray, r: np.ndarray, *, beta: float = 3.0,
                radius_min_m: float = 0.1, n_thr: int = 3,
                azimuth_resolution_rad: float = np.radians(0.2)) -> np.ndarray:
    """Cond4: (N,) bool, True for queried points with at least ``n_thr`` other points (the
    whole cloud counts) within ``max(radius_min, beta * r * azimuth_resolution)``.

    ``query`` (N,) bool selects which points to test (the remaining candidates); others are
    False. Exact duplicates are not counted as neighbours.
    """
    query = np.asarray(query, dtype=bool)
    out = np.zeros(len(query), dtype=bool)
    idx = np.flatnonzero(query)
    if idx.size == 0:
        return out
    d = _neighbour_table(xyz, idx, int(n_thr))  # (M, n_thr)
    radius = np.maximum(radius_min_m, beta * np.asarray(r, dtype=np.float64)[idx] * azimuth_resolution_rad)
    out[idx] = d[:, int(n_thr) - 1] <= radius
    return out


def knn_mean_distance(xyz: np.ndarray, query: np.ndarray, k: int = 4) -> np.ndarray:
    """(N,) float32: mean distance to the k nearest other points for queried points, NaN elsewhere."""
    query = np.asarray(query, dtype=bool)
    out = np.full(len(query), np.nan, dtype=np.float32)
    idx = np.flatnonzero(query)
    if idx.size:
        d = _neighbour_table(xyz, idx, int(k))
        d = np.where(np.isfinite(d), d, np.nan)
        with np.errstate(invalid="ignore"):
            out[idx] = np.nanmean(d, axis=1)
    return out


@dataclass
class PseudoLabels:
    """Every stage of Algorithm 1 for one scan; all masks (N,) bool unless noted.

    ``stage[k]`` is the snow set after Cond1..Condk (cumulative); ``final`` the last stage
    applied. ``edge`` / ``dense`` are the raw Cond3 / Cond4 decisions, ``intensity_thr`` the
    Cond1 threshold (N,) float32, ``dist_k`` the mean kNN distance of the Cond1 candidates
    (NaN elsewhere), ``edge_pixels`` the (H, W) Cond3 map.
    """

    eligible: np.ndarray
    stage: dict = field(default_factory=dict)
    final: np.ndarray | None = None
    edge: np.ndarray | None = None
    dense: np.ndarray | None = None
    intensity_thr: np.ndarray | None = None
    reflectivity: np.ndarray | None = None
    dist_k: np.ndarray | None = None
    edge_pixels: np.ndarray | None = None
    ground_z_m: float = 0.0

    def counts(self) -> dict:
        out = {"points": int(self.eligible.size), "eligible": int(self.eligible.sum())}
        for k, v in self.stage.items():
            out[k] = int(v.sum())
        return out


def cascade(scan, config: PseudoLabelConfig | None = None, projection=None) -> PseudoLabels:
    """Run Algorithm 1 on ``scan``; returns every stage (see :class:`PseudoLabels`)."""
    from snowbench.projection import project_scan

    cfg = config or PseudoLabelConfig()
    if scan.intensity is None:
        raise InputError(f"scan {scan.source_id!r} has no intensity; LIORNet pseudo-labels need it")
    xyz = np.asarray(scan.xyz)  # (N, 3) float32
    r = scan.range  # (N,) float32
    inten = scan.intensity_as("unit")  # (N,) float32
    gz = ground_z_of(cfg, scan.profile)
    eligible = preprocess_mask(r, xyz[:, 2], cfg.range_limit_m, gz, cfg.ground_margin_m)
    thr = intensity_threshold(r, cfg.intensity_k_unit_m2, cfg.intensity_floor_unit)
    s1 = eligible & (inten <= thr)
    refl = reflectivity_standin(scan, cfg.reflectivity)
    stage = {"cond1": s1}
    cur = s1
    edge = dense = edge_px = None
    if cfg.stages >= 2:
        cur = cur & cond2_reflectivity(refl, cfg.reflectivity_zero_tol)
        stage["cond2"] = cur
    if cfg.stages >= 3:
        proj = projection if projection is not None else project_scan(scan)
        fill = float(scan.profile.max_range_m) if scan.profile is not None else 200.0
        edge_px, edge = cond3_edge_points(proj, r, cfg, fill_range_m=fill)
        cur = cur & ~edge
        stage["cond3"] = cur
    if cfg.stages >= 4:
        az = scan.profile.azimuth_resolution_rad if scan.profile is not None else np.radians(0.2)
        dense = cond4_dense(xyz, cur, r, beta=cfg.density_beta, radius_min_m=cfg.density_radius_min_m,
                            n_thr=cfg.density_n_thr, azimuth_resolution_rad=az)
        cur = cur & ~dense
        stage["cond4"] = cur
    dist_k = knn_mean_distance(xyz, s1, cfg.sparsity_k)
    return PseudoLabels(eligible=eligible, stage=stage, final=cur, edge=edge, dense=dense,
                        intensity_thr=thr, reflectivity=refl, dist_k=dist_k, edge_pixels=edge_px,
                        ground_z_m=gz)
