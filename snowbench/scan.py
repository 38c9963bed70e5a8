"""The Scan value object: one LiDAR sweep with optional per-point ground truth.

Arrays are stored as read-only views (no copy), so a filter that tries to write into its
input fails loudly instead of corrupting the benchmark.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from snowbench.errors import ConfigError, InputError, SnowbenchError
from snowbench.sensors import INTENSITY_SCALES, SensorProfile

__all__ = ["Scan", "SNOW", "NOT_SNOW", "IGNORED", "ScanError", "index_dtype"]

# Ground-truth encoding of Scan.label (int8).
SNOW = 1
NOT_SNOW = 0
IGNORED = -1


class ScanError(SnowbenchError, ValueError):
    """A scan's arrays are malformed (shape, dtype, non-finite values, mismatched lengths)."""


_INT32_MAX = np.iinfo(np.int32).max


def index_dtype(n: int) -> np.dtype:
    """The dtype of the index maps of a scan of ``n`` raw points (``meta["raw_index"]`` and
    ``meta["raw_inverse"]``): int32 while every index ``0..n-1`` fits (``n <= 2**31``), else int64.

    The smallest signed type that holds a point index of any real scan; NumPy indexes with an
    int32 array exactly as with an ``np.intp`` one, and the scan cache stores half the bytes.
    """
    return np.dtype(np.int32) if int(n) - 1 <= _INT32_MAX else np.dtype(np.int64)


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


