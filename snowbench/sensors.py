"""Sensor profiles: the facts about a LiDAR that filters and projections need.

A profile carries the horizontal (azimuth) resolution, the ring elevation table, the mounting
height, the maximum range and the intensity scale. Filters read these from ``scan.profile``
instead of hard-coding WADS constants, so a run on CADC (VLP-32C) never silently uses the
WADS sensor's numbers.

Sources
-------
- WADS-64: 64 rings, non-uniform elevations from -24.937 deg to +14.842 deg, 0.2 deg azimuth
  step (1800 firings per turn), 10 Hz, dual return (docs/sources.md#wads; ring table as in
  LiSnowNet ``tools/datasets/wads.py``, matched by the real files).
- VLP-32C: Velodyne VLP-32C data sheet, 32 rings from -25 deg to +15 deg, 0.2 deg at 600 rpm.
- generic: :func:`estimate_profile` measures a profile from scans of an unknown sensor (rings by
  clustering asin(z/r), azimuth step from per-ring azimuth gaps, mounting height from the ground
  plane). It is not in ``PROFILES``: it needs data.
- Mounting heights of both built-in profiles are ESTIMATES from the ground plane of the real
  sample scans (:func:`estimate_mounting_height`); neither dataset publishes one.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from snowbench.errors import ConfigError, InputError, SnowbenchError

__all__ = [
    "SensorProfile",
    "IntensityScale",
    "WADS64",
    "VLP32C",
    "PROFILES",
    "get_profile",
    "register_sensor",
    "unregister_sensor",
    "SensorProfileError",
    "UnknownProfileError",
    "ring_from_elevation",
    "estimate_profile",
    "estimate_ring_table",
    "estimate_azimuth_step",
    "estimate_mounting_height",
]

# Intensity scales: "raw255" = whole numbers 0..255 (WADS, KITTI-style exports);
# "unit" = floats in [0, 1] (CADC).
IntensityScale = str
INTENSITY_SCALES = ("raw255", "unit")


@dataclass(frozen=True)
class SensorProfile:
    """Static description of a spinning LiDAR.

    Attributes
    ----------
    name : str
        Registry name of the profile (``"wads64"``, ``"vlp32c"``, ``"generic"``).
    elevation_deg : tuple of float
        Ring table, one elevation angle per ring in degrees, sorted ascending
        (ring 0 = lowest beam).
    azimuth_resolution_deg : float
        Horizontal angle between two firings of one laser, degrees.
    mounting_height_m : float
        Height of the optical centre above the ground, metres.
    max_range_m : float
        Largest range the sensor reports, metres.
    intensity_scale : str
        ``"raw255"`` or ``"unit"``.
    frequency_hz : float
        Rotation rate (scans per second); the real-time budget is ``1 / frequency_hz``.
    range_image_width : int
        Default number of columns of the range image used by learned filters.
    dual_return : bool
        Whether the sensor reports two returns per firing (WADS files then hold duplicates).
    notes : str
        Where the numbers come from, and which ones are unverified.
    """

    name: str
    elevation_deg: tuple[float, ...]
    azimuth_resolution_deg: float
    mounting_height_m: float
    max_range_m: float
    intensity_scale: IntensityScale
    frequency_hz: float = 10.0
    range_image_width: int = 2048
    dual_return: bool = False
    notes: str = ""
    _elev_sorted: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        elev = np.asarray(self.elevation_deg, dtype=np.float64)
        if elev.ndim != 1 or elev.size == 0:
            raise ConfigError(f"sensor profile {self.name!r}: elevation_deg must be a non-empty 1-D table")
        if np.any(np.diff(elev) <= 0):
            raise ConfigError(f"sensor profile {self.name!r}: elevation_deg must be strictly ascending")
        if self.intensity_scale not in INTENSITY_SCALES:
            raise ConfigError(
                f"sensor profile {self.name!r}: intensity_scale must be one of {INTENSITY_SCALES}, "
                f"got {self.intensity_scale!r}"
            )
        if not self.azimuth_resolution_deg > 0:
            raise ConfigError(f"sensor profile {self.name!r}: azimuth_resolution_deg must be > 0")
        object.__setattr__(self, "elevation_deg", tuple(float(e) for e in elev))
        object.__setattr__(self, "_elev_sorted", elev)

    @property
    def n_rings(self) -> int:
        return len(self.elevation_deg)

    @property
    def azimuth_resolution_rad(self) -> float:
        return float(np.deg2rad(self.azimuth_resolution_deg))

    @property
    def intensity_max(self) -> float:
        """Full-scale intensity value: 255 for raw bytes, 1 for unit intensity."""
        return 255.0 if self.intensity_scale == "raw255" else 1.0

    def elevation_table(self) -> np.ndarray:
        """Ring table as a float64 array (ascending), degrees."""  # (R,) float64
        return self._elev_sorted

    def with_(self, **changes) -> SensorProfile:
        """A copy with some fields changed (profiles are immutable)."""
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "n_rings": self.n_rings,
            "elevation_deg": list(self.elevation_deg),
            "azimuth_resolution_deg": self.azimuth_resolution_deg,
            "mounting_height_m": self.mounting_height_m,
            "max_range_m": self.max_range_m,
            "intensity_scale": self.intensity_scale,
            "frequency_hz": self.frequency_hz,
            "range_image_width": self.range_image_width,
            "dual_return": self.dual_return,
        }


def ring_from_elevation(xyz: np.ndarray, elevation_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ring index of every point: ``argmin |asin(z / r) - elevation_table|``.

    Returns ``(ring, residual_deg)``: ring (N,) int16 index into the ascending table and the
    absolute angular residual (N,) float64 in degrees.
    """
    xyz = np.asarray(xyz)  # (N, 3)
    table = np.asarray(elevation_deg, dtype=np.float64)  # (R,) ascending
    # float64 columns; r = sqrt((x*x + y*y) + z*z), the sum np.linalg.norm(axis=1) forms, in place
    x, y, z = (xyz[:, k].astype(np.float64) for k in range(3))
    r = x * x
    r += y * y
    r += z * z
    np.sqrt(r, out=r)
    r[~(r > 0)] = 1.0  # np.where(r > 0, r, 1.0): zero (and NaN) ranges divide by 1
    with np.errstate(invalid="ignore", divide="ignore"):
        elev = np.divide(z, r, out=z)
        np.clip(elev, -1.0, 1.0, out=elev)
        np.degrees(np.arcsin(elev, out=elev), out=elev)
    right = np.clip(np.searchsorted(table, elev), 1, len(table) - 1) if len(table) > 1 else np.zeros(len(elev), int)
    if len(table) == 1:
        ring = np.zeros(len(elev), dtype=np.int64)
    else:
        left = right - 1
        ring = np.where(np.abs(elev - table[left]) <= np.abs(elev - table[right]), left, right)
    residual = np.abs(elev - table[ring])
    return ring.astype(np.int16), residual


