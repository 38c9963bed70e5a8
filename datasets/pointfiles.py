"""PCD / PLY point files read through Open3D (optional extra: ``pip install snowbench[open3d]``).

Open3D is imported only when a file is read, so ``import snowbench`` and listing datasets stay
free of it. Each file is one scan; points come from the ``positions`` attribute, intensity from
the attribute named by ``intensity_field`` (default ``"intensity"``; absent -> no intensity).
Files with a per-point ``label_field`` attribute can be scored through a label map, as in the
KITTI-style reader. Sequences are the folders the files sit in.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snowbench.dataset import Dataset, DatasetCard, DatasetError
from snowbench.sensors import SensorProfile, estimate_profile, get_profile

from ._io import apply_label_map, build_scan, files_fingerprint, load_label_map, select_frames

__all__ = ["PointFileDataset", "read_point_file"]

SUFFIXES = (".pcd", ".ply")


def check_point_file_header(path) -> None:
    """Cheap check before a run: the file exists, is not empty and starts like a PCD or PLY."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"point file not found: {path}")
    if path.stat().st_size == 0:
        raise DatasetError(f"point file is empty (0 bytes): {path}")
    with open(path, "rb") as fh:
        head = fh.read(256).lstrip()
    suffix = path.suffix.lower()
    if suffix == ".ply" and not head.startswith(b"ply"):
        raise DatasetError(f"not a PLY file (no 'ply' magic line): {path}")
    if suffix == ".pcd" and not (head.startswith(b"#") or head.startswith(b"VERSION") or head.startswith(b"FIELDS")):
        raise DatasetError(f"not a PCD file (no PCD header): {path}")


def _read_cloud(path: Path):
    """The Open3D tensor point cloud of a PCD/PLY file, with at least one point."""
    if not path.is_file():
        raise DatasetError(f"point file not found: {path}")
    if path.stat().st_size == 0:
        raise DatasetError(f"point file is empty (0 bytes): {path}")
    try:
        import open3d as o3d
    except ImportError as exc:  # an optional extra
        raise DatasetError(f"reading {path.suffix} files needs Open3D (pip install 'snowbench[open3d]'): {exc}") from None
    pc = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pc.point or pc.point.positions.shape[0] == 0:
        raise DatasetError(f"point file holds no points or could not be parsed: {path}")
    return pc


def _check_finite(path: Path, xyz: np.ndarray, inten: np.ndarray | None) -> None:
    for name, a in (("xyz", xyz), ("intensity", inten)):
        if a is not None and not np.all(np.isfinite(a)):
            bad = int(np.count_nonzero(~np.isfinite(a).reshape(len(a), -1).all(axis=1)))
            raise DatasetError(f"point file holds {bad} point(s) with NaN or inf in {name}: {path}")
    if inten is not None and inten.shape[0] != xyz.shape[0]:
        raise DatasetError(f"point file has {inten.shape[0]} intensities for {xyz.shape[0]} points: {path}")


def read_point_file(path, intensity_field: str | None = "intensity", label_field: str | None = None):
    """(xyz (N, 3) float32, intensity (N,) float32 or None, labels (N,) uint32 or None) of a PCD/PLY file."""
    path = Path(path)
    pc = _read_cloud(path)
    xyz = pc.point.positions.numpy().astype(np.float32).reshape(-1, 3)  # (N, 3) float32
    inten = None
    if intensity_field and intensity_field in pc.point:
        inten = pc.point[intensity_field].numpy().astype(np.float32).reshape(-1)  # (N,) float32
    labels = None
    if label_field:
        if label_field not in pc.point:
            raise DatasetError(f"point file has no per-point {label_field!r} attribute: {path}")
        labels = pc.point[label_field].numpy().reshape(-1).astype(np.uint32)  # (N,) uint32
    _check_finite(path, xyz, inten)
    return xyz, inten, labels


