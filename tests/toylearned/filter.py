"""The filter: loads weights in ``prepare``, scores points with :mod:`toylearned.inference`."""

from __future__ import annotations

import numpy as np

from snowbench.base import FilterCard, FilterParamError, SnowFilter


class ToyLearned(SnowFilter):
    """A per-point logistic model (tests only).

    Parameters
    ----------
    weights : str
        Checkpoint written by :func:`toylearned.train.train` (no default: nothing is shipped).
    threshold : float
        Snow iff probability > threshold (default 0.5, the sigmoid's natural cut; unitless).
    """

    score_is_free = True
    card = FilterCard(name="toylearned", title="Toy learned", family="learned", citation="tests only",
                      inputs=("intensity",), requires_training=True)

    def __init__(self, weights: str = "", threshold: float = 0.5) -> None:
        self.weights = weights
        self.threshold = threshold

    def validate_params(self) -> None:
        if not 0.0 <= float(self.threshold) <= 1.0:
            raise FilterParamError(f"toylearned: threshold must be in [0, 1], got {self.threshold!r}")

    def prepare(self) -> None:
        from toylearned.model import load_model

        if getattr(self, "loaded_from_", None) != self.weights:
            self.net_, _ = load_model(self.weights)
            self.loaded_from_ = self.weights

    def _score(self, scan) -> np.ndarray:
        from toylearned.inference import probabilities

        self.prepare()
        return probabilities(self.net_, scan)

    def _predict(self, scan) -> np.ndarray:
        return self._score(scan) > float(self.threshold)