def _as_float32(name: str, a: Any, source: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype.kind not in "fiu":
        raise ScanError(f"scan {source!r}: {name} must be numeric, got dtype {arr.dtype}")
    if arr.dtype != np.float32:
        arr = arr.astype(np.float32)
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ScanError(f"scan {source!r}: {name} has {bad} non-finite value(s) (NaN or inf); drop or repair them before building a Scan")
    return arr


def _checked_per_point(name: str, a: Any, n: int, source: str) -> np.ndarray:
    """A read-only (n,) float32 view of a per-point float array (intensity, reflectivity)."""
    arr = _as_float32(name, a, source)
    if arr.shape != (n,):
        raise ScanError(f"scan {source!r}: {name} must have shape ({n},) to match xyz, got {arr.shape}")
    return _readonly(arr)


def _checked_ring(a: Any, n: int, source: str) -> np.ndarray:
    """A read-only (n,) int16 view of the ring indices."""
    ring = np.asarray(a)
    if ring.dtype.kind not in "iu":
        raise ScanError(f"scan {source!r}: ring must be integer, got dtype {ring.dtype}")
    if ring.shape != (n,):
        raise ScanError(f"scan {source!r}: ring must have shape ({n},), got {ring.shape}")
    return _readonly(ring.astype(np.int16, copy=False))


def _checked_label(a: Any, n: int, source: str) -> np.ndarray:
    """A read-only (n,) int8 view of the ground truth (1 snow, 0 not snow, -1 ignored)."""
    lab = np.asarray(a)
    if lab.shape != (n,):
        raise ScanError(f"scan {source!r}: label must have shape ({n},) to match xyz, got {lab.shape}")
    if lab.dtype == bool:
        lab = lab.astype(np.int8)
    if lab.dtype.kind not in "iu":
        raise ScanError(f"scan {source!r}: label must be integer or bool, got dtype {lab.dtype}")
    if lab.size and not np.isin(lab, (SNOW, NOT_SNOW, IGNORED)).all():
        raise ScanError(f"scan {source!r}: label values must be 1 (snow), 0 (not snow) or -1 (ignored)")
    return _readonly(lab.astype(np.int8, copy=False))


@dataclass(frozen=True, eq=False)
class Scan:
    """One sweep of a spinning LiDAR.

    Attributes
    ----------
    xyz : (N, 3) float32
        Cartesian coordinates in the sensor frame, metres. float64 input is cast to float32.
    intensity : (N,) float32 or None
        Return intensity on the scale named by ``intensity_scale``.
    intensity_scale : str
        ``"raw255"`` (whole numbers 0..255) or ``"unit"`` ([0, 1]).
    ring : (N,) int16 or None
        Laser index into the profile's ascending ring table.
    reflectivity : (N,) float32 or None
        Calibrated reflectivity where the sensor has it (WADS and VLP-32C do not).
    label : (N,) int8 or None
        Ground truth: 1 = snow (WADS 110), 0 = not snow (111 accumulated snow included),
        -1 = ignored (not scored).
    profile : SensorProfile or None
        The sensor that produced the scan.
    source_id : str
        Stable identifier, e.g. ``"wads/36/042223"``.
    meta : dict
        Free-form facts about the scan (raw point count, de-duplication index map, ...).
    """

    xyz: np.ndarray
    intensity: np.ndarray | None = None
    intensity_scale: str = "raw255"
    ring: np.ndarray | None = None
    reflectivity: np.ndarray | None = None
    label: np.ndarray | None = None
    profile: SensorProfile | None = None
    source_id: str = "scan"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        src = self.source_id
        xyz = _as_float32("xyz", self.xyz, src)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ScanError(f"scan {src!r}: xyz must have shape (N, 3), got {xyz.shape}")
        n = xyz.shape[0]
        object.__setattr__(self, "xyz", _readonly(xyz))
        if self.intensity_scale not in INTENSITY_SCALES:
            raise ScanError(f"scan {src!r}: intensity_scale must be one of {INTENSITY_SCALES}, got {self.intensity_scale!r}")
        for name in ("intensity", "reflectivity"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _checked_per_point(name, getattr(self, name), n, src))
        if self.ring is not None:
            object.__setattr__(self, "ring", _checked_ring(self.ring, n, src))
        if self.label is not None:
            object.__setattr__(self, "label", _checked_label(self.label, n, src))
        if self.profile is not None and not isinstance(self.profile, SensorProfile):
            raise ScanError(f"scan {src!r}: profile must be a SensorProfile, got {type(self.profile).__name__}")

    # --- conveniences -------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def __repr__(self) -> str:
        have = [n for n in ("intensity", "ring", "reflectivity", "label") if getattr(self, n) is not None]
        prof = self.profile.name if self.profile else None
        return f"Scan({self.source_id!r}, n={len(self)}, fields={have}, profile={prof})"

    @property
    def has_labels(self) -> bool:
        return self.label is not None

    @property
    def range(self) -> np.ndarray:
        """3-D range r = sqrt(x^2 + y^2 + z^2), metres."""  # (N,) float32
        return np.sqrt(np.einsum("ij,ij->i", self.xyz, self.xyz, dtype=np.float32))

    @property
    def range_xy(self) -> np.ndarray:
        """Horizontal range r_xy = sqrt(x^2 + y^2), metres."""  # (N,) float32
        xy = self.xyz[:, :2]
        return np.sqrt(np.einsum("ij,ij->i", xy, xy, dtype=np.float32))

    def intensity_as(self, scale: str) -> np.ndarray:
        """Intensity converted to ``scale`` ("raw255" or "unit")."""  # (N,) float32
        if self.intensity is None:
            raise ScanError(f"scan {self.source_id!r} has no intensity")
        if scale == self.intensity_scale:
            return self.intensity
        if scale == "unit":
            return (self.intensity / np.float32(255.0)).astype(np.float32)
        if scale == "raw255":
            return (self.intensity * np.float32(255.0)).astype(np.float32)
        raise ConfigError(f"unknown intensity scale {scale!r}; use one of {INTENSITY_SCALES}")

    def subset(self, index: np.ndarray) -> Scan:
        """A new Scan with the points selected by a boolean mask or an index array, in that order."""
        idx = np.asarray(index)

        def take(a):
            return None if a is None else np.asarray(a)[idx]

        return Scan(
            xyz=self.xyz[idx], intensity=take(self.intensity), intensity_scale=self.intensity_scale,
            ring=take(self.ring), reflectivity=take(self.reflectivity), label=take(self.label),
            profile=self.profile, source_id=self.source_id, meta=dict(self.meta),
        )

    def without(self, *fields: str) -> Scan:
        """A copy with optional fields dropped (e.g. ``scan.without("intensity")``)."""
        return replace(self, **{f: None for f in fields})

    def with_(self, **changes) -> Scan:
        """A copy with some fields changed; the result is validated again."""
        return replace(self, **changes)

    def remove_snow(self, is_snow: np.ndarray) -> Scan:
        """The points a filter keeps (``~is_snow``), in input order."""
        mask = np.asarray(is_snow, dtype=bool)
        if mask.shape != (len(self),):
            raise InputError(f"mask shape {mask.shape} does not match scan {self.source_id!r} with {len(self)} points")
        return self.subset(~mask)