class PointFileDataset(Dataset):
    """Lazy reader of a folder of PCD/PLY files (or one file).

    Parameters
    ----------
    root : str or Path
        A folder (files found by ``pattern``) or a single file.
    pattern : str
        Glob under ``root`` (default ``"**/*"``: every .pcd/.ply below it).
    frames : str, int or list, optional
        Selection by file stem, as in the other readers.
    sensor : str or SensorProfile
        Profile name or ``"generic"`` (default; estimated from the first file).
    intensity_scale : {"raw255", "unit"}, optional
        Default: inferred by the generic profile, else the named profile's.
    intensity_field, label_field : str, optional
        Per-point attribute names; ``label_field`` needs ``label_map``.
    label_map : str, Path or dict, optional
        Label-map config as in the KITTI-style reader.
    dedup : bool
        Exact duplicate removal (``np.unique`` semantics), default True.
    """

    card = DatasetCard(name="pointfiles", title="PCD/PLY point files (Open3D)", has_labels=False, sensor="generic")

    def __init__(self, root=None, pattern="**/*", frames=None, sensor="generic", intensity_scale=None,
                 intensity_field="intensity", label_field=None, label_map=None, dedup=True) -> None:
        self.root = root
        self.pattern = pattern
        self.frames = frames
        self.sensor = sensor
        self.intensity_scale = intensity_scale
        self.intensity_field = intensity_field
        self.label_field = label_field
        self.label_map = label_map
        self.dedup = dedup
        if root is None:
            raise DatasetError("pointfiles: no root given: pass root=<folder or .pcd/.ply file>")
        self._root = Path(root).expanduser()
        if not self._root.exists():
            raise DatasetError(f"pointfiles: root not found: {self._root}")
        if (label_field is None) != (label_map is None):
            raise DatasetError("pointfiles: label_field and label_map go together (give both or neither)")
        self._cfg = load_label_map(label_map)
        self._profile: SensorProfile | None = None
        if isinstance(sensor, SensorProfile):
            self._profile = sensor
        elif sensor != "generic":
            try:
                self._profile = get_profile(sensor)
            except KeyError as exc:
                raise DatasetError(f"pointfiles: {exc.args[0]}") from None
        self.card = DatasetCard(name="pointfiles", title="PCD/PLY point files (Open3D)",
                                has_labels=self._cfg is not None, sensor=str(getattr(sensor, "name", sensor)))
        if self._root.is_file():
            files = [self._root]
            base = self._root.parent
        else:
            base = self._root
            files = sorted(p for p in self._root.glob(pattern) if p.is_file() and p.suffix.lower() in SUFFIXES)
        if not files:
            raise DatasetError(f"pointfiles: no .pcd or .ply files matching {pattern!r} under {self._root}")
        self._base = base
        self._files = {}
        items = []
        for p in files:
            rel = p.parent.relative_to(base).as_posix() if p.parent != base else base.name
            self._files[(rel, p.stem)] = p
            items.append((rel, p.stem))
        self._items = select_frames(items, frames, str(self._root))

    def scan_ids(self) -> list[str]:
        return [f"{q}/{s}" for q, s in self._items]

    def sequence_of(self, index: int) -> str:
        return self._items[index][0]

    def paths(self, index: int) -> tuple[Path]:
        return (self._files[self._items[index]],)

    def _profile_from(self, xyz, inten) -> SensorProfile:
        if self._profile is None:
            try:
                self._profile = estimate_profile(xyz, inten, intensity_scale=self.intensity_scale)
            except ValueError as exc:
                raise DatasetError(f"pointfiles: cannot estimate a generic profile: {exc}") from None
        return self._profile

    def cache_profile(self) -> SensorProfile:
        """The profile; a ``generic`` one is estimated once, from the first file."""
        if self._profile is None:
            x0, i0, _ = read_point_file(self.paths(0)[0], self.intensity_field)
            self._profile_from(x0, i0)
        return self._profile

    def cache_protocol(self, index: int) -> dict:
        return {"dedup": bool(self.dedup), "profile": self.cache_profile(), "intensity_scale": self.intensity_scale,
                "intensity_field": self.intensity_field, "label_field": self.label_field,
                "label_map": {k: v for k, v in (self._cfg or {}).items() if k != "_source"},
                "item": list(self._items[index]), "paths": [str(p) for p in self.paths(index)]}

    def read(self, index: int):
        (path,) = self.paths(index)
        xyz, inten, labels = read_point_file(path, self.intensity_field, self.label_field)
        if self._profile is None and index == 0:
            self._profile_from(xyz, inten)
        profile = self.cache_profile()
        raw = xyz if inten is None else np.column_stack([xyz, inten]).astype(np.float32)  # (N, 3|4)
        label = apply_label_map(labels, self._cfg) if labels is not None else None
        q, s = self._items[index]
        scale = self.intensity_scale or profile.intensity_scale
        return build_scan(raw, dedup=self.dedup, profile=profile, intensity_scale=scale,
                          source_id=f"pointfiles/{q}/{s}", label_raw=labels, label=label,
                          meta={"dataset": "pointfiles", "sequence": q, "frame": s, "path": str(path)})

    def preflight(self, indices) -> None:
        for i in indices:
            check_point_file_header(self.paths(i)[0])

    def protocol(self) -> dict:
        return {"dataset": "pointfiles", "dedup": bool(self.dedup),
                "dedup_rule": "np.unique(points, axis=0); index map in scan.meta['raw_index']" if self.dedup else "none",
                "label_map": (self._cfg or {}).get("_source"), "n_scans": len(self._items),
                "sensor": getattr(self._profile, "name", str(self.sensor))}

    def fingerprint(self) -> str:
        return files_fingerprint([self.paths(i)[0] for i in range(len(self._items))], self._base)

    def __len__(self) -> int:
        return len(self._items)
