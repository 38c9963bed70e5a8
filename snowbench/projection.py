"""Index-preserving range-image projection.

A spinning LiDAR's sweep maps naturally onto an image: one row per laser ring, one column per
azimuth bin. Learned filters (LiSnowNet, LIORNet) work on that image, but the benchmark scores
*every input point*, so the projection keeps both directions of the map:

- ``row[i], col[i]``: the pixel of every input point (each point gets exactly one pixel);
- ``pixel_index[r, c]``: the one point chosen to represent a pixel (the nearest in range wins,
  ties go to the lower point index), ``-1`` where no point fell.

``back_project`` hands a per-pixel decision back to every point, including the points that
collided with a nearer one in the same pixel (about 16 % of de-duplicated WADS points at
64x1800, measured on wads-mini, docs/sources.md#measured), so no point is silently left without a decision
(lisnownet issue #11).

Conventions (LiSnowNet, umautobots/lisnownet):

- column ``= floor((1 - (atan2(y, x) / pi + 1) / 2) * W) mod W``: column 0 looks backwards
  (azimuth +-180 deg) and columns increase clockwise seen from above;
- row ``= H - 1 - ring`` with ``ring`` an index into the *ascending* ring table, so row 0 is the
  highest-elevation ring (the top of the image).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from snowbench.errors import ConfigError, InputError

__all__ = ["RangeProjection", "project_points", "project_scan", "project_subset", "azimuth_column"]


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def azimuth_column(xyz: np.ndarray, width: int) -> np.ndarray:
    """Column of every point for an image ``width`` columns wide (LiSnowNet convention).

    ``xyz`` (N, 3) -> (N,) int32 in ``[0, width)``. Computed in float64 so that float32 inputs
    land in the same column on every platform.
    """
    xyz = np.asarray(xyz)
    az = np.arctan2(xyz[:, 1].astype(np.float64), xyz[:, 0].astype(np.float64))  # (N,) in [-pi, pi]
    col = np.floor((1.0 - 0.5 * (az / np.pi + 1.0)) * width).astype(np.int64)
    # atan2 = -pi gives exactly `width`; the modulo folds it onto column 0 (same direction as +pi).
    return np.mod(col, width).astype(np.int32)


@dataclass(frozen=True, eq=False)
class RangeProjection:
    """The two-way map between N points and an H x W range image.

    Attributes
    ----------
    height, width : int
        Image size; ``height`` is the number of rings of the table used.
    row : (N,) int32
        Pixel row of every input point (row 0 = top = highest-elevation ring).
    col : (N,) int32
        Pixel column of every input point.
    pixel_index : (H, W) int64
        Index of the point chosen for each pixel (nearest range wins), ``-1`` = empty pixel.
    """

    height: int
    width: int
    row: np.ndarray
    col: np.ndarray
    pixel_index: np.ndarray

    @property
    def n_points(self) -> int:
        return int(self.row.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels that hold a point."""
        return self.pixel_index >= 0

    def chosen(self) -> np.ndarray:
        """(N,) bool: points that represent their pixel (the complement of :meth:`collided`)."""
        return self.pixel_index[self.row, self.col] == np.arange(self.n_points)

    def collided(self) -> np.ndarray:
        """(N,) bool: points that share a pixel with a nearer point and were not chosen."""
        return ~self.chosen()

    def image(self, values, fill=-1.0) -> np.ndarray:
        """Image of per-point ``values``: the chosen point's value per pixel, ``fill`` where empty.

        ``values`` (N,) -> (H, W); ``values`` (N, C) -> (C, H, W) (channels first, as torch wants).
        The dtype of ``values`` is kept (``fill`` must be representable in it).
        """
        v = np.asarray(values)
        if v.ndim not in (1, 2) or v.shape[0] != self.n_points:
            raise InputError(
                f"image(): values must have shape ({self.n_points},) or ({self.n_points}, C), got {v.shape}"
            )
        if v.dtype.kind in "biu" or v.dtype in (np.float32, np.float64):
            # one pass over the pixels (numba); the same values as the indexing below
            out = np.full((1 if v.ndim == 1 else v.shape[1], self.height, self.width), fill, dtype=v.dtype)
            _kernels().gather_kernel(np.ascontiguousarray(v.reshape(self.n_points, out.shape[0])), self.pixel_index.reshape(-1),
                                     out.reshape(out.shape[0], -1))
            return out[0] if v.ndim == 1 else out
        valid = self.valid()
        safe = np.where(valid, self.pixel_index, 0)  # (H, W) int64; 0 is a dummy for empty pixels
        if v.ndim == 1:
            out = np.full((self.height, self.width), fill, dtype=v.dtype)  # (H, W)
            if self.n_points:
                out[valid] = v[safe[valid]]
            return out
        out = np.full((v.shape[1], self.height, self.width), fill, dtype=v.dtype)  # (C, H, W)
        if self.n_points:
            out[:, valid] = v[safe[valid]].T
        return out

    def back_project(self, pixel_values) -> np.ndarray:
        """Per-pixel values back to every input point, collided points included.

        ``pixel_values`` (H, W) -> (N,); (C, H, W) -> (N, C).
        """
        p = np.asarray(pixel_values)
        if p.ndim == 2 and p.shape == self.shape:
            return p[self.row, self.col]
        if p.ndim == 3 and p.shape[1:] == self.shape:
            return p[:, self.row, self.col].T
        raise InputError(
            f"back_project(): pixel_values must have shape {self.shape} or (C, {self.height}, {self.width}), got {p.shape}"
        )


