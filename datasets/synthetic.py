"""Physically based synthetic snowfall scans (the built-in default dataset of ``snowbench run``).

What a scan is
--------------
A procedural street (``synth_scene``: road, snow-covered verges labelled 111, buildings, parked
cars, poles and signs, trees) is ray-cast with a sensor profile's ring table, azimuth step and
mounting height; falling snow (``synth_snow``) is a Poisson field of snowflakes whose sizes
follow a published particle size distribution for the chosen snowfall rate. Ground truth is
exact: every point knows whether its echo came from a flake (110) or a surface.

Physics (all powers in normalised units: a Lambertian target of reflectance 1 at normal
incidence and 1 m gives 1)
-------------------------------------------------------------------------------------------
- **Surfaces** (LiDAR range equation for an extended target filling the beam):
  ``P_t = rho * cos(i)^m * O(r) * exp(-2 alpha r) / r^2`` (m = 1: Lambertian; the wads-like
  profile uses m = 0.5, see below). Foliage (porous crowns, hedges, far-field forest) stops
  the beam after an exponential free path (Beer-Lambert, extinction kappa per metre) and
  intercepts a fraction f ~ U(0.3, 1) of it; the rest may return from the first solid
  surface behind as a second echo.
- **Snowflakes** (a particle smaller than the footprint intercepts the fraction sigma/A of the
  beam): ``P_s = rho_p * min(1, sigma / A(r)) * O(r) * exp(-2 alpha r) / r^2`` with
  ``sigma = pi D^2 / 4`` and ``A(r)`` the elliptical footprint (exit radius + divergence).
- **Particle size distribution**: exponential in melted diameter, ``N(Dm) = N0 exp(-Lambda Dm)``
  with Gunn & Marshall (1958) ``N0 = 3.8e3 S^-0.87 m^-3 mm^-1``, ``Lambda = 25.5 S^-0.48 cm^-1``
  (or Sekhon & Srivastava 1970, ``2.5e3 S^-0.94``, ``22.9 S^-0.45``), S in mm/h liquid water
  (coefficients as quoted in the LiDAR-weather literature, **unverified** against the original
  papers); flake diameter ``Ds = Dm (rho_w / rho_s)^(1/3)`` by mass conservation.
- **Extinction**: ``alpha = Q_ext * integral(sigma N dD)``, Q_ext = 2 (large-particle limit);
  at 1 mm/h this is about 3e-3 /m, i.e. a meteorological visibility 3.9/alpha of about 1.2 km,
  typical of moderate snowfall.
- **Hits**: flake centres in the beam form a Poisson process of intensity ``A(r) N(D)``; it is
  thinned *exactly* to the flakes with ``P_s >= P_th`` (memoryless exponential: the excess
  diameter above the detectable minimum is again exponential), and only flakes in front of
  the first surface are sampled. A flake replaces the surface return when its power beats the
  surface's (the sensor reports the strongest echo) and the detection threshold ``P_th`` - so
  snow concentrates at near range, where the footprint is small, and is dim.
- **Dual returns** (WADS): the sensor reports the strongest and the last echo (the surface
  behind foliage, else the first surface, else the farthest flake); when they are the same
  echo, the point is written twice - the exact duplicates of WADS files.
- **Reported intensity**: sensors report range-compensated, calibrated intensity, so
  ``I = G * rho_eff * exp(-2 alpha r) * (r_ref / r)^(2 - c)`` with ``c`` the compensation
  exponent (c = 2: fully compensated, c = 0: raw power), multiplicative and additive noise,
  then truncated to whole counts (0..255) and clipped; ``unit`` sensors divide by 255. The
  overlap O(r) affects detection but not the reported value (the sensor's near-field
  calibration removes it).
- **Range**: Gaussian noise, then quantised to the sensor's range step (4 mm: WADS ranges are
  whole multiples of 4 mm, measured on wads-mini).

Constants of the ``wads-like`` profile and their origin
-------------------------------------------------------
(the fields of :class:`SynthConfig`; TUNED = chosen inside a physically plausible range so
that generated scans match the label statistics of all 12 labelled wads-mini frames
042223–042234 — snow fraction, snow range and height, snow and non-snow intensity — as
``benchmarks/synth_stats.py`` prints them side by side. No per-point label enters a generated
scan, but models trained on generated scans inherit this calibration: it is declared as
``GENERATOR_CALIBRATION`` on the dataset cards, and runs on those frames mark such models ‡)

==========================  ===========  ==================================================
constant                    value        origin
==========================  ===========  ==================================================
psd_model                   GM 1958      paper (Gunn & Marshall; coefficients unverified)
flake_density_g_cm3         0.1          estimate: dry aggregates 0.05-0.2 (unverified)
rho_particle                0.18         TUNED within 0.25 (2 pi / lidar ratio 25 sr) ..
                                         0.9 (snow surface at 905 nm) - slightly below
exit_radius_m               0.006        data sheet class (VLP-16/32C ~12 mm beam; unverified
                                         for the WADS sensor)
divergence_h/v_rad          3e-3/1.5e-3  data sheet (Velodyne VLP-16/32C; unverified for WADS)
overlap_m, overlap_power    6.0, 4       TUNED: WADS has almost no snow below 3 m
p_threshold                 1e-5         TUNED (data-sheet floor 2.5e-6 = 10 % at 200 m);
                                         sets the far edge of the snow
incidence_exponent m        0.5          TUNED: WADS intensities fall far less with grazing
                                         incidence than cos(i)
q_ext                       2            physics: large-particle extinction efficiency
intensity_gain G            62           TUNED to the WADS non-snow intensity median (8)
range_compensation c        2            estimate: WADS intensity barely depends on range
r_ref_m                     10           convention (only scales G when c != 2)
intensity_noise_rel / abs   0.1 / 0.3    estimate (unverified)
range_noise_m               0.02         data sheet class (+-2 cm)
range_resolution_m          0.004        measured: WADS ranges are multiples of 4 mm
==========================  ===========  ==================================================

Material reflectances and the street layout are in ``synth_scene`` (estimates, unverified).
Default snowfall 1 mm/h (moderate snow); the default set uses 0.5 / 1.0 / 2.0 mm/h.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from snowbench.cache import cached_scan
from snowbench.dataset import Dataset, DatasetCard, DatasetError
from snowbench.results import atomic_path, atomic_write_text
from snowbench.scan import NOT_SNOW, SNOW, Scan
from snowbench.seen import WADS_MINI_ALL, WADS_MINI_FINGERPRINT, SeenData
from snowbench.sensors import PROFILES, WADS64, SensorProfile

from .synth_scene import SEMANTIC, cast_rays, make_street_scene
from .synth_snow import MIN_SNOWFALL_MMH, BeamModel, SnowSampler, snow_psd

__all__ = [
    "SynthConfig", "CONFIGS", "generate_scan", "generate_points", "write_semantickitti",
    "read_semantickitti", "SyntheticDataset", "DefaultSyntheticDataset", "synth_main",
    "DEFAULT_SNOWFALL_MMH", "SNOW_ID", "ACCUMULATED_SNOW_ID",
]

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
        raise ValueError(f"unknown synthetic config {config!r}; known: {', '.join(sorted(CONFIGS))}") from None


def _profile(profile) -> SensorProfile:
    if isinstance(profile, SensorProfile):
        return profile
    try:
        return PROFILES[str(profile)]
    except KeyError:
        raise ValueError(f"unknown sensor {profile!r}; use one of {', '.join(sorted(PROFILES))}") from None


def scan_seed(base_seed: int, index: int) -> int:
    """The seed of scan ``index`` of a set seeded by ``base_seed`` (stable, well mixed)."""
    return int(np.random.SeedSequence([int(base_seed), int(index)]).generate_state(1, np.uint64)[0] >> 1)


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
    try:
        rate = float(snowfall_mmh)
    except (TypeError, ValueError):
        rate = float("nan")
    if not np.isfinite(rate) or rate < 0 or 0 < rate < MIN_SNOWFALL_MMH:
        raise ValueError(f"snowfall_mmh must be 0 (no snow) or a number >= {MIN_SNOWFALL_MMH:g} mm/h, got {snowfall_mmh!r}")
    snowfall_mmh = rate
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    dual = prof.dual_return if dual_returns is None else bool(dual_returns)
    ss_scene, ss_cast, ss_snow, ss_noise = np.random.SeedSequence(int(seed)).spawn(4)
    rng_scene = np.random.default_rng(ss_scene)
    scene = make_street_scene(rng_scene)

    elev = np.deg2rad(prof.elevation_table())                          # (R,)
    n_az = int(round(360.0 / prof.azimuth_resolution_deg))
    az = np.deg2rad((np.arange(n_az) + rng_scene.random()) * prof.azimuth_resolution_deg)  # (A,)
    R, A = len(elev), n_az
    hits = cast_rays(scene, elev, az, prof.mounting_height_m, np.random.default_rng(ss_cast))

    beam = cfg.beam()
    if snowfall_mmh > 0:
        psd = snow_psd(snowfall_mmh, cfg.psd_model, cfg.flake_density_g_cm3)
        alpha = psd.extinction_per_m(cfg.q_ext)
    else:
        psd, alpha = None, 0.0
    n_ray = R * A
    rng_n = np.random.default_rng(ss_noise)

    def surface_power(t, rho_eff):
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            p = rho_eff * beam.overlap(t) * np.exp(-2 * alpha * t) / t ** 2
        ok = np.isfinite(t) & (t <= prof.max_range_m) & (p >= cfg.p_threshold)
        return np.where(ok, p, 0.0)

    # Surface echoes. Foliage intercepts a fraction f ~ U(0.3, 1) of the beam; the rest goes on
    # to the first solid surface behind, which may answer as a second (last) echo.
    t1 = hits.t.reshape(-1)                                            # (R*A,)
    porous = hits.porous.reshape(-1)
    f_leaf = np.where(porous, rng_n.uniform(0.3, 1.0, n_ray), 1.0)
    m = cfg.incidence_exponent
    rho1 = hits.rho.reshape(-1) * hits.cosi.reshape(-1) ** m * f_leaf
    t2 = np.where(porous, hits.t2.reshape(-1), np.inf)
    rho2 = hits.rho2.reshape(-1) * hits.cosi2.reshape(-1) ** m * (1.0 - f_leaf)
    p1 = surface_power(t1, rho1)
    p2 = surface_power(t2, rho2)

    # Snow: strongest and farthest detectable flake in front of the first surface.
    s_r, s_p, s_rho = np.zeros(n_ray), np.zeros(n_ray), np.zeros(n_ray)
    l_r, l_rho = np.zeros(n_ray), np.zeros(n_ray)
    if psd is not None:
        sampler = SnowSampler(psd, beam, cfg.rho_particle, cfg.p_threshold, alpha)
        b, r, pw, frac = sampler.sample(t1, np.random.default_rng(ss_snow))
        if len(b):
            o = np.lexsort((-pw, b))
            first = np.r_[True, b[o][1:] != b[o][:-1]]
            sb = b[o][first]
            s_r[sb], s_p[sb], s_rho[sb] = r[o][first], pw[o][first], cfg.rho_particle * frac[o][first]
            o2 = np.lexsort((-r, b))
            f2 = np.r_[True, b[o2][1:] != b[o2][:-1]]
            lb = b[o2][f2]
            l_r[lb], l_rho[lb] = r[o2][f2], cfg.rho_particle * frac[o2][f2]

    # Echo candidates: 0 strongest flake, 1 first surface, 2 surface behind foliage,
    # 3 farthest flake. The sensor reports the strongest echo and (dual) the last one.
    power = np.stack([s_p, p1, p2])                                    # (3, R*A)
    has = power.max(axis=0) > 0
    strongest = np.argmax(power, axis=0)                               # 0, 1 or 2
    last = np.where(p2 > 0, 2, np.where(p1 > 0, 1, np.where(s_p > 0, 3, -1)))
    same = (last == strongest) | ((last == 3) & (strongest == 0) & (l_r == s_r))
    cand_r = np.stack([s_r, t1, t2, l_r])                              # (4, R*A)
    cand_rho = np.stack([s_rho, rho1, rho2, l_rho])
    sem_surf = np.stack([hits.sem.reshape(-1), hits.sem.reshape(-1), hits.sem2.reshape(-1), hits.sem.reshape(-1)])
    cand_snow = np.array([True, False, False, True])

    ring_idx = np.repeat(np.arange(R), A)                              # (R*A,)
    col_idx = np.tile(np.arange(A), R)

    def echoes(sel, which):
        """Points of the echoes ``which`` (R*A,) on the rays ``sel`` (R*A,) bool."""
        ray = np.nonzero(sel)[0]
        w = which[ray]
        n = len(ray)
        rr = cand_r[w, ray] + rng_n.normal(0.0, cfg.range_noise_m, n)
        rr = np.maximum(np.round(rr / cfg.range_resolution_m) * cfg.range_resolution_m, cfg.range_resolution_m)
        inten = cfg.intensity_gain * cand_rho[w, ray] * np.exp(-2 * alpha * rr) * (cfg.r_ref_m / rr) ** (2.0 - cfg.range_compensation)
        inten = inten * (1.0 + cfg.intensity_noise_rel * rng_n.standard_normal(n)) + cfg.intensity_noise_abs * rng_n.standard_normal(n)
        inten = np.clip(np.floor(inten), 0, 255)
        if prof.intensity_scale == "unit":
            inten = inten / 255.0
        e, a = elev[ring_idx[ray]], az[col_idx[ray]]
        xyz = np.column_stack([rr * np.cos(e) * np.cos(a), rr * np.cos(e) * np.sin(a), rr * np.sin(e)])
        sem = np.where(cand_snow[w], SNOW_ID, sem_surf[w, ray]).astype(np.uint32)
        return np.column_stack([xyz, inten]).astype(np.float32), sem, ray   # (n, 4), (n,), (n,)

    pts1, sem1, ray1 = echoes(has, strongest)
    if dual:
        # Second echo: an exact copy where strongest == last, else the last echo itself.
        dup = same[ray1]
        pts2, sem2, ray2 = echoes(has & ~same, last)
        pts = np.concatenate([pts1, pts1[dup], pts2])
        sem = np.concatenate([sem1, sem1[dup], sem2])
        ray = np.concatenate([ray1, ray1[dup], ray2])
        echo = np.concatenate([np.zeros(len(pts1), int), np.ones(int(dup.sum()) + len(pts2), int)])
    else:
        pts, sem, ray = pts1, sem1, ray1
        echo = np.zeros(len(pts1), int)
    # File order: by firing column, then ring, then echo (as a spinning sensor streams them).
    order = np.lexsort((echo, ring_idx[ray], col_idx[ray]))
    return pts[order], sem[order], ring_idx[ray][order].astype(np.int16)


_DEDUP_RULE = ("np.unique(points, axis=0) over (x, y, z, intensity); points in np.unique order; "
               "index map in scan.meta['raw_index'] / ['raw_inverse']")


def _dedup(points: np.ndarray):
    from ._io import dedup_points  # np.unique(axis=0) results, faster (tests/test_datasets_io.py)

    return dedup_points(points)


def _make_scan(points, semantic, ring, profile, source_id, dedup, meta) -> Scan:
    n_raw = len(points)
    if dedup:
        pts, raw_index, raw_inverse = _dedup(points)
    else:
        pts, raw_index = points, np.arange(n_raw, dtype=np.int64)
        raw_inverse = raw_index
    sem = semantic[raw_index]
    meta = dict(meta)
    meta.update(semantic=sem, n_raw_points=int(n_raw), n_duplicates=int(n_raw - len(pts)),
                raw_index=raw_index, raw_inverse=raw_inverse, deduplicated=bool(dedup))
    label = np.where(sem == SNOW_ID, SNOW, NOT_SNOW).astype(np.int8)
    return Scan(xyz=np.ascontiguousarray(pts[:, :3]), intensity=np.ascontiguousarray(pts[:, 3]),
                intensity_scale=profile.intensity_scale, ring=None if ring is None else ring[raw_index],
                label=label, profile=profile, source_id=source_id, meta=meta)


def generate_scan(seed: int, snowfall_mmh: float = DEFAULT_SNOWFALL_MMH, profile=WADS64,
                  dual_returns: bool | None = None, dedup: bool = False, config="wads-like",
                  source_id: str | None = None) -> Scan:
    """One synthetic scan as a :class:`Scan` (label 1 = snow, 0 = not snow).

    ``meta["semantic"]`` holds the SemanticKITTI ids (110 snow, 111 accumulated snow, 40 road,
    50 building, 10 car, 80 pole, 81 sign, 70 vegetation, 71 trunk, 72 terrain).
    ``dual_returns`` defaults to the profile's (WADS64: on, so raw scans hold duplicates);
    ``dedup=True`` removes exact duplicates with ``np.unique(points, axis=0)`` semantics and
    keeps the index map in ``meta["raw_index"]`` / ``meta["raw_inverse"]``.
    """
    prof = _profile(profile)
    pts, sem, ring = generate_points(seed, snowfall_mmh, prof, dual_returns, config)
    sid = source_id or f"synthetic/{prof.name}/{float(snowfall_mmh):g}mmh/{int(seed)}"
    meta = {"dataset": "synthetic", "seed": int(seed), "snowfall_mmh": float(snowfall_mmh),
            "config": _config(config).name, "dual_returns": prof.dual_return if dual_returns is None else bool(dual_returns)}
    return _make_scan(pts, sem, ring, prof, sid, dedup, meta)


# ---- SemanticKITTI files -------------------------------------------------------------------

def _rates(snowfall_mmh) -> list[float]:
    rates = list(snowfall_mmh) if isinstance(snowfall_mmh, (list, tuple)) else [snowfall_mmh]
    out = []
    for r in rates:
        try:
            f = float(r)
        except (TypeError, ValueError):
            raise DatasetError(f"snowfall_mmh must be a number of mm/h (or a list of them), got {r!r}") from None
        if not np.isfinite(f) or f < 0 or 0 < f < MIN_SNOWFALL_MMH:
            raise DatasetError(f"snowfall_mmh must be 0 (no snow) or >= {MIN_SNOWFALL_MMH:g} mm/h, got {r!r}")
        out.append(f)
    if not out:
        raise DatasetError("snowfall_mmh: empty list of snowfall rates")
    return out


def write_semantickitti(out_dir, n_scans: int, snowfall_mmh=DEFAULT_SNOWFALL_MMH, sensor="wads64",
                        seed: int = 0, dual_returns: bool | None = None, config="wads-like",
                        first_sequence: int = 0) -> list[Path]:
    """Write ``n_scans`` scans per snowfall rate in the SemanticKITTI layout.

    ``out_dir/sequences/SS/velodyne/NNNNNN.bin`` (float32 x 4: x, y, z, intensity on the
    sensor's scale) and ``labels/NNNNNN.label`` (uint32 semantic id, instance 0), raw (dual
    return duplicates kept, as WADS files are). Rate k goes to sequence ``first_sequence + k``;
    scan i of every rate shares its scene. A ``synthetic.json`` beside ``sequences`` records the
    parameters. Returns the written .bin paths.
    """
    rates = _rates(snowfall_mmh)
    if not isinstance(n_scans, (int, np.integer)) or n_scans < 1:
        raise DatasetError(f"n_scans must be a positive integer, got {n_scans!r}")
    prof = _profile(sensor)
    cfg = _config(config)
    out = Path(out_dir)
    written = []
    for k, rate in enumerate(rates):
        seq = out / "sequences" / f"{first_sequence + k:02d}"
        (seq / "velodyne").mkdir(parents=True, exist_ok=True)
        (seq / "labels").mkdir(parents=True, exist_ok=True)
        for i in range(int(n_scans)):
            pts, sem, _ = generate_points(scan_seed(seed, i), rate, prof, dual_returns, cfg)
            b = seq / "velodyne" / f"{i:06d}.bin"
            # Atomic: a full disk never leaves a half file whose size still passes the reader.
            with atomic_path(b) as tmp:
                pts.astype(np.float32).tofile(tmp)
            with atomic_path(seq / "labels" / f"{i:06d}.label") as tmp:
                sem.astype(np.uint32).tofile(tmp)
            written.append(b)
    manifest = {"generator": "snowbench.datasets.synthetic", "generator_version": GENERATOR_VERSION,
                "n_scans": int(n_scans), "snowfall_mmh": rates,
                "sensor": prof.name, "seed": int(seed), "dual_returns": dual_returns,
                "first_sequence": int(first_sequence), "config": asdict(cfg)}
    atomic_write_text(out / "synthetic.json", json.dumps(manifest, indent=1))
    return written


def read_semantickitti(bin_path) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 4) float32, semantic (N,) uint32) of one written scan (plain numpy)."""
    bin_path = Path(bin_path)
    label_path = bin_path.parent.parent / "labels" / (bin_path.stem + ".label")
    raw = np.fromfile(bin_path, dtype=np.float32)
    if raw.size % 4:
        raise DatasetError(f"{bin_path}: size is not a multiple of 16 bytes (truncated point file)")
    pts = raw.reshape(-1, 4)
    if not label_path.exists():
        raise DatasetError(f"{label_path}: label file missing")
    lab = np.fromfile(label_path, dtype=np.uint32)
    if lab.size != len(pts):
        raise DatasetError(f"{label_path}: {lab.size} labels for {len(pts)} points")
    return pts, lab & 0xFFFF


