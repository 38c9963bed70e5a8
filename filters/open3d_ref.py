"""ROR and SOR through Open3D — the outlier filters a user reaches for first.

These wrap Open3D's legacy ``PointCloud.remove_radius_outlier(nb_points, radius)`` and
``PointCloud.remove_statistical_outlier(nb_neighbors, std_ratio)`` (Open3D,
``cpp/open3d/geometry/PointCloud.cpp``; Zhou, Park, Koltun, "Open3D: A Modern Library for 3D
Data Processing", arXiv:1801.09847, 2018) and turn the returned inlier indices into an
input-aligned snow mask (True = removed). They are references, not snow-specific methods:
their radius and threshold do not grow with range, which is exactly what DROR and DSOR fix.

Open3D's conventions (read from ``PointCloud.cpp`` and checked by brute force in
``tests/test_dror_dsor.py``)
-------------------------------------------------------------------------------------------
- Coordinates are float64 (the scan's float32 values, converted exactly).
- ROR: ``SearchRadius`` returns the point itself; a point is kept iff the number of points
  within ``radius`` **including itself** is ``> nb_points``, i.e. iff it has at least
  ``nb_points`` *other* points within the radius. (DROR's ``min_neighbors`` counts the point
  itself and is compared with ``>=``: DROR k_min = Open3D nb_points + 1.)
- SOR: ``SearchKNN(nb_neighbors)`` returns the point itself first, and Open3D averages **all**
  ``nb_neighbors`` distances, the zero self-distance included (unlike PCL and DSOR, which skip
  it). μ = mean, σ = sample std over the scan; kept iff 0 < avg < μ + std_ratio·σ. A point
  whose neighbours are all exact duplicates (avg = 0) is therefore removed.

Open3D is an optional dependency (``pip install open3d-cpu``), imported only by
``check_available`` (``snowbench list``, the pre-flight of a run) and when a filter runs, never
on ``import snowbench``. Where it cannot be imported, ``snowbench list`` shows both filters as
unavailable with the install hint, a plain ``snowbench run`` skips them, and a run that names
them is refused before any work.
"""

from __future__ import annotations

import math

import numpy as np

from snowbench.base import FilterCard, FilterParamError, SnowFilter
from snowbench.errors import MissingDependencyError

from ._neighbors import check_neighbor_count

__all__ = ["ROR", "SOR", "import_open3d", "to_open3d"]


def import_open3d():
    """Import Open3D, or raise an ImportError that says how to install it."""
    try:
        import open3d as o3d  # heavy (~1 s) and optional: import only when needed
    except (ImportError, OSError) as e:  # OSError: libusb-1.0 missing from the system
        raise MissingDependencyError(
            "the ror/sor filters need Open3D: `pip install open3d-cpu` (or `pip install snowbench[open3d]`); "
            f"on Debian/Ubuntu it also needs `apt-get install libusb-1.0-0` (import failed: {e})"
        ) from e
    return o3d


def to_open3d(xyz: np.ndarray):
    """An Open3D legacy PointCloud of ``xyz`` (N, 3), converted exactly to float64."""
    o3d = import_open3d()
    pts = np.ascontiguousarray(xyz, dtype=np.float64)  # (N, 3) float64, as Open3D stores points
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))


def _indices_to_snow(n: int, inlier_index) -> np.ndarray:
    keep = np.zeros(n, dtype=bool)
    keep[np.asarray(inlier_index, dtype=np.int64)] = True
    return ~keep  # (N,) bool, True = snow (removed)


