"""The numpy range-image projection that snowbench.projection used before its numba kernels
(a stable lexsort by pixel, then range): the reference tests/test_projection_fast.py compares
the kernels with, pixel for pixel and winner for winner. Not part of the package."""

from __future__ import annotations

import numpy as np

from snowbench.sensors import ring_from_elevation


def range_f64(xyz) -> np.ndarray:
    x = np.asarray(xyz).astype(np.float64)
    return np.sqrt(np.einsum("ij,ij->i", x, x))  # (N,) float64 range, metres


def azimuth_column(xyz, width: int) -> np.ndarray:
    xyz = np.asarray(xyz)
    az = np.arctan2(xyz[:, 1].astype(np.float64), xyz[:, 0].astype(np.float64))
    col = np.floor((1.0 - 0.5 * (az / np.pi + 1.0)) * width).astype(np.int64)
    return np.mod(col, width).astype(np.int32)


def winners(row, col, rng, height: int, width: int) -> np.ndarray:
    """(H, W) int64: nearest point per pixel, ties to the lower index, -1 where empty."""
    n = row.shape[0]
    flat = np.asarray(row).astype(np.int64) * width + col
    order = np.lexsort((rng, flat))
    flat_sorted = flat[order]
    first = np.ones(n, dtype=bool)
    first[1:] = flat_sorted[1:] != flat_sorted[:-1]
    pixel_index = np.full(height * width, -1, dtype=np.int64)
    pixel_index[flat_sorted[first]] = order[first]
    return pixel_index.reshape(height, width)


def project_points(xyz, elevation_deg, width: int, ring=None):
    """(row int32, col int32, pixel_index (H, W) int64) as the old project_points gave them."""
    xyz = np.asarray(xyz)
    table = np.asarray(elevation_deg, dtype=np.float64)
    height = int(table.size)
    ring_arr = ring_from_elevation(xyz, table)[0].astype(np.int64) if ring is None else np.asarray(ring).astype(np.int64)
    row = (height - 1) - ring_arr
    col = azimuth_column(xyz, width)
    return row.astype(np.int32), col, winners(row, col, range_f64(xyz), height, width)


def project_subset(row, col, xyz, index, height: int, width: int):
    idx = np.asarray(index, dtype=np.int64)
    r, c = np.asarray(row)[idx], np.asarray(col)[idx]
    return r.astype(np.int32), c.astype(np.int32), winners(r, c, range_f64(np.asarray(xyz)[idx]), height, width)


def image(pixel_index, values, fill):
    v = np.asarray(values)
    h, w = pixel_index.shape
    valid = pixel_index >= 0
    safe = np.where(valid, pixel_index, 0)
    if v.ndim == 1:
        out = np.full((h, w), fill, dtype=v.dtype)
        if v.shape[0]:
            out[valid] = v[safe[valid]]
        return out
    out = np.full((v.shape[1], h, w), fill, dtype=v.dtype)
    if v.shape[0]:
        out[:, valid] = v[safe[valid]].T
    return out
