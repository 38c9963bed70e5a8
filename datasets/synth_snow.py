"""Falling-snow particle model for the synthetic generator (physics: docs/synthetic.md#generator-model-physics-and-constants).

Snowfall rate S (mm/h, liquid-water equivalent) -> exponential particle size distribution of
melted diameters (Gunn & Marshall 1958 or Sekhon & Srivastava 1970) -> snowflake diameters
(mass conservation with an effective flake density) -> a Poisson process of particles in
every beam's footprint volume, thinned exactly to the particles the receiver can detect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from snowbench.errors import ConfigError

__all__ = ["PSD", "snow_psd", "BeamModel", "SnowSampler", "MIN_SNOWFALL_MMH"]

RHO_WATER_G_CM3 = 1.0
# Smallest snowfall rate the exponential fits are evaluated at (S^-0.87 and friends blow up
# as S -> 0; below 1e-3 mm/h snow is physically negligible). Pass 0 for no snow.
MIN_SNOWFALL_MMH = 1e-3


@dataclass(frozen=True)
class PSD:
    """Exponential size distribution N(D) = n0 * exp(-lam * D) of *snowflake* diameters.

    n0 in m^-3 mm^-1, lam in mm^-1, D in mm.
    """

    n0_m3_mm: float
    lam_per_mm: float

    @property
    def number_m3(self) -> float:
        """Total number concentration, m^-3 (integral of N over D >= 0)."""
        return self.n0_m3_mm / self.lam_per_mm

    def extinction_per_m(self, q_ext: float = 2.0) -> float:
        """Extinction coefficient alpha = q_ext * integral(pi D^2 / 4 * N(D) dD), 1/m.

        For an exponential N the integral of D^2 N is 2 n0 / lam^3 (mm^2 m^-3 -> 1e-6 m^2).
        q_ext = 2 is the large-particle limit of the extinction efficiency (D >> 905 nm).
        """
        return q_ext * np.pi / 4.0 * 2.0 * self.n0_m3_mm / self.lam_per_mm ** 3 * 1e-6


def snow_psd(snowfall_mmh: float, model: str = "gunn-marshall", flake_density_g_cm3: float = 0.1) -> PSD:
    """PSD of snowflake diameters for a snowfall rate (mm/h liquid-water equivalent).

    Melted-diameter fits (N0 in m^-3 mm^-1, Lambda in cm^-1 as published, converted here):

    - ``gunn-marshall`` (Gunn & Marshall 1958, J. Meteorol. 15:452): N0 = 3.8e3 S^-0.87,
      Lambda = 25.5 S^-0.48 cm^-1.
    - ``sekhon-srivastava`` (Sekhon & Srivastava 1970, J. Atmos. Sci. 27:299):
      N0 = 2.5e3 S^-0.94, Lambda = 22.9 S^-0.45 cm^-1.

    (Coefficients as quoted in the LiDAR-weather literature; **unverified** against the
    original papers.) A melted drop of diameter Dm comes from a flake of diameter
    Ds = Dm * (rho_w / rho_s)^(1/3); substituting keeps the distribution exponential with
    n0_s = N0 / f and lam_s = Lambda / f, f = (rho_w / rho_s)^(1/3).
    """
    s = float(snowfall_mmh)
    if not np.isfinite(s) or s < MIN_SNOWFALL_MMH:
        raise ConfigError(f"snowfall_mmh must be a number of mm/h >= {MIN_SNOWFALL_MMH:g} (0 = no snow: "
                         f"skip the size distribution), got {snowfall_mmh!r}")
    if model == "gunn-marshall":
        n0, lam_cm = 3.8e3 * s ** -0.87, 25.5 * s ** -0.48
    elif model == "sekhon-srivastava":
        n0, lam_cm = 2.5e3 * s ** -0.94, 22.9 * s ** -0.45
    else:
        raise ConfigError(f"unknown particle size distribution {model!r}; use 'gunn-marshall' or 'sekhon-srivastava'")
    if not 0 < flake_density_g_cm3 <= RHO_WATER_G_CM3:
        raise ConfigError(f"flake_density_g_cm3 must be in (0, 1], got {flake_density_g_cm3!r}")
    f = (RHO_WATER_G_CM3 / flake_density_g_cm3) ** (1.0 / 3.0)
    return PSD(n0_m3_mm=n0 / f, lam_per_mm=lam_cm / 10.0 / f)


@dataclass(frozen=True)
class BeamModel:
    """Beam footprint and receiver overlap.

    ``exit_radius_m`` w0 and full divergences (rad) give an elliptical footprint of area
    A(r) = pi (w0 + r th_h / 2)(w0 + r th_v / 2). ``overlap_m``: biaxial transmitter/receiver
    overlap O(r) = 1 - exp(-(r / overlap_m)^overlap_power) (0 at the window, -> 1 far away).
    """

    exit_radius_m: float = 0.006
    divergence_h_rad: float = 3.0e-3
    divergence_v_rad: float = 1.5e-3
    overlap_m: float = 3.0
    overlap_power: float = 2.0

    def area_m2(self, r: np.ndarray) -> np.ndarray:
        w0 = self.exit_radius_m
        return np.pi * (w0 + 0.5 * r * self.divergence_h_rad) * (w0 + 0.5 * r * self.divergence_v_rad)

    def overlap(self, r: np.ndarray) -> np.ndarray:
        return -np.expm1(-(np.asarray(r, dtype=np.float64) / self.overlap_m) ** self.overlap_power)


class SnowSampler:
    """Poisson particles along beams, restricted to the detectable ones.

    A particle of diameter D (mm) at range r returns the power (same normalised units as a
    target, rho cos(i) / r^2)

        P = rho_p * min(1, sigma / A(r)) * O(r) * exp(-2 alpha r) / r^2,  sigma = pi D^2 / 4,

    so it is detected iff D >= D_min(r) with D_min from P = P_th. The particles with centres
    in the footprint form a Poisson process of intensity A(r) N(D) per metre and per mm of D;
    keeping only D >= D_min(r) thins it exactly to intensity
    lambda(r) = A(r) n0 / lam * exp(-lam D_min(r)) per metre, and given r the excess
    D - D_min(r) is Exp(lam) (the exponential is memoryless).
    """

    def __init__(self, psd: PSD, beam: BeamModel, rho_particle: float, p_threshold: float,
                 alpha_per_m: float, r_max_m: float = 60.0, dr_m: float = 0.02) -> None:
        self.psd, self.beam, self.rho_p, self.p_th, self.alpha = psd, beam, rho_particle, p_threshold, alpha_per_m
        r = np.arange(dr_m, r_max_m + dr_m, dr_m)                       # (G,) range grid, m
        area = beam.area_m2(r)
        gain = rho_particle * beam.overlap(r) * np.exp(-2.0 * alpha_per_m * r) / r ** 2  # power of a full-beam particle
        with np.errstate(divide="ignore", invalid="ignore"):
            frac_min = p_threshold / gain                                # sigma/A needed
            d_min_mm = np.sqrt(4.0 / np.pi * frac_min * area) * 1e3
        ok = frac_min <= 1.0
        lam = np.where(ok, area * psd.number_m3 * np.exp(-psd.lam_per_mm * np.where(ok, d_min_mm, 0.0)), 0.0)
        self.r_grid = np.concatenate([[0.0], r])                        # (G+1,)
        self.d_min_grid = np.concatenate([[np.inf], np.where(ok, d_min_mm, np.inf)])
        self.lam_grid = np.concatenate([[0.0], lam])                    # (G+1,) per metre
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (lam[1:] + lam[:-1]) * dr_m)])
        self.cum_grid = np.concatenate([[0.0], cum])                    # (G+1,) expected count up to r
        self.r_max = float(r[-1])

    def expected_count(self, r_end: np.ndarray) -> np.ndarray:
        """Expected number of detectable particles in (0, r_end] along one beam."""
        return np.interp(np.minimum(r_end, self.r_max), self.r_grid, self.cum_grid)

    def sample(self, r_end: np.ndarray, rng: np.random.Generator):
        """Particles in front of each beam's target (``r_end`` (N,), inf = open sky).

        Returns (beam, r, power, frac): particle beam index (K,) int64, range (K,) m, received
        power (K,) and intercepted fraction of the footprint (K,).
        """
        mu = self.expected_count(r_end)                                 # (N,)
        k = rng.poisson(mu)
        beam = np.repeat(np.arange(len(r_end)), k)                     # (K,)
        u = rng.random(len(beam)) * mu[beam]
        r = np.interp(u, self.cum_grid, self.r_grid)                    # inverse CDF of the intensity
        r = np.clip(r, 1e-3, None)
        d_min = np.interp(r, self.r_grid[1:], self.d_min_grid[1:])
        d_mm = d_min + rng.exponential(1.0 / self.psd.lam_per_mm, len(beam))
        area = self.beam.area_m2(r)
        frac = np.minimum(1.0, np.pi / 4.0 * (d_mm * 1e-3) ** 2 / area)
        power = self.rho_p * frac * self.beam.overlap(r) * np.exp(-2.0 * self.alpha * r) / r ** 2
        return beam, r, power, frac
