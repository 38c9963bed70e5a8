"""Trivial baselines that bound every metric and exercise the evaluator.

- ``none``: flags nothing (recall 0; precision undefined).
- ``all``: flags everything (recall 1; precision = snow prevalence).
- ``random``: flags each point with probability ``snow_probability``, seeded per scan from
  ``seed`` and the scan's source id, so results do not depend on scan order or on the worker
  that ran the scan.
"""

from __future__ import annotations

import zlib

import numpy as np

from snowbench.base import FilterCard, FilterParamError, SnowFilter

__all__ = ["NoneFilter", "AllFilter", "RandomFilter"]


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
