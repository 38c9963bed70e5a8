"""Trivial baselines that bound every metric and exercise the evaluator.

- ``none``: flags nothing (recall 0; precision undefined).
- ``all``: flags everything (recall 1; precision = snow prevalence).
- ``random``: flags each point with probability ``snow_probability``, seeded per scan from
  ``seed`` and the scan's source id, so results do not depend on scan order or on the worker
  that ran the scan.
- ``zero_intensity``: flags points of intensity ``<= max_intensity`` (default 0) closer than
  ``max_range_m`` (default 10 m) to the sensor. Not a method: a reference for a property of
  WADS snow (almost all of it returns intensity 0 and lies near the sensor), so that a filter
  that does not beat it shows as such in every table.
"""

from __future__ import annotations

import zlib

import numpy as np

from snowbench.base import FilterCard, FilterParamError, SnowFilter
from snowbench.seen import WADS_MINI_ALL, WADS_MINI_FINGERPRINT, SeenData, defaults_in_use

__all__ = ["NoneFilter", "AllFilter", "RandomFilter", "ZeroIntensityFilter", "ZERO_INTENSITY_DEFAULTS_SEEN"]


class NoneFilter(SnowFilter):
    """Flags no point as snow (lower bound of recall)."""

    card = FilterCard(name="none", title="None (keep all)", family="baseline",
                      citation="trivial baseline", notes="recall = 0; precision undefined")

    def __init__(self) -> None:
        pass

    def _predict(self, scan):
        return np.zeros(len(scan), dtype=bool)


class AllFilter(SnowFilter):
    """Flags every point as snow (recall 1, precision = snow prevalence)."""

    card = FilterCard(name="all", title="All (remove all)", family="baseline", citation="trivial baseline")

    def __init__(self) -> None:
        pass

    def _predict(self, scan):
        return np.ones(len(scan), dtype=bool)


class RandomFilter(SnowFilter):
    """Flags each point independently with probability ``snow_probability``.

    Parameters
    ----------
    snow_probability : float
        Probability in [0, 1] that a point is flagged (default 0.5, unitless).
    seed : int
        Base seed; the generator of each scan is seeded by (seed, crc32(source_id)).
    """

    card = FilterCard(name="random", title="Random", family="baseline", citation="trivial baseline",
                      # draws follow point order, so a permuted scan gets other draws
                      permutation_equivariant=False)

    def __init__(self, snow_probability: float = 0.5, seed: int = 0) -> None:
        self.snow_probability = snow_probability
        self.seed = seed

    def validate_params(self) -> None:
        p = self.snow_probability
        if not isinstance(p, (int, float)) or not 0.0 <= float(p) <= 1.0:
            raise FilterParamError(f"random: snow_probability must be in [0, 1], got {p!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise FilterParamError(f"random: seed must be an integer >= 0 (numpy seeds are non-negative), got {self.seed!r}")

    def _rng(self, scan):
        return np.random.default_rng([int(self.seed), zlib.crc32(scan.source_id.encode())])

    def _score(self, scan):
        return self._rng(scan).random(len(scan)).astype(np.float32)

    score_is_free = True  # the mask thresholds the score: one draw gives both

    def _predict_and_score(self, scan):
        score = self._score(scan)
        return score >= np.float32(1.0 - float(self.snow_probability)), score

    def _predict(self, scan):
        return self._score(scan) >= np.float32(1.0 - float(self.snow_probability))


# Where the zero_intensity defaults come from: (param, default, record); a record applies only
# while its parameter keeps that default (snowbench.seen.defaults_in_use).
ZERO_INTENSITY_DEFAULTS_SEEN = (
    ("max_intensity", 0.0,
     SeenData("wads", WADS_MINI_ALL, "label_statistics", "calibrated",
              "max_intensity=0 read off the label statistics of all 12 wads-mini frames (98.5 % of snow points have intensity 0, "
              "4.0 % of the other points); not tuned by score, not held out", WADS_MINI_FINGERPRINT)),
    ("max_range_m", 10.0,
     SeenData("wads", WADS_MINI_ALL, "label_statistics", "calibrated",
              "max_range_m=10 read off the label statistics of all 12 wads-mini frames (snow range median 6.6 m, 91.7 % of snow "
              "within 10 m); a round number, not tuned by score, not held out", WADS_MINI_FINGERPRINT)),
)


class ZeroIntensityFilter(SnowFilter):
    """Flags points of intensity ``<= max_intensity`` within ``max_range_m`` of the sensor.

    A dataset-property reference, not a snow-removal method: in WADS almost every falling-snow
    point returns intensity 0 and lies within about 10 m of the sensor, so this one-line rule
    scores well there, and a filter that does not beat it has learned little beyond that
    property. On sensors whose snow returns carry real intensity (e.g. CADC's VLP-32C) it
    simply flags few points.

    Parameters
    ----------
    max_intensity : float
        Flag points whose intensity, on the raw 0-255 scale (``scan.intensity_as("raw255")``;
        unit-scale intensity is multiplied by 255), is at most this value (default 0, raw
        0-255 units). Origin: label statistics of the 12 wads-mini frames (WADS sequence 36),
        where 98.5 % of snow points have intensity 0 against 4.0 % of the other points.
    max_range_m : float
        Flag only points whose 3-D range from the sensor origin, sqrt(x² + y² + z²), is
        strictly below this (default 10, metres). Origin: the same label statistics (snow
        range median 6.6 m; 91.7 % of snow points within 10 m); a round number, not a tuned one.
    """

    card = FilterCard(name="zero_intensity", title="zero_intensity", family="baseline", inputs=("intensity",),
                      citation="dataset-property reference (this project), not a published method",
                      notes="dataset-property reference, not a method: removes intensity <= max_intensity within "
                            "max_range_m; its WADS defaults were read off wads-mini label statistics",
                      seen_data=tuple(r for _, _, r in ZERO_INTENSITY_DEFAULTS_SEEN))

    def __init__(self, max_intensity: float = 0.0, max_range_m: float = 10.0) -> None:
        self.max_intensity = max_intensity
        self.max_range_m = max_range_m

    def seen_data(self) -> tuple:
        """The card's records whose parameter keeps its default."""
        return defaults_in_use(self, ZERO_INTENSITY_DEFAULTS_SEEN)

    def validate_params(self) -> None:
        for name in ("max_intensity", "max_range_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise FilterParamError(f"zero_intensity: {name} must be a finite number, got {v!r}")
        if self.max_range_m <= 0:
            raise FilterParamError(f"zero_intensity: max_range_m must be > 0 metres, got {self.max_range_m!r}")

    def _predict(self, scan):
        xyz = scan.xyz.astype(np.float64)
        r2 = np.einsum("ij,ij->i", xyz, xyz)  # squared 3-D range, m², in float64
        return (scan.intensity_as("raw255") <= np.float32(self.max_intensity)) & (r2 < float(self.max_range_m) ** 2)