# ---- datasets ------------------------------------------------------------------------------

#: What the generator's TUNED constants were fitted to: aggregate label statistics (snow fraction,
#: snow range and height distribution, snow and non-snow intensity) of all 12 labelled wads-mini
#: frames, as ``benchmarks/synth_stats.py`` prints them beside the synthetic ones. No per-point
#: label is copied into a generated scan, but a model trained on generated scans learned from
#: those statistics, so it inherits this record (:func:`snowbench.seen.expand_transitive`).
GENERATOR_CALIBRATION = (
    SeenData("wads", WADS_MINI_ALL, "label_statistics", "calibrated",
             "synthetic generator's TUNED constants (rho_particle, overlap_m/overlap_power, p_threshold, "
             "incidence_exponent, intensity_gain; datasets/synthetic.py) fitted to wads-mini label statistics "
             "(benchmarks/synth_stats.py)", WADS_MINI_FINGERPRINT),
)

class SyntheticDataset(Dataset):
    """Synthetic snowfall scans generated lazily per index (deterministic by ``seed``).

    Parameters
    ----------
    n_scans : int
        Scans per snowfall rate (default 10); scan i of every rate shows the same street.
    snowfall_mmh : float or list of float
        Snowfall rate(s), mm/h liquid-water equivalent (default 1.0, moderate snow). Each rate
        is one sequence (``"00"``, ``"01"``, ...).
    sensor : str
        ``"wads64"`` (default) or ``"vlp32c"``.
    seed : int
        Base seed (default 0).
    dual_returns : bool or None
        None = the sensor's own mode (WADS64 dual, VLP-32C single).
    dedup : bool
        Remove exact duplicates like the WADS protocol (default True).
    config : str
        Generator constants (``"wads-like"``).
    """

    card = DatasetCard(name="synthetic", title="Synthetic snowfall (physically based, seeded)",
                       citation="snowbench synthetic generator", has_labels=True, sensor="wads64",
                       license="MIT", notes="110 = falling snow; 111 = accumulated snow (not snow)",
                       seen_data=GENERATOR_CALIBRATION)

    def __init__(self, n_scans: int = 10, snowfall_mmh=DEFAULT_SNOWFALL_MMH, sensor: str = "wads64",
                 seed: int = 0, dual_returns: bool | None = None, dedup: bool = True,
                 config: str = "wads-like") -> None:
        self.n_scans = n_scans
        self.snowfall_mmh = snowfall_mmh
        self.sensor = sensor
        self.seed = seed
        self.dual_returns = dual_returns
        self.dedup = dedup
        self.config = config
        if not isinstance(n_scans, (int, np.integer)) or isinstance(n_scans, bool) or n_scans < 1:
            raise DatasetError(f"synthetic: n_scans must be a positive integer, got {n_scans!r}")
        self._rates = _rates(snowfall_mmh)
        if sensor not in PROFILES:
            raise DatasetError(f"synthetic: unknown sensor {sensor!r}; use one of {', '.join(sorted(PROFILES))}")
        if config not in CONFIGS:
            raise DatasetError(f"synthetic: unknown config {config!r}; known: {', '.join(sorted(CONFIGS))}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise DatasetError(f"synthetic: seed must be a non-negative integer, got {seed!r}")

    def scan_ids(self):
        return [f"synthetic/{k:02d}/{i:06d}" for k in range(len(self._rates)) for i in range(int(self.n_scans))]

    def __len__(self) -> int:
        return len(self._rates) * int(self.n_scans)

    def sequence_of(self, index: int) -> str:
        return f"{index // int(self.n_scans):02d}"

    def load(self, index: int) -> Scan:
        """Scan ``index``, through the on-disk scan cache (:mod:`snowbench.cache`) when enabled:
        keyed by the parameters, the index, numpy's version and the generator's code."""
        protocol = {"params": self.get_params(), "index": int(index), "numpy": np.__version__,
                    "generator_version": GENERATOR_VERSION}
        return cached_scan("synthetic", [], protocol, lambda: self._load_uncached(index),
                           profile=PROFILES[self.sensor],
                           code_modules=(__name__, "snowbench.datasets.synth_scene", "snowbench.datasets.synth_snow"))

    def _load_uncached(self, index: int) -> Scan:
        k, i = divmod(int(index), int(self.n_scans))
        return generate_scan(scan_seed(self.seed, i), self._rates[k], PROFILES[self.sensor], self.dual_returns,
                             dedup=self.dedup, config=self.config, source_id=self.scan_ids()[index])

    def protocol(self) -> dict:
        return {"dataset": "synthetic", "positive_class": "semantic id 110; 111 and all others are not snow",
                "dedup": bool(self.dedup), "dedup_rule": _DEDUP_RULE if self.dedup else "none (raw, duplicates kept)",
                "snowfall_mmh": self._rates, "sensor": self.sensor,
                "config": self.config, "seed": int(self.seed), "n_scans": len(self)}

    def fingerprint(self) -> str:
        return json.dumps(self.get_params(), sort_keys=True)




# The fixed default set: 8 scenes x 3 snowfall rates (light, moderate, heavy), WADS-64.
DEFAULT_SET = {"n_scans": 8, "snowfall_mmh": [0.5, 1.0, 2.0], "sensor": "wads64", "seed": 2024}
DEFAULT_VERSION = "synthetic-default-v1"
# SHA-256 over the reference files of DEFAULT_SET (GENERATOR_VERSION 3; generated with numpy
# 2.4 on x86-64). A machine whose numpy transcendental functions round differently could
# produce other bytes; ensure() then warns, so results are known to be comparable only
# within that machine.
DEFAULT_SET_SHA256 = "824c0e808ab10ce08c6afeef981a08b6b24035ee1d9de325a2ba0a058999ddde"
# fingerprint() of the reference set, as recorded by checkpoints trained on it (the shipped
# LiSnowNet / LIORNet weights): SHA-256 over the .bin files' names and bytes, first 16 digits.
DEFAULT_SET_FINGERPRINT = "4340a786e4945cba"
_REFERENCE_SET = dict(DEFAULT_SET)


def _bin_fingerprint(root: Path, n_rates: int, n_scans: int) -> str:
    import hashlib

    h = hashlib.sha256()
    for k in range(n_rates):
        for i in range(n_scans):
            p = root / "sequences" / f"{k:02d}" / "velodyne" / f"{i:06d}.bin"
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _set_digest(root: Path, n_rates: int, n_scans: int) -> str:
    """SHA-256 over (relative name, SHA-256 of bytes) of every .bin and .label of a set."""
    import hashlib

    h = hashlib.sha256()
    for k in range(n_rates):
        for i in range(n_scans):
            for sub, ext in (("velodyne", ".bin"), ("labels", ".label")):
                q = root / "sequences" / f"{k:02d}" / sub / f"{i:06d}{ext}"
                h.update(q.relative_to(root).as_posix().encode())
                h.update(hashlib.sha256(q.read_bytes()).hexdigest().encode())
    return h.hexdigest()


def default_cache_dir() -> Path:
    base = os.environ.get("SNOWBENCH_CACHE")
    root = Path(base) if base else Path.home() / ".cache" / "snowbench"
    return root / DEFAULT_VERSION


class DefaultSyntheticDataset(Dataset):
    """The built-in default: a fixed seeded set written once to a cache and read from files.

    24 scans (8 streets x snowfall 0.5 / 1.0 / 2.0 mm/h, WADS-64, dual returns). Generated
    on first use into ``cache_dir`` (default ``$SNOWBENCH_CACHE/synthetic-default-v1`` or
    ``~/.cache/snowbench/synthetic-default-v1``), atomically (temporary folder, then rename),
    and always read back from the files, so every run sees byte-identical scans.

    Parameters
    ----------
    cache_dir : str or None
        Where the files live (None = the default above).
    dedup : bool
        Remove exact duplicates (default True, the WADS protocol).
    """

    card = DatasetCard(name="synthetic-default", title="Synthetic snowfall, fixed default set (24 scans)",
                       citation="snowbench synthetic generator", has_labels=True, sensor="wads64",
                       license="MIT", notes="8 streets x snowfall 0.5 / 1.0 / 2.0 mm/h",
                       seen_data=GENERATOR_CALIBRATION)

    def __init__(self, cache_dir: str | None = None, dedup: bool = True) -> None:
        self.cache_dir = cache_dir
        self.dedup = dedup
        self._ready: Path | None = None

    @property
    def root(self) -> Path:
        return Path(self.cache_dir) if self.cache_dir is not None else default_cache_dir()

    def scan_ids(self):
        n = DEFAULT_SET["n_scans"]
        return [f"synthetic-default/{k:02d}/{i:06d}" for k in range(len(DEFAULT_SET["snowfall_mmh"])) for i in range(n)]

    def sequence_of(self, index: int) -> str:
        return f"{index // DEFAULT_SET['n_scans']:02d}"

    def _path(self, index: int) -> Path:
        k, i = divmod(int(index), DEFAULT_SET["n_scans"])
        return self.root / "sequences" / f"{k:02d}" / "velodyne" / f"{i:06d}.bin"

    @staticmethod
    def _manifest_ok(root: Path) -> bool:
        """True when ``root`` holds a complete set written by this generator version."""
        try:
            m = json.loads((root / "synthetic.json").read_text())
        except (OSError, ValueError):
            return False
        want = {"generator_version": GENERATOR_VERSION, "n_scans": DEFAULT_SET["n_scans"],
                "snowfall_mmh": [float(r) for r in DEFAULT_SET["snowfall_mmh"]], "sensor": DEFAULT_SET["sensor"],
                "seed": DEFAULT_SET["seed"], "config": asdict(CONFIGS["wads-like"])}
        return all(m.get(k) == v for k, v in want.items())

    def ensure(self) -> Path:
        """Generate the files if the cache lacks them (or holds another version); return the folder.

        Written into a temporary sibling folder and renamed into place, so a reader never sees
        a half-written set and two processes racing both end with the same complete one.
        """
        if self._ready is not None:
            return self._ready
        root = self.root
        if not self._manifest_ok(root):
            root.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
            old = None
            try:
                write_semantickitti(tmp, **DEFAULT_SET)
                digest = _set_digest(tmp, len(DEFAULT_SET["snowfall_mmh"]), DEFAULT_SET["n_scans"])
                (tmp / "sha256.txt").write_text(digest + "\n")
                shape = (len(DEFAULT_SET["snowfall_mmh"]), DEFAULT_SET["n_scans"])
                (tmp / "fingerprint.txt").write_text(_bin_fingerprint(tmp, *shape) + "\n")
                if DEFAULT_SET == _REFERENCE_SET and digest != DEFAULT_SET_SHA256:
                    warnings.warn(f"synthetic-default: the generated files differ from the reference set "
                                  f"(sha256 {digest[:12]} != {DEFAULT_SET_SHA256[:12]}), probably numpy "
                                  f"rounding on this platform; scores are comparable within this machine only",
                                  RuntimeWarning, stacklevel=2)
                if root.exists() and not self._manifest_ok(root):  # stale or partial: move aside
                    old = Path(tempfile.mkdtemp(prefix=f".{root.name}.old-", dir=root.parent))
                    os.rename(root, old / "set")
                try:
                    os.rename(tmp, root)
                except OSError:
                    if not self._manifest_ok(root):  # not a lost race with an equal set: a real failure
                        raise
            finally:
                for p in (tmp, old):
                    if p is not None and p.exists():
                        shutil.rmtree(p, ignore_errors=True)
        self._ready = root
        return root

    def load(self, index: int) -> Scan:
        """Scan ``index``, through the on-disk scan cache (:mod:`snowbench.cache`) when enabled."""
        self.ensure()
        bin_path = self._path(index)
        paths = [bin_path, bin_path.parent.parent / "labels" / (bin_path.stem + ".label")]
        protocol = {"dedup": bool(self.dedup), "index": int(index), "paths": [str(p) for p in paths]}
        return cached_scan("synthetic-default", paths, protocol, lambda: self._load_uncached(index),
                           profile=WADS64, code_modules=(__name__,))

    def _load_uncached(self, index: int) -> Scan:
        pts, sem = read_semantickitti(self._path(index))
        from snowbench.sensors import ring_from_elevation
        ring, _ = ring_from_elevation(pts[:, :3], WADS64.elevation_table())
        k, i = divmod(int(index), DEFAULT_SET["n_scans"])
        meta = {"dataset": "synthetic-default", "path": str(self._path(index)),
                "snowfall_mmh": DEFAULT_SET["snowfall_mmh"][k], "scene": i}
        return _make_scan(pts, sem, ring, WADS64, self.scan_ids()[index], self.dedup, meta)

    def protocol(self) -> dict:
        return {"dataset": "synthetic-default", "version": DEFAULT_VERSION,
                "positive_class": "semantic id 110; 111 and all others are not snow",
                "dedup": bool(self.dedup), "dedup_rule": _DEDUP_RULE if self.dedup else "none (raw, duplicates kept)",
                "generator_version": GENERATOR_VERSION, **{k: v for k, v in DEFAULT_SET.items()}}

    def fingerprint(self) -> str:
        """SHA-256 over the point files' names and bytes (first 16 hex digits), recorded when
        the set was written (computed and stored on first call for older caches)."""
        root = self.ensure()
        try:
            return (root / "fingerprint.txt").read_text().strip()
        except OSError:
            fp = _bin_fingerprint(root, len(DEFAULT_SET["snowfall_mmh"]), DEFAULT_SET["n_scans"])
            try:
                tmp = root / f".fingerprint.{os.getpid()}.tmp"
                tmp.write_text(fp + "\n")
                os.replace(tmp, root / "fingerprint.txt")
            except OSError:  # a read-only cache still answers
                pass
            return fp


# ---- CLI -----------------------------------------------------------------------------------

def _int_at_least(low: int, what: str):
    """argparse type: a whole number >= ``low``, with a one-line message naming ``what``."""

    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            v = None
        if v is None or v < low:
            raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}")
        return v

    return parse