def project_subset(projection: RangeProjection, xyz, index) -> RangeProjection:
    """The projection of the points ``xyz[index]`` alone, on the same image.

    ``projection`` is the projection of all of ``xyz`` (N, 3); ``index`` (M,) int selects points
    in the order wanted. Rows and columns are per point, so they are taken over; only the
    winners of each pixel are decided again among the selected points (nearest wins, ties to
    the lower position in ``index``), exactly as :func:`project_points` on ``xyz[index]`` with
    the same ring table would.
    """
    idx = np.asarray(index, dtype=np.int64)
    xyz = np.asarray(xyz)
    if xyz.shape != (projection.n_points, 3):
        raise InputError(f"project_subset(): xyz must have shape ({projection.n_points}, 3), got {xyz.shape}")
    if idx.size and (idx.min() < -projection.n_points or idx.max() >= projection.n_points):
        raise IndexError(f"project_subset(): index values must lie in [0, {projection.n_points}), "
                         f"got {idx.min()}..{idx.max()}")
    idx = np.ascontiguousarray(np.where(idx < 0, idx + projection.n_points, idx))
    h, w = projection.height, projection.width
    row, col, pixel_index = _kernels().subset_kernel(projection.row, projection.col, point_ranges(xyz[idx]), idx, h, w)
    return _result(row, col, pixel_index, h, w)


def _kernels():
    """The numba kernels (imported on first use, so that ``import snowbench`` never imports numba)."""
    from snowbench import _projection_kernels

    return _projection_kernels


def _result(row: np.ndarray, col: np.ndarray, pixel_index: np.ndarray, height: int, width: int) -> RangeProjection:
    return RangeProjection(
        height=int(height), width=int(width),
        row=_readonly(row.astype(np.int32, copy=False)), col=_readonly(col.astype(np.int32, copy=False)),
        pixel_index=_readonly(pixel_index.reshape(height, width)),
    )


def point_ranges(xyz) -> np.ndarray:
    """(N,) float64 range of every point, metres, as numpy's einsum sums the squares. The pixel
    winners compare these values, so that near-ties (ranges 1 ulp apart, which another order of
    summation can swap) are decided as the stable sort of earlier versions decided them."""
    x = np.asarray(xyz).astype(np.float64)
    return np.sqrt(np.einsum("ij,ij->i", x, x))