# WADS ring table (degrees, ascending), as published in LiSnowNet ``tools/datasets/wads.py``
# (umautobots/lisnownet, constant ``INC``). Checked against the real wads-mini files: every raw
# point lies within 3.3e-6 deg of its nearest entry (tests/test_datasets_wads.py).
_WADS64_ELEVATIONS = (
    -24.937, -18.929, -13.970, -13.014, -12.046, -11.072, -10.085, -9.100,
    -8.099, -7.103, -6.101, -5.938, -5.766, -5.605, -5.431, -5.269,
    -5.097, -4.932, -4.760, -4.598, -4.425, -4.261, -4.090, -3.924,
    -3.752, -3.588, -3.415, -3.250, -3.080, -2.913, -2.740, -2.576,
    -2.405, -2.238, -2.068, -1.900, -1.728, -1.562, -1.391, -1.224,
    -1.053, -0.885, -0.715, -0.548, -0.377, -0.209, -0.040, 0.129,
    0.297, 0.468, 0.635, 0.806, 0.973, 1.144, 1.311, 1.482,
    1.648, 1.820, 1.988, 3.000, 5.017, 8.019, 10.992, 14.842,
)

WADS64 = SensorProfile(
    name="wads64",
    elevation_deg=_WADS64_ELEVATIONS,
    azimuth_resolution_deg=0.2,
    # Mounting height: not published by the WADS authors. ESTIMATE from the ground plane of the
    # 12 wads-mini frames (estimate_mounting_height: RANSAC plane through per-cell lowest points,
    # 3..30 m, de-duplicated points): 2.05..2.18 m per frame, median 2.11 m; the fitted plane is
    # tilted about 1 deg (sensor pitch or road slope).
    mounting_height_m=2.11,
    max_range_m=200.0,
    intensity_scale="raw255",
    frequency_hz=10.0,
    range_image_width=2048,
    dual_return=True,
    notes=("WADS: 64 rings (LiSnowNet ring table, matched by the data to 3.3e-6 deg), 0.2 deg azimuth "
           "(measured: median step 0.2000 deg), 10 Hz, dual return; mounting height 2.11 m is an "
           "estimate from the ground plane of wads-mini"),
)

