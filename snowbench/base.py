"""The filter interface.

A filter takes a :class:`~snowbench.scan.Scan` and returns a boolean mask, ``True`` = snow,
one entry per input point, in input order. It never drops, reorders or changes points.

Writing a filter
----------------
Subclass :class:`SnowFilter`, give it a :class:`FilterCard`, take every hyperparameter as an
explicit keyword argument with a default (units in the name, stored unchanged, no work in
``__init__``), and implement ``_predict(scan)``. Thresholdable filters also implement
``_score(scan)`` (higher = more snow-like). State learned by ``fit``/``load`` ends in ``_``.

The public ``predict_snow``/``score_snow`` wrap those hooks: they validate parameters, check
that the scan carries the inputs the card requires, short-cut empty scans, and verify that the
returned mask has the right dtype and shape and the score the right shape and only finite
values (:func:`check_outputs`, which the runner also applies to whatever a filter returns).
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np

from snowbench.errors import SnowbenchError
from snowbench.scan import Scan

__all__ = [
    "FilterCard",
    "SnowFilter",
    "MissingInputError",
    "FilterParamError",
    "NotFittedError",
    "FilterOutputError",
    "check_mask",
    "check_score",
    "check_outputs",
    "params_hash",
]


class MissingInputError(SnowbenchError, ValueError):
    """The scan lacks an input the filter needs (e.g. intensity)."""


class FilterParamError(SnowbenchError, ValueError):
    """A hyperparameter is out of range or of the wrong type."""


class NotFittedError(SnowbenchError, RuntimeError):
    """A filter that needs training or weights was used before ``fit``/``load``."""


class FilterOutputError(SnowbenchError, ValueError):
    """A filter returned a score holding NaN or infinity (a fault of the filter, on that scan)."""


def check_mask(name: str, mask, n: int) -> np.ndarray:
    """``mask`` as an array, after checking it is bool of shape ``(n,)`` (TypeError naming the
    filter ``name`` otherwise)."""
    mask = np.asarray(mask)
    if mask.dtype != bool or mask.shape != (n,):
        raise TypeError(f"{name}: the mask must be a bool array of shape ({n},), got {mask.dtype} {mask.shape}")
    return mask


def check_score(name: str, score, n: int) -> np.ndarray:
    """``score`` as float32, after checking it is a real number array of shape ``(n,)``
    (TypeError otherwise) whose values are all finite once in float32
    (:class:`FilterOutputError` with the count and the first index otherwise)."""
    score = np.asarray(score)
    if score.dtype.kind not in "biuf":
        raise TypeError(f"{name}: the score must be a float32 array of shape ({n},), got dtype {score.dtype}")
    if score.shape != (n,):
        raise TypeError(f"{name}: the score must have shape ({n},), got {score.shape}")
    with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf, refused below
        score = score.astype(np.float32, copy=False)
    if np.isfinite(score).all():
        return score
    bad = np.flatnonzero(~np.isfinite(score))
    raise FilterOutputError(f"{name}: the score holds {bad.size} non-finite value(s) (NaN or inf) of {n}, "
                            f"first at point {int(bad[0])} ({score[bad[0]]})")


def check_outputs(name: str, mask, score, n: int) -> tuple[np.ndarray, np.ndarray | None]:
    """``(mask, score)`` checked by :func:`check_mask` and, unless None, :func:`check_score`."""
    return check_mask(name, mask, n), (None if score is None else check_score(name, score, n))


@dataclass(frozen=True)
class FilterCard:
    """Metadata card of a filter.

    Attributes
    ----------
    name : str
        Registry name (``"dror"``).
    title : str
        Human name as papers print it (``"DROR"``).
    citation : str
        Paper reference; ``code`` names the official implementation.
    inputs : tuple of str
        Scan fields required besides xyz (``("intensity",)``, ``("ring", "profile")``).
    family : str
        ``"baseline"``, ``"classical"`` or ``"learned"``.
    requires_training : bool
        Needs ``fit`` or shipped weights.
    deterministic : bool
        Same input, same mask (seeded filters count as deterministic).
    permutation_equivariant : bool
        ``f(scan[perm]) == f(scan)[perm]``; False for range-image models (pixel collisions).
    devices : tuple of str
        Where it can run (``("cpu",)``, ``("cpu", "cuda")``).
    training_datasets : tuple of str
        What the shipped weights saw (marks in-domain scores).
    seen_data : tuple of snowbench.seen.SeenData
        Labelled or unlabelled scans that justified a default (which parameter, which scans,
        what was read); runs mark rows evaluated on them (:mod:`snowbench.seen`).
    version : str
        Bump when outputs change on purpose; goldens are keyed by it.
    """

    name: str
    title: str
    citation: str = ""
    code: str = ""
    inputs: tuple[str, ...] = ()
    family: str = "classical"
    requires_training: bool = False
    deterministic: bool = True
    permutation_equivariant: bool = True
    devices: tuple[str, ...] = ("cpu",)
    training_datasets: tuple[str, ...] = ()
    seen_data: tuple = ()
    version: str = "1"
    notes: str = ""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["seen_data"] = [r.to_dict() for r in self.seen_data]
        return d


def _jsonable(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in sorted(v.items())}
    return v


def params_hash(name: str, params: dict, version: str = "1") -> str:
    """Stable 12-hex-digit hash of a filter configuration (name, card version, params)."""
    blob = json.dumps({"name": name, "version": version, "params": _jsonable(params)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _param_errors(validate):
    """``validate`` (a subclass's ``validate_params``) with a plain ``ValueError`` said as a
    :class:`FilterParamError` naming the filter: a third-party plugin that rejects a value its
    own way still gets a one-line "bad parameter" error, not an internal error."""

    @functools.wraps(validate)
    def validate_params(self) -> None:
        try:
            validate(self)
        except SnowbenchError:
            raise
        except ValueError as exc:
            name = self.card.name
            msg = str(exc) or type(exc).__name__
            raise FilterParamError(msg if msg.startswith(name) else f"{name}: {msg}") from exc

    validate_params._param_errors = True
    return validate_params


class SnowFilter:
    """Base class of every snow filter (see the module docstring)."""

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("validate_params")
        if own is not None and not getattr(own, "_param_errors", False):
            cls.validate_params = _param_errors(own)

    card: ClassVar[FilterCard] = FilterCard(name="base", title="base")

    #: True when ``_predict_and_score`` yields the score as a by-product of the mask, at about
    #: the mask's cost. Runs then time ``predict_with_score`` as the one call per scan (the
    #: timed figure includes the score); otherwise the mask call alone is timed and the score
    #: is a second, untimed pass.
    score_is_free: ClassVar[bool] = False

    #: True when the filter calls numba kernels (its own, or snowbench's kNN and range-image
    #: projection). A run with such a filter has the process executor's workers load numba's
    #: one-time start-up (about 1 s on a 2-core machine) before they say they are ready, while
    #: the coordinator is still busy, instead of in the first unit's warm-up call. A hint for
    #: speed only: a filter that uses numba without it still works.
    uses_numba: ClassVar[bool] = False

    # ---- parameters (scikit-learn style) -------------------------------------------------
    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        names = []
        for p in sig.parameters.values():
            if p.name == "self":
                continue
            if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                raise TypeError(f"{cls.__name__}.__init__ must list its hyperparameters explicitly (no *args/**kwargs)")
            names.append(p.name)
        return sorted(names)

    def get_params(self) -> dict:
        """Hyperparameters as given to ``__init__`` (round-trips: ``type(f)(**f.get_params())``)."""
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params) -> SnowFilter:
        valid = set(self._param_names())
        for k, v in params.items():
            if k not in valid:
                raise FilterParamError(
                    f"{self.card.name}: unknown parameter {k!r}; valid parameters: {', '.join(sorted(valid)) or '(none)'}"
                )
            setattr(self, k, v)
        return self

    def params_hash(self) -> str:
        return params_hash(self.card.name, self.get_params(), self.card.version)

    def validate_params(self) -> None:
        """Raise :class:`FilterParamError` for out-of-range parameters. Override to add checks."""

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    # ---- inputs ---------------------------------------------------------------------------
    def check_inputs(self, scan: Scan) -> None:
        if not isinstance(scan, Scan):
            raise TypeError(f"{self.card.name}: expected a snowbench Scan, got {type(scan).__name__}")
        for name in self.card.inputs:
            if getattr(scan, name, None) is None:
                raise MissingInputError(
                    f"{self.card.name} needs scan.{name}, but scan {scan.source_id!r} has none"
                    + (" (this filter thresholds intensity)" if name == "intensity" else "")
                )

    # ---- prediction -----------------------------------------------------------------------
    @property
    def has_score(self) -> bool:
        """True when the filter gives a per-point snow score (can be thresholded)."""
        cls = type(self)
        return cls._score is not SnowFilter._score or cls._predict_and_score is not SnowFilter._predict_and_score

    def _checked_mask(self, mask, n: int) -> np.ndarray:
        return check_mask(self.card.name, mask, n)

    def _checked_score(self, score, n: int) -> np.ndarray:
        return check_score(self.card.name, score, n)

    def _begin(self, scan: Scan) -> int:
        self.validate_params()
        self.check_inputs(scan)
        return len(scan)

    def predict_snow(self, scan: Scan) -> np.ndarray:
        """Boolean mask (N,), True = snow, in input order."""
        n = self._begin(scan)
        if n == 0:
            return np.zeros(0, dtype=bool)
        return self._checked_mask(self._predict(scan), n)

    def score_snow(self, scan: Scan) -> np.ndarray:
        """Per-point snow score (N,) float32, higher = more snow-like."""
        if not self.has_score:
            raise NotImplementedError(f"{self.card.name} gives no per-point score")
        n = self._begin(scan)
        if n == 0:
            return np.zeros(0, dtype=np.float32)
        return self._checked_score(self._score(scan), n)

    def predict_with_score(self, scan: Scan) -> tuple[np.ndarray, np.ndarray | None]:
        """Mask and score (None without one) from one pass, for filters that share the work
        through ``_predict_and_score``."""
        n = self._begin(scan)
        if n == 0:
            return np.zeros(0, dtype=bool), (np.zeros(0, dtype=np.float32) if self.has_score else None)
        mask, score = self._predict_and_score(scan)
        return self._checked_mask(mask, n), (None if score is None else self._checked_score(score, n))

    # Hooks: implement ``_predict`` (and ``_score`` for thresholdable filters), or
    # ``_predict_and_score`` when both come from one computation; the others derive from it.
    def _predict(self, scan: Scan) -> np.ndarray:
        if type(self)._predict_and_score is not SnowFilter._predict_and_score:
            return self._predict_and_score(scan)[0]
        raise NotImplementedError(f"{type(self).__name__} must implement _predict(scan)")

    def _score(self, scan: Scan) -> np.ndarray:
        if type(self)._predict_and_score is not SnowFilter._predict_and_score:
            return self._predict_and_score(scan)[1]
        raise NotImplementedError(f"{type(self).__name__} gives no score")

    def _predict_and_score(self, scan: Scan) -> tuple[np.ndarray, np.ndarray | None]:
        return self._predict(scan), (self._score(scan) if self.has_score else None)

    # ---- lifecycle hooks ------------------------------------------------------------------
    @classmethod
    def check_available(cls) -> None:
        """Raise ImportError (saying how to install it) when a runtime dependency is missing.

        Called by ``snowbench list`` and before a run, not on import, so that listing stays
        light; a filter that needs an optional library (Open3D) overrides it."""

    def prepare(self) -> None:
        """Load weights or other heavy state before timing starts (default: nothing)."""

    def reset(self) -> None:
        """Forget state carried across frames (D-LIOR); called at each new sequence."""

    def seen_data(self) -> tuple:
        """Scans this configuration saw (:class:`snowbench.seen.SeenData`): the card's records;
        learned filters add their checkpoint's ``provenance["seen"]`` once ``prepare()`` ran."""
        return tuple(self.card.seen_data)

    @property
    def device(self) -> str:
        return "cpu"

