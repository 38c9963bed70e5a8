"""Scan <-> range-image tensors for learned filters, on top of :mod:`snowbench.projection`.

The caller chooses the channels, by name or as a function of the scan::

    img, proj = scan_to_tensor(scan, ["range_cbrt", "intensity_cbrt"])   # (2, H, W) float32
    ...                                                                    # model -> (H, W) scores
    per_point = back_project(proj, scores)                                 # (N,) every point

Every input point, including the ones that collided with a nearer point in the same pixel
(about 16 % of de-duplicated WADS points, measured on wads-mini, docs/sources.md#measured), receives the value of its
own pixel, so a range-image model still gives a decision for every point.

Named channels (all float32, computed per point before projection)
------------------------------------------------------------------
``range``           3-D range r, metres
``range_cbrt``      cbrt(r) (LiSnowNet input)
``range_xy``        horizontal range, metres
``x``, ``y``, ``z`` coordinates, metres
``intensity_unit``  intensity on the [0, 1] scale (raw 0..255 divided by 255)
``intensity_cbrt``  cbrt(intensity_unit) (LiSnowNet input)
``intensity_raw255`` intensity on the 0..255 scale
``reflectivity``    scan.reflectivity (sensors that have it)
``ones``            1 for every point (a validity channel after projection with fill 0)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from snowbench.errors import ConfigError, InputError
from snowbench.projection import RangeProjection, project_scan
from snowbench.scan import Scan, ScanError

__all__ = ["CHANNELS", "point_channels", "scan_to_range_image", "scan_to_tensor", "back_project"]


def _intensity(scan: Scan, scale: str) -> np.ndarray:
    if scan.intensity is None:
        raise ScanError(f"scan {scan.source_id!r} has no intensity, but an intensity channel was requested")
    return scan.intensity_as(scale)


def _reflectivity(scan: Scan) -> np.ndarray:
    if scan.reflectivity is None:
        raise ScanError(f"scan {scan.source_id!r} has no reflectivity, but the reflectivity channel was requested")
    return scan.reflectivity


CHANNELS: dict[str, Callable[[Scan], np.ndarray]] = {
    "range": lambda s: s.range,
    "range_cbrt": lambda s: np.cbrt(s.range),
    "range_xy": lambda s: s.range_xy,
    "x": lambda s: s.xyz[:, 0],
    "y": lambda s: s.xyz[:, 1],
    "z": lambda s: s.xyz[:, 2],
    "intensity_unit": lambda s: _intensity(s, "unit"),
    "intensity_cbrt": lambda s: np.cbrt(_intensity(s, "unit")),
    "intensity_raw255": lambda s: _intensity(s, "raw255"),
    "reflectivity": _reflectivity,
    "ones": lambda s: np.ones(len(s), dtype=np.float32),
}


def point_channels(scan: Scan, channels: Sequence[str | Callable[[Scan], Any]]) -> np.ndarray:
    """Per-point feature matrix ``(N, C)`` float32, one column per requested channel.

    Each entry of ``channels`` is a name from :data:`CHANNELS` or a callable ``scan -> (N,)``.
    Unknown names raise ``ValueError`` listing the known ones.
    """
    if len(channels) == 0:
        raise ConfigError("point_channels(): at least one channel is required")
    cols = []
    for ch in channels:
        if callable(ch):
            fn, name = ch, getattr(ch, "__name__", repr(ch))
        else:
            if ch not in CHANNELS:
                raise ConfigError(f"unknown range-image channel {ch!r}; known: {', '.join(CHANNELS)}")
            fn, name = CHANNELS[ch], ch
        v = np.asarray(fn(scan), dtype=np.float32)
        if v.shape != (len(scan),):
            raise InputError(f"range-image channel {name!r} returned shape {v.shape}, expected ({len(scan)},)")
        cols.append(v)
    return np.stack(cols, axis=1)  # (N, C) float32


def scan_to_range_image(scan: Scan, channels: Sequence[str | Callable[[Scan], Any]], *, width: int | None = None,
                        fill: float = -1.0, projection: RangeProjection | None = None) -> tuple[np.ndarray, RangeProjection]:
    """Project ``scan`` and build a ``(C, H, W)`` float32 image of the requested channels.

    Each pixel holds the channels of its chosen point (the nearest in range), ``fill`` where no
    point fell. H = number of rings of ``scan.profile`` (rows from ``scan.ring`` when present),
    W = ``width`` or ``scan.profile.range_image_width``. Pass ``projection`` to reuse one.
    Returns ``(image, projection)``.
    """
    proj = projection if projection is not None else project_scan(scan, width=width)
    if proj.n_points != len(scan):
        raise InputError(f"scan {scan.source_id!r}: projection has {proj.n_points} points, the scan {len(scan)}")
    feats = point_channels(scan, channels)  # (N, C) float32
    return proj.image(feats, fill=np.float32(fill)), proj  # (C, H, W) float32


def scan_to_tensor(scan: Scan, channels: Sequence[str | Callable[[Scan], Any]], *, width: int | None = None,
                   fill: float = -1.0, device: Any = "cpu", projection: RangeProjection | None = None):
    """Like :func:`scan_to_range_image` but returns a torch tensor ``(C, H, W)`` float32 on ``device``."""
    import torch

    img, proj = scan_to_range_image(scan, channels, width=width, fill=fill, projection=projection)
    return torch.from_numpy(np.ascontiguousarray(img)).to(device), proj


def back_project(projection: RangeProjection, pixel_values) -> np.ndarray:
    """Per-pixel model output back to every input point (collided points get their pixel's value).

    ``pixel_values`` is a numpy array or torch tensor of shape (H, W), (C, H, W), or with a
    leading batch axis of 1 ((1, H, W) is read as C = 1). Returns (N,) for (H, W) input and
    (N, C) for (C, H, W) input, as numpy.
    """
    if hasattr(pixel_values, "detach"):  # torch tensor, without importing torch here
        pixel_values = pixel_values.detach().cpu().numpy()
    p = np.asarray(pixel_values)
    if p.ndim == 4 and p.shape[0] == 1:
        p = p[0]
    if p.ndim == 3 and p.shape[0] == 1:
        p = p[0]
    return projection.back_project(p)