VLP32C = SensorProfile(
    name="vlp32c",
    # VLP-32C data sheet: non-uniform, denser around the horizon (-25..+15 deg).
    elevation_deg=(
        -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667,
        -3.333, -3.0, -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333,
        0.0, 0.333, 0.667, 1.0, 1.333, 1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0,
    ),
    azimuth_resolution_deg=0.2,
    # CADC mounts the VLP-32C on the car roof. ESTIMATE from the ground plane of the 7 cadc-mini
    # frames (estimate_mounting_height): 2.47..2.55 m per frame, median 2.52 m (plane tilted
    # about 1.4 deg); not a published number.
    mounting_height_m=2.52,
    max_range_m=200.0,
    intensity_scale="unit",
    frequency_hz=10.0,
    range_image_width=2048,
    dual_return=False,
    notes=("Velodyne VLP-32C data sheet ring table (cadc-mini points lie within 2.2e-6 deg of it); "
           "CADC stores intensity in [0, 1]; mounting height 2.52 m is an estimate from the "
           "ground plane of cadc-mini"),
)

#: The sensor-profile registry: name -> profile. The built-ins are these two; a third party adds
#: one with :func:`register_sensor` (``sensor=NAME`` / ``profile=NAME`` of every reader, the
#: synthetic generator's ``sensor=`` and :func:`get_profile` then find it).
PROFILES: dict[str, SensorProfile] = {"wads64": WADS64, "vlp32c": VLP32C}
#: Names that are not registry entries: ``"generic"`` is measured from data (:func:`estimate_profile`).
_RESERVED_NAMES = ("generic",)


class SensorProfileError(SnowbenchError, ValueError):
    """A profile that cannot be registered (name taken or malformed, fields invalid)."""


class UnknownProfileError(SnowbenchError, KeyError):
    """A sensor profile name that is not registered."""

    def __str__(self) -> str:  # KeyError quotes its message otherwise
        return str(self.args[0]) if self.args else ""


