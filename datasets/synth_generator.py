"""The synthetic snowfall generator: constants (:class:`SynthConfig`) and ray-cast points.

The scans it makes are built by :mod:`snowbench.datasets.synth_scan` and served by the
datasets of :mod:`snowbench.datasets.synthetic` (the built-in default of ``snowbench run``).

A procedural street (``synth_scene``) is ray-cast with a sensor profile's ring table, azimuth
step and mounting height; falling snow (``synth_snow``) is a Poisson field of flakes sized by a
published particle size distribution for the snowfall rate, thinned exactly to the detectable
ones; the strongest (and, for WADS, the last) echo is reported, with range-compensated
intensity and quantised range. Ground truth is exact: every point knows whether its echo came
from a flake (110) or a surface. Each :class:`SynthConfig` field says where its value comes
from; the TUNED ones were fitted to the label statistics of the 12 wads-mini frames (declared as
``GENERATOR_CALIBRATION`` seen data).

Physics, constants table and their origin: docs/synthetic.md#generator-model-physics-and-constants.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from snowbench.errors import ConfigError
from snowbench.sensors import PROFILES, WADS64, SensorProfile

from .synth_scene import SEMANTIC, cast_rays, make_street_scene
from .synth_snow import MIN_SNOWFALL_MMH, BeamModel, SnowSampler, snow_psd

__all__ = ["SynthConfig", "CONFIGS", "generate_points", "scan_seed", "DEFAULT_SNOWFALL_MMH", "SNOW_ID",
           "ACCUMULATED_SNOW_ID", "GENERATOR_VERSION", "MIN_SNOWFALL_MMH"]

SNOW_ID = SEMANTIC["snow"]
ACCUMULATED_SNOW_ID = SEMANTIC["accumulated-snow"]
DEFAULT_SNOWFALL_MMH = 1.0  # moderate snowfall (about 1 cm/h of fresh snow)
# Bumped whenever the generator's output for a given seed changes (scene, physics, constants);
# recorded in every written set so a stale cache is regenerated instead of silently reused.
GENERATOR_VERSION = 3


@dataclass(frozen=True)
class SynthConfig:
    """Generator constants. Each says where its ``wads-like`` value comes from:
    *paper* / *data sheet* / *measured* (on wads-mini) / *estimate* (order of magnitude,
    **unverified**) / **TUNED** (chosen within a physically plausible range so that the
    generated statistics match real WADS; ``benchmarks/synth_stats.py``)."""

    name: str = "wads-like"
    psd_model: str = "gunn-marshall"          # paper: Gunn & Marshall 1958 (see synth_snow.snow_psd)
    flake_density_g_cm3: float = 0.1          # estimate: dry aggregates 0.05-0.2 g/cm^3
    # Lambertian-equivalent backscatter reflectance of one flake. Bounds: 2*pi/S = 0.25 for an
    # ice lidar ratio S ~ 25 sr; 0.8-0.9 for a snow surface at 905 nm. TUNED to 0.18 (with
    # p_threshold it sets the snow fraction and how often a flake out-shines a surface).
    rho_particle: float = 0.18
    # Beam: ~12 mm exit beam, 3 x 1.5 mrad divergence (data sheet of the Velodyne VLP-16 /
    # VLP-32C; used for the WADS sensor too, whose divergence is unpublished - unverified).
    exit_radius_m: float = 0.006
    divergence_h_rad: float = 3.0e-3
    divergence_v_rad: float = 1.5e-3
    # Receiver overlap O(r) = 1 - exp(-(r / overlap_m)^overlap_power). TUNED (6 m, power 4):
    # real WADS has almost no snow below 3 m (33 of 8886 snow points in frame 042223), so the
    # near-range suppression of a biaxial receiver must be strong out to a few metres.
    overlap_m: float = 6.0
    overlap_power: float = 4.0
    # Detection threshold, normalised power (rho cos / r^2 units). A data-sheet floor is
    # 0.1 / 200^2 = 2.5e-6 (10 % target at 200 m). TUNED to 1e-5 (a 10 % target is then
    # detected to 100 m at normal incidence; sets the far edge of the snow, 95th pct ~11.5 m).
    p_threshold: float = 1e-5
    # Angular law rho * cos(i)^m (m = 1: Lambertian, as the plain range equation). TUNED to 0.5:
    # WADS accumulated-snow intensity falls only from ~11 (5-8 m) to ~6 (18-25 m) while cos(i)
    # drops 3.3x (snow scatters forward, rough ground).
    incidence_exponent: float = 0.5
    q_ext: float = 2.0                        # physics: large-particle extinction efficiency
    # Reported intensity I = G rho_eff T (r_ref / r)^(2 - c). c = 2 (fully range-compensated
    # "calibrated reflectivity"; estimate: WADS building intensity varies only ~2x from 10 to
    # 70 m). G TUNED to the WADS non-snow median (8).
    intensity_gain: float = 62.0
    range_compensation: float = 2.0
    r_ref_m: float = 10.0
    intensity_noise_rel: float = 0.1          # estimate
    intensity_noise_abs: float = 0.3          # estimate, counts
    range_noise_m: float = 0.02               # data sheet class: +-2 cm
    range_resolution_m: float = 0.004         # measured: WADS ranges are multiples of 4 mm

    def beam(self) -> BeamModel:
        return BeamModel(self.exit_radius_m, self.divergence_h_rad, self.divergence_v_rad, self.overlap_m, self.overlap_power)


CONFIGS: dict[str, SynthConfig] = {"wads-like": SynthConfig()}


def _config(config) -> SynthConfig:
    if isinstance(config, SynthConfig):
        return config
    try:
        return CONFIGS[config]
    except KeyError:
        raise ConfigError(f"unknown synthetic config {config!r}; known: {', '.join(sorted(CONFIGS))}") from None


def _profile(profile) -> SensorProfile:
    if isinstance(profile, SensorProfile):
        return profile
    try:
        return PROFILES[str(profile)]
    except KeyError:
        raise ConfigError(f"unknown sensor {profile!r}; use one of {', '.join(sorted(PROFILES))}") from None


def scan_seed(base_seed: int, index: int) -> int:
    """The seed of scan ``index`` of a set seeded by ``base_seed`` (stable, well mixed)."""
    return int(np.random.SeedSequence([int(base_seed), int(index)]).generate_state(1, np.uint64)[0] >> 1)


def _check_rate_and_seed(snowfall_mmh, seed) -> float:
    try:
        rate = float(snowfall_mmh)
    except (TypeError, ValueError):
        rate = float("nan")
    if not np.isfinite(rate) or rate < 0 or 0 < rate < MIN_SNOWFALL_MMH:
        raise ConfigError(f"snowfall_mmh must be 0 (no snow) or a number >= {MIN_SNOWFALL_MMH:g} mm/h, got {snowfall_mmh!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    return rate


@dataclass
class _Rays:
    """The firing grid of one scan and its echo candidates, flattened to R*A rays (ring-major).

    Candidates (rows of ``cand_r`` / ``cand_rho`` / ``sem_surf``): 0 strongest flake, 1 first
    surface, 2 surface behind foliage, 3 farthest flake."""

    cfg: SynthConfig
    prof: SensorProfile
    elev: np.ndarray      # (R,) radians
    az: np.ndarray        # (A,) radians
    alpha: float          # snow extinction, 1/m
    rng: np.random.Generator
    cand_r: np.ndarray | None = None      # (4, R*A) metres, set once the echoes are known
    cand_rho: np.ndarray | None = None    # (4, R*A)
    sem_surf: np.ndarray | None = None    # (4, R*A) uint32

    @property
    def ring_idx(self) -> np.ndarray:
        return np.repeat(np.arange(len(self.elev)), len(self.az))   # (R*A,)

    @property
    def col_idx(self) -> np.ndarray:
        return np.tile(np.arange(len(self.az)), len(self.elev))     # (R*A,)

    def surface_power(self, t, rho_eff, beam):
        cfg = self.cfg
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            p = rho_eff * beam.overlap(t) * np.exp(-2 * self.alpha * t) / t ** 2
        ok = np.isfinite(t) & (t <= self.prof.max_range_m) & (p >= cfg.p_threshold)
        return np.where(ok, p, 0.0)

    def echoes(self, sel, which):
        """Points of the echoes ``which`` (R*A,) on the rays ``sel`` (R*A,) bool."""
        cfg, rng_n, alpha = self.cfg, self.rng, self.alpha
        ray = np.nonzero(sel)[0]
        w = which[ray]
        n = len(ray)
        rr = self.cand_r[w, ray] + rng_n.normal(0.0, cfg.range_noise_m, n)
        rr = np.maximum(np.round(rr / cfg.range_resolution_m) * cfg.range_resolution_m, cfg.range_resolution_m)
        inten = cfg.intensity_gain * self.cand_rho[w, ray] * np.exp(-2 * alpha * rr) * (cfg.r_ref_m / rr) ** (2.0 - cfg.range_compensation)
        inten = inten * (1.0 + cfg.intensity_noise_rel * rng_n.standard_normal(n)) + cfg.intensity_noise_abs * rng_n.standard_normal(n)
        inten = np.clip(np.floor(inten), 0, 255)
        if self.prof.intensity_scale == "unit":
            inten = inten / 255.0
        e, a = self.elev[self.ring_idx[ray]], self.az[self.col_idx[ray]]
        xyz = np.column_stack([rr * np.cos(e) * np.cos(a), rr * np.cos(e) * np.sin(a), rr * np.sin(e)])
        sem = np.where(_CAND_SNOW[w], SNOW_ID, self.sem_surf[w, ray]).astype(np.uint32)
        return np.column_stack([xyz, inten]).astype(np.float32), sem, ray   # (n, 4), (n,), (n,)


_CAND_SNOW = np.array([True, False, False, True])  # which echo candidates are flakes


def _surface_echoes(hits, rays: _Rays, beam):
    """(t1, rho1, p1, t2, rho2, p2) per ray. Foliage intercepts a fraction f ~ U(0.3, 1) of the
    beam; the rest goes on to the first solid surface behind, which may answer as a second
    (last) echo."""
    cfg, n_ray = rays.cfg, hits.t.size
    t1 = hits.t.reshape(-1)                                            # (R*A,)
    porous = hits.porous.reshape(-1)
    f_leaf = np.where(porous, rays.rng.uniform(0.3, 1.0, n_ray), 1.0)
    m = cfg.incidence_exponent
    rho1 = hits.rho.reshape(-1) * hits.cosi.reshape(-1) ** m * f_leaf
    t2 = np.where(porous, hits.t2.reshape(-1), np.inf)
    rho2 = hits.rho2.reshape(-1) * hits.cosi2.reshape(-1) ** m * (1.0 - f_leaf)
    return t1, rho1, rays.surface_power(t1, rho1, beam), t2, rho2, rays.surface_power(t2, rho2, beam)


def _snow_echoes(t1, psd, beam, cfg: SynthConfig, alpha: float, rng: np.random.Generator):
    """(s_r, s_p, s_rho, l_r, l_rho) per ray: the strongest and the farthest detectable flake in
    front of the first surface (zeros where none, or without snow)."""
    n_ray = len(t1)
    s_r, s_p, s_rho = np.zeros(n_ray), np.zeros(n_ray), np.zeros(n_ray)
    l_r, l_rho = np.zeros(n_ray), np.zeros(n_ray)
    if psd is None:
        return s_r, s_p, s_rho, l_r, l_rho
    sampler = SnowSampler(psd, beam, cfg.rho_particle, cfg.p_threshold, alpha)
    b, r, pw, frac = sampler.sample(t1, rng)
    if len(b):
        o = np.lexsort((-pw, b))
        first = np.r_[True, b[o][1:] != b[o][:-1]]
        sb = b[o][first]
        s_r[sb], s_p[sb], s_rho[sb] = r[o][first], pw[o][first], cfg.rho_particle * frac[o][first]
        o2 = np.lexsort((-r, b))
        f2 = np.r_[True, b[o2][1:] != b[o2][:-1]]
        lb = b[o2][f2]
        l_r[lb], l_rho[lb] = r[o2][f2], cfg.rho_particle * frac[o2][f2]
    return s_r, s_p, s_rho, l_r, l_rho


def _reported(rays: _Rays, dual: bool, has, strongest, last, same):
    """(points, semantic, ray, echo) the sensor reports: the strongest echo and (dual) the last
    one, an exact copy where strongest == last."""
    pts1, sem1, ray1 = rays.echoes(has, strongest)
    if not dual:
        return pts1, sem1, ray1, np.zeros(len(pts1), int)
    dup = same[ray1]
    pts2, sem2, ray2 = rays.echoes(has & ~same, last)
    pts = np.concatenate([pts1, pts1[dup], pts2])
    sem = np.concatenate([sem1, sem1[dup], sem2])
    ray = np.concatenate([ray1, ray1[dup], ray2])
    echo = np.concatenate([np.zeros(len(pts1), int), np.ones(int(dup.sum()) + len(pts2), int)])
    return pts, sem, ray, echo


def generate_points(seed: int, snowfall_mmh: float = DEFAULT_SNOWFALL_MMH, profile=WADS64,
                    dual_returns: bool | None = None, config="wads-like") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw points of one scan, as a sensor file would hold them.

    Returns ``points`` (N, 4) float32 (x, y, z, intensity on the profile's scale),
    ``semantic`` (N,) uint32 SemanticKITTI ids (110 snow) and ``ring`` (N,) int16.
    The scene depends only on ``seed``: the same seed at other snowfall rates gives the same
    street with different snow (controlled sweeps).
    """
    cfg = _config(config)
    prof = _profile(profile)
    snowfall_mmh = _check_rate_and_seed(snowfall_mmh, seed)
    dual = prof.dual_return if dual_returns is None else bool(dual_returns)
    ss_scene, ss_cast, ss_snow, ss_noise = np.random.SeedSequence(int(seed)).spawn(4)
    rng_scene = np.random.default_rng(ss_scene)
    scene = make_street_scene(rng_scene)

    elev = np.deg2rad(prof.elevation_table())                          # (R,)
    n_az = int(round(360.0 / prof.azimuth_resolution_deg))
    az = np.deg2rad((np.arange(n_az) + rng_scene.random()) * prof.azimuth_resolution_deg)  # (A,)
    hits = cast_rays(scene, elev, az, prof.mounting_height_m, np.random.default_rng(ss_cast))

    beam = cfg.beam()
    if snowfall_mmh > 0:
        psd = snow_psd(snowfall_mmh, cfg.psd_model, cfg.flake_density_g_cm3)
        alpha = psd.extinction_per_m(cfg.q_ext)
    else:
        psd, alpha = None, 0.0
    rays = _Rays(cfg, prof, elev, az, alpha, np.random.default_rng(ss_noise))
    t1, rho1, p1, t2, rho2, p2 = _surface_echoes(hits, rays, beam)
    s_r, s_p, s_rho, l_r, l_rho = _snow_echoes(t1, psd, beam, cfg, alpha, np.random.default_rng(ss_snow))

    # Echo candidates: 0 strongest flake, 1 first surface, 2 surface behind foliage,
    # 3 farthest flake. The sensor reports the strongest echo and (dual) the last one.
    power = np.stack([s_p, p1, p2])                                    # (3, R*A)
    has = power.max(axis=0) > 0
    strongest = np.argmax(power, axis=0)                               # 0, 1 or 2
    last = np.where(p2 > 0, 2, np.where(p1 > 0, 1, np.where(s_p > 0, 3, -1)))
    same = (last == strongest) | ((last == 3) & (strongest == 0) & (l_r == s_r))
    rays.cand_r = np.stack([s_r, t1, t2, l_r])                         # (4, R*A)
    rays.cand_rho = np.stack([s_rho, rho1, rho2, l_rho])
    sem = hits.sem.reshape(-1)
    rays.sem_surf = np.stack([sem, sem, hits.sem2.reshape(-1), sem])

    pts, sem, ray, echo = _reported(rays, dual, has, strongest, last, same)
    # File order: by firing column, then ring, then echo (as a spinning sensor streams them).
    ring_idx, col_idx = rays.ring_idx, rays.col_idx
    order = np.lexsort((echo, ring_idx[ray], col_idx[ray]))
    return pts[order], sem[order], ring_idx[ray][order].astype(np.int16)