class ROR(SnowFilter):
    """Radius outlier removal, Open3D ``remove_radius_outlier`` (reference filter).

    Parameters
    ----------
    nb_points : int
        Other points (the point itself **not** counted) needed within ``radius_m`` to keep a
        point — Open3D's ``nb_points`` (it keeps iff the count including the point is >
        nb_points). Default 3, from the ROR launch file of the DROR authors
        (nickcharron/lidar_snow_removal ``launch/filter_radius.launch``: minNeighbours 3).
    radius_m : float
        Search radius, metres. Default 0.08 (same launch file: radius_search 0.08).
    """

    card = FilterCard(
        name="ror",
        title="ROR (Open3D)",
        citation="Open3D remove_radius_outlier (Zhou, Park, Koltun, arXiv:1801.09847, 2018)",
        code="github.com/isl-org/Open3D cpp/open3d/geometry/PointCloud.cpp RemoveRadiusOutliers",
        family="classical",
        notes="needs open3d (optional extra); nb_points counts other points, not the point itself",
    )

    @classmethod
    def check_available(cls) -> None:
        import_open3d()

    def __init__(self, nb_points: int = 3, radius_m: float = 0.08) -> None:
        self.nb_points = nb_points
        self.radius_m = radius_m

    def validate_params(self) -> None:
        k = self.nb_points
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise FilterParamError(f"ror: nb_points must be an integer >= 1 (Open3D rejects 0), got {k!r}")
        check_neighbor_count("ror", "nb_points", k)
        r = self.radius_m
        if isinstance(r, bool) or not isinstance(r, (int, float, np.integer, np.floating)) or not (math.isfinite(r) and r > 0):
            raise FilterParamError(f"ror: radius_m must be a finite number > 0, got {r!r}")

    def _predict(self, scan):
        pcd = to_open3d(scan.xyz)
        _, index = pcd.remove_radius_outlier(nb_points=int(self.nb_points), radius=float(self.radius_m))
        return _indices_to_snow(len(scan), index)


class SOR(SnowFilter):
    """Statistical outlier removal, Open3D ``remove_statistical_outlier`` (reference filter).

    Parameters
    ----------
    nb_neighbors : int
        Neighbours queried **including the point itself** (Open3D's convention; all of them,
        self included, enter the average). Default 51 = PCL's meanK 50 + 1: the DROR authors'
        SOR launch file (nickcharron/lidar_snow_removal ``launch/filter_stats.launch``) sets
        meanK 50, and PCL's SOR averages 50 *other* points; averaging the same 50 distances
        plus a zero over 51 scales every average, μ and σ by 50/51 alike, so decisions match
        PCL's except for Open3D's removal of avg = 0 points (equivalence not run against PCL:
        **unverified**).
    std_ratio : float
        Multiplier of the sample std, unitless. Default 0.3 (same launch file: stdDev 0.3).
    """

    card = FilterCard(
        name="sor",
        title="SOR (Open3D)",
        citation="Open3D remove_statistical_outlier (Zhou, Park, Koltun, arXiv:1801.09847, 2018)",
        code="github.com/isl-org/Open3D cpp/open3d/geometry/PointCloud.cpp RemoveStatisticalOutliers",
        family="classical",
        notes="needs open3d (optional extra); nb_neighbors includes the point itself",
    )

    @classmethod
    def check_available(cls) -> None:
        import_open3d()

    def __init__(self, nb_neighbors: int = 51, std_ratio: float = 0.3) -> None:
        self.nb_neighbors = nb_neighbors
        self.std_ratio = std_ratio

    def validate_params(self) -> None:
        k = self.nb_neighbors
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 2:
            raise FilterParamError(f"sor: nb_neighbors must be an integer >= 2 (it includes the point itself), got {k!r}")
        check_neighbor_count("sor", "nb_neighbors", k)
        s = self.std_ratio
        if isinstance(s, bool) or not isinstance(s, (int, float, np.integer, np.floating)) or not (math.isfinite(s) and s > 0):
            raise FilterParamError(f"sor: std_ratio must be a finite number > 0 (Open3D rejects <= 0), got {s!r}")

    def _predict(self, scan):
        pcd = to_open3d(scan.xyz)
        _, index = pcd.remove_statistical_outlier(nb_neighbors=int(self.nb_neighbors), std_ratio=float(self.std_ratio))
        return _indices_to_snow(len(scan), index)