def register_sensor(name: str, profile: SensorProfile | None = None, **fields) -> SensorProfile:
    """Add a sensor profile to :data:`PROFILES` under ``name`` and return it.

    Give either a ready :class:`SensorProfile` (its ``name`` must be ``name``) or its fields as
    keyword arguments (``elevation_deg``, ``azimuth_resolution_deg``, ``mounting_height_m``,
    ``max_range_m``, ``intensity_scale``, optionally ``frequency_hz``, ``range_image_width``,
    ``dual_return``, ``notes``). From then on, in this process, ``get_profile(name)`` and every
    dataset's ``sensor=``/``profile=`` parameter accept the name. :class:`SensorProfileError`
    (one line) when the name is taken, reserved or malformed, or the fields are invalid.
    """
    if not isinstance(name, str) or not name.replace("-", "").replace("_", "").isalnum() or name != name.lower():
        raise SensorProfileError(f"sensor profile name {name!r}: use lower-case letters, digits, '-' and '_'")
    if name in PROFILES or name in _RESERVED_NAMES:
        raise SensorProfileError(f"sensor profile {name!r} is taken (registered: {', '.join(sorted(PROFILES))}; "
                                 f"reserved: {', '.join(_RESERVED_NAMES)})")
    if (profile is None) == (not fields):
        raise SensorProfileError(f"sensor profile {name!r}: give either profile= or the profile's fields, not both or neither")
    if profile is None:
        try:
            profile = SensorProfile(name=name, **fields)
        except TypeError as exc:
            raise SensorProfileError(f"sensor profile {name!r}: {exc}") from None
        except ValueError as exc:
            raise SensorProfileError(str(exc)) from None
    elif not isinstance(profile, SensorProfile):
        raise SensorProfileError(f"sensor profile {name!r}: profile must be a SensorProfile, got {type(profile).__name__}")
    elif profile.name != name:
        raise SensorProfileError(f"sensor profile {name!r}: the profile is named {profile.name!r}; register it under its own name")
    PROFILES[name] = profile
    return profile


def unregister_sensor(name: str) -> SensorProfile:
    """Remove a profile added by :func:`register_sensor` (built-ins stay); returns it."""
    if name in ("wads64", "vlp32c"):
        raise SensorProfileError(f"sensor profile {name!r} is built in and cannot be removed")
    try:
        return PROFILES.pop(name)
    except KeyError:
        raise UnknownProfileError(f"unknown sensor profile {name!r}; known: {', '.join(sorted(PROFILES))}") from None