_positive_int = _int_at_least(1, "a positive whole number")
_seed = _int_at_least(0, "a whole number >= 0")


def _rate(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a snowfall rate in mm/h, got {s!r}") from None
    if not np.isfinite(v) or v < 0 or v > 100 or 0 < v < MIN_SNOWFALL_MMH:
        raise argparse.ArgumentTypeError(f"snowfall rate must be 0 or between {MIN_SNOWFALL_MMH:g} and 100 mm/h, got {s!r}")
    return v


class _OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad value in one line (no usage dump)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def synth_main(argv: list[str] | None = None) -> int:
    """``snowbench synth``: write synthetic snowfall scans in the SemanticKITTI layout."""
    ap = _OneLineParser(
        prog="snowbench synth",
        description="Generate physically based synthetic snowfall LiDAR scans (SemanticKITTI layout: "
                    "sequences/SS/velodyne/NNNNNN.bin + labels/NNNNNN.label; 110 = falling snow, "
                    "111 = accumulated snow).")
    ap.add_argument("--out", required=True, help="output folder (created; sequences/ goes inside)")
    ap.add_argument("--scans", type=_positive_int, default=10, help="scans per snowfall rate (default 10)")
    ap.add_argument("--snowfall-mmh", type=_rate, nargs="+", default=[DEFAULT_SNOWFALL_MMH],
                    help="snowfall rate(s) in mm/h liquid water; one sequence per rate (default 1.0)")
    ap.add_argument("--sensor", choices=sorted(PROFILES), default="wads64", help="sensor profile (default wads64)")
    ap.add_argument("--seed", type=_seed, default=0, help="base seed, a whole number >= 0 (default 0)")
    ap.add_argument("--dual-returns", choices=["auto", "on", "off"], default="auto",
                    help="dual returns with exact duplicates (auto = the sensor's mode)")
    try:
        args = ap.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad value (2, message already printed)
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"snowbench synth: error: --out {out} exists and is not a folder", file=sys.stderr)
        return 2
    dual = {"auto": None, "on": True, "off": False}[args.dual_returns]
    try:
        paths = write_semantickitti(out, args.scans, args.snowfall_mmh, args.sensor, args.seed, dual)
    except (OSError, ValueError) as exc:
        print(f"snowbench synth: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {len(paths)} scans to {out / 'sequences'} ({args.sensor}, snowfall "
          f"{', '.join(f'{r:g}' for r in args.snowfall_mmh)} mm/h, seed {args.seed})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(synth_main())