def _xyz_for_kernel(xyz: np.ndarray) -> np.ndarray:
    # float32 and float64 go in as they are (the kernel converts each value to float64, as
    # astype(float64) does); other numeric types are converted first.
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    return np.ascontiguousarray(xyz)


def project_points(xyz, elevation_deg, width, ring=None) -> RangeProjection:
    """Project points onto a ``len(elevation_deg)`` x ``width`` range image.

    Parameters
    ----------
    xyz : (N, 3) array
        Points in the sensor frame, metres; must be finite.
    elevation_deg : (H,) array
        Ascending ring table in degrees (``SensorProfile.elevation_table()``); only its length is
        used when ``ring`` is given.
    width : int
        Number of azimuth columns (e.g. 2048 or 1800).
    ring : (N,) int array, optional
        Ring index of every point into the ascending table. Without it, rings come from
        :func:`snowbench.sensors.ring_from_elevation` (nearest table elevation).
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"project_points(): xyz must have shape (N, 3), got {xyz.shape}")
    if xyz.dtype.kind not in "fiu":
        raise InputError(f"project_points(): xyz must be numeric, got dtype {xyz.dtype}")
    if not np.all(np.isfinite(xyz)):
        raise InputError("project_points(): xyz holds NaN or inf; drop those points first")
    table = np.asarray(elevation_deg, dtype=np.float64)  # (H,)
    if table.ndim != 1 or table.size == 0:
        raise ConfigError(f"project_points(): elevation_deg must be a non-empty 1-D table, got shape {table.shape}")
    if int(width) != width or width < 1:
        raise ConfigError(f"project_points(): width must be a positive integer, got {width!r}")
    width = int(width)
    height = int(table.size)
    if ring is None:
        if np.any(np.diff(table) <= 0):
            raise ConfigError("project_points(): elevation_deg must be strictly ascending")
    else:
        ring_arr = np.asarray(ring)
        if ring_arr.shape != (xyz.shape[0],) or ring_arr.dtype.kind not in "iu":
            raise InputError(
                f"project_points(): ring must be an integer array of shape ({xyz.shape[0]},), "
                f"got {ring_arr.dtype} {ring_arr.shape}"
            )
        ring_arr = ring_arr.astype(np.int64)
        if ring_arr.size and (ring_arr.min() < 0 or ring_arr.max() >= height):
            raise InputError(
                f"project_points(): ring values must lie in [0, {height}) for a {height}-ring table, "
                f"got {ring_arr.min()}..{ring_arr.max()}"
            )
    # Rings (when not given), row = H - 1 - ring (highest ring on top), azimuth_column and the
    # nearest-wins winners (:mod:`snowbench._projection_kernels`).
    k = _kernels()
    xyz = _xyz_for_kernel(xyz)
    row = k.rows_kernel(xyz, table, height) if ring is None else ((height - 1) - ring_arr).astype(np.int32)
    col = k.columns_kernel(xyz, width)
    return _result(row, col, k.points_winners_kernel(point_ranges(xyz), row, col, height, width), height, width)


def project_scan(scan, width=None) -> RangeProjection:
    """Project a :class:`snowbench.scan.Scan` with its own profile.

    Rows come from ``scan.ring`` when present, otherwise from the ring table of
    ``scan.profile``; ``width`` defaults to ``scan.profile.range_image_width``.
    """
    prof = scan.profile
    if prof is None:
        raise InputError(f"project_scan(): scan {scan.source_id!r} has no sensor profile; pass one or use project_points()")
    w = prof.range_image_width if width is None else width
    try:
        return project_points(scan.xyz, prof.elevation_table(), w, ring=scan.ring)
    except ValueError as exc:
        raise InputError(f"scan {scan.source_id!r}: {exc}") from None