def get_profile(name: str) -> SensorProfile:
    """Look a registered profile up by name; an unknown name raises a one-line
    :class:`UnknownProfileError` listing the known ones."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        hint = " ('generic' is measured from data: use snowbench.sensors.estimate_profile(xyz))" if name == "generic" else ""
        raise UnknownProfileError(f"unknown sensor profile {name!r}; known: {', '.join(sorted(PROFILES))}{hint}") from None


# ---- profiles measured from data ---------------------------------------------------------------

def _stack_xyz(xyz) -> np.ndarray:
    """One (N, 3) float64 array from an array or a list of per-scan arrays (extra columns dropped)."""
    if isinstance(xyz, (list, tuple)):
        parts = [np.asarray(a)[:, :3] for a in xyz]
        if not parts:
            raise InputError("no scans given")
        xyz = np.concatenate(parts, axis=0)
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise InputError(f"points must have shape (N, 3), got {xyz.shape}")
    xyz = xyz[:, :3]
    if not np.all(np.isfinite(xyz)):
        raise InputError("points hold NaN or inf; drop them first")
    return xyz  # (N, 3) float64


def _elevation_deg(xyz: np.ndarray) -> np.ndarray:
    r = np.linalg.norm(xyz, axis=1)
    ok = r > 0
    return np.degrees(np.arcsin(np.clip(xyz[ok, 2] / r[ok], -1.0, 1.0)))  # (M,) float64


def estimate_ring_table(xyz, n_rings: int | None = None, gap_deg: float = 0.05,
                        min_ring_fraction: float = 1e-3) -> np.ndarray:
    """Ring elevations (ascending, degrees) found by clustering the points' elevation asin(z/r).

    Sorted elevations are cut wherever two neighbours are more than ``gap_deg`` apart; clusters
    holding fewer than ``min_ring_fraction`` of the points are dropped as stray returns; each
    ring's elevation is its cluster's median. With ``n_rings`` given, the closest adjacent
    clusters are merged until that many remain (an error if fewer were found).

    ``gap_deg`` must be below the smallest ring spacing (WADS: 0.16 deg) and above the spread of
    one ring's elevations (below 1e-5 deg in the WADS and CADC files; larger on sensors whose
    rings are not exactly conical). ``xyz``: (N, 3) or a list of per-scan arrays.
    """
    el = np.sort(_elevation_deg(_stack_xyz(xyz)))  # (M,) ascending
    if el.size == 0:
        raise InputError("estimate_ring_table(): no points with non-zero range")
    cuts = np.flatnonzero(np.diff(el) > gap_deg) + 1
    clusters = [c for c in np.split(el, cuts) if c.size >= max(1, min_ring_fraction * el.size)]
    if n_rings is not None:
        if len(clusters) < n_rings:
            raise InputError(
                f"estimate_ring_table(): found only {len(clusters)} elevation clusters, fewer than "
                f"n_rings={n_rings}; lower gap_deg (now {gap_deg}) or min_ring_fraction"
            )
        while len(clusters) > n_rings:
            centres = np.array([np.median(c) for c in clusters])
            k = int(np.argmin(np.diff(centres)))
            clusters[k:k + 2] = [np.concatenate(clusters[k:k + 2])]
    table = np.array([np.median(c) for c in clusters])  # (R,) float64, ascending
    return table


def estimate_azimuth_step(xyz, elevation_deg, min_step_deg: float = 1e-3) -> float:
    """Horizontal resolution in degrees: the median gap between successive azimuths of one ring.

    Gaps below ``min_step_deg`` (repeated returns of one firing) are ignored. Measured 0.2000 deg
    on both wads-mini and cadc-mini.
    """
    pts = _stack_xyz(xyz)
    ring, _ = ring_from_elevation(pts, np.asarray(elevation_deg, dtype=np.float64))
    az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))  # (N,) float64
    order = np.lexsort((az, ring))
    d = np.diff(az[order])
    same_ring = ring[order][1:] == ring[order][:-1]
    gaps = d[same_ring & (d > min_step_deg)]
    if gaps.size == 0:
        raise InputError("estimate_azimuth_step(): no two distinct azimuths on any ring")
    return float(np.median(gaps))


def estimate_mounting_height(xyz, min_range_m: float = 3.0, max_range_m: float = 30.0,
                             cell_m: float = 1.0, inlier_m: float = 0.1, n_trials: int = 500,
                             seed: int = 0) -> float:
    """Height of the sensor above the ground plane, metres (an ESTIMATE).

    Method: keep points with horizontal range in [min_range_m, max_range_m]; take the lowest
    point of each ``cell_m`` x ``cell_m`` cell (ground candidates; walls and snowfall sit above
    the ground); RANSAC a near-horizontal plane (normal within 25 deg of vertical, inliers within
    ``inlier_m``), refit it by least squares on its inliers, and return the distance from the
    sensor origin to that plane. Deterministic for a given ``seed``.
    """
    pts = _stack_xyz(xyz)
    rxy = np.hypot(pts[:, 0], pts[:, 1])
    pts = pts[(rxy >= min_range_m) & (rxy <= max_range_m)]
    cell = np.floor(pts[:, :2] / cell_m).astype(np.int64)  # (M, 2)
    key = (cell[:, 0] << 32) + cell[:, 1]
    order = np.lexsort((pts[:, 2], key))
    k = key[order]
    first = np.ones(k.size, dtype=bool)
    first[1:] = k[1:] != k[:-1]
    low = pts[order][first]  # (C, 3) lowest point per cell
    if low.shape[0] < 10:
        raise InputError(
            f"estimate_mounting_height(): only {low.shape[0]} ground cells between {min_range_m} and "
            f"{max_range_m} m; pass the mounting height explicitly"
        )
    rng = np.random.default_rng(seed)
    tri = low[rng.integers(0, low.shape[0], size=(n_trials, 3))]  # (T, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (T, 3)
    norm = np.linalg.norm(normal, axis=1)
    ok = norm > 1e-9
    normal[ok] /= norm[ok, None]
    ok &= np.abs(normal[:, 2]) > np.cos(np.radians(25.0))
    if not ok.any():
        raise InputError("estimate_mounting_height(): no near-horizontal ground plane found; pass it explicitly")
    normal, tri = normal[ok], tri[ok]
    offset = -np.einsum("ij,ij->i", normal, tri[:, 0])  # (T,)
    n_in = (np.abs(low @ normal.T + offset) < inlier_m).sum(axis=0)  # (T,)
    best = int(np.argmax(n_in))
    inl = np.abs(low @ normal[best] + offset[best]) < inlier_m
    a = np.column_stack([low[inl, 0], low[inl, 1], np.ones(int(inl.sum()))])
    (gx, gy, gz), *_ = np.linalg.lstsq(a, low[inl, 2], rcond=None)  # z = gx*x + gy*y + gz
    return float(abs(gz) / np.sqrt(gx * gx + gy * gy + 1.0))


def estimate_profile(xyz, intensity=None, *, name: str = "generic", n_rings: int | None = None,
                     gap_deg: float = 0.05, min_ring_fraction: float = 1e-3,
                     intensity_scale: str | None = None, mounting_height_m: float | None = None,
                     max_range_m: float | None = None, frequency_hz: float = 10.0,
                     range_image_width: int | None = None, dual_return: bool = False) -> SensorProfile:
    """A ``generic`` profile measured from one or more scans of an unknown spinning LiDAR.

    - ring table: :func:`estimate_ring_table` (elevation clustering);
    - azimuth step: :func:`estimate_azimuth_step`;
    - mounting height: :func:`estimate_mounting_height` unless given;
    - max range: the largest observed range unless given;
    - intensity scale: ``"raw255"`` when all intensities are whole numbers and some exceed 1,
      else ``"unit"`` (``"raw255"`` when no intensity is given) unless given;
    - range-image width: one column per firing, ``round(360 / step)``, unless given.

    ``xyz`` (N, 3) or a list of per-scan arrays; ``intensity`` (N,) or a list to match.
    ``frequency_hz`` cannot be measured from geometry and defaults to 10 Hz (**unverified** for
    any particular sensor).
    """
    pts = _stack_xyz(xyz)
    table = estimate_ring_table(pts, n_rings=n_rings, gap_deg=gap_deg, min_ring_fraction=min_ring_fraction)
    step = estimate_azimuth_step(pts, table)
    if intensity_scale is None:
        if intensity is None:
            intensity_scale = "raw255"
        else:
            inten = np.concatenate([np.ravel(a) for a in intensity]) if isinstance(intensity, (list, tuple)) else np.ravel(intensity)
            whole = np.all(inten == np.round(inten))
            intensity_scale = "raw255" if (whole and inten.size and inten.max() > 1) else "unit"
    if mounting_height_m is None:
        mounting_height_m = estimate_mounting_height(pts)
    if max_range_m is None:
        max_range_m = float(np.ceil(np.linalg.norm(pts, axis=1).max()))
    if range_image_width is None:
        range_image_width = int(round(360.0 / step))
    return SensorProfile(
        name=name, elevation_deg=tuple(table), azimuth_resolution_deg=step,
        mounting_height_m=float(mounting_height_m), max_range_m=float(max_range_m),
        intensity_scale=intensity_scale, frequency_hz=frequency_hz,
        range_image_width=range_image_width, dual_return=dual_return,
        notes=(f"estimated from {pts.shape[0]} points: {table.size} rings by elevation clustering "
               f"(gap {gap_deg} deg), azimuth step {step:.4f} deg, mounting height "
               f"{float(mounting_height_m):.2f} m (estimate)"),
    )
