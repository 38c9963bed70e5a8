"""CADC (Canadian Adverse Driving Conditions, Pitropov et al. 2021): Velodyne VLP-32C, unlabelled.

Layout (CADC's own folders): ``ROOT/{date}/{drive}/raw/lidar_points_corrected/data/*.bin`` or
``ROOT/{date}/{drive}/labeled/lidar_points/data/*.bin``. ``ROOT`` may also be one date folder
or one drive folder. ``.bin`` = float32 x 4 (x, y, z, intensity in [0, 1]).

No per-point snow labels exist publicly: scans carry ``label=None`` and the card says
``has_labels=False``, so label metrics are reported as unavailable (never as zeros) while runtime
and the fraction of points removed still are.

Intensity: the cadc-mini frames hold raw byte / 255; the official CADC files use an undocumented
float scale (dataset mean 0.017 vs 0.063 here, shared/data/README.md), so intensity thresholds
do not transfer between the two.

Citation: Pitropov, M. et al., "Canadian Adverse Driving Conditions dataset", IJRR 40(4-5), 2021.
"""

from __future__ import annotations

from pathlib import Path

from snowbench.dataset import Dataset, DatasetCard, DatasetError
from snowbench.sensors import SensorProfile, get_profile

from ._io import build_scan, files_fingerprint, preflight_files, read_bin, select_frames

__all__ = ["CADCDataset", "CADC_SOURCES"]

# Where the point files of one drive live, by `source`.
CADC_SOURCES = {
    "raw": Path("raw") / "lidar_points_corrected" / "data",
    "labeled": Path("labeled") / "lidar_points" / "data",
}


class CADCDataset(Dataset):
    """Lazy reader of CADC drives.

    Parameters
    ----------
    root : str or Path
        CADC root (holding date folders), a date folder, or a drive folder.
    drives : list of str, optional
        Drives to read, as ``"2019_02_27/0009"`` or just ``"0009"`` (default: all found).
    frames : str, int or list, optional
        Frame selection (``"0000000003"``, ``3``, a range ``"0-4"``, or a list).
    source : {"auto", "raw", "labeled"}
        Which point folder to read; ``auto`` takes ``raw/lidar_points_corrected`` where it
        exists, else ``labeled/lidar_points``.
    dedup : bool
        Exact duplicate removal (``np.unique(points, axis=0)``), default True for the same
        protocol as WADS (a single-return VLP-32C rarely produces any).
    profile : str
        Sensor profile, default ``"vlp32c"``.
    """

    card = DatasetCard(
        name="cadc",
        title="CADC: Canadian Adverse Driving Conditions (VLP-32C), unlabelled",
        citation="Pitropov et al., IJRR 2021",
        has_labels=False,
        sensor="vlp32c",
        license="CC BY-NC 4.0",
        notes="no per-point snow labels; label metrics are unavailable",
    )

    def __init__(self, root=None, drives=None, frames=None, source="auto", dedup=True, profile="vlp32c") -> None:
        self.root = root
        self.drives = drives
        self.frames = frames
        self.source = source
        self.dedup = dedup
        self.profile = profile
        if source not in ("auto", *CADC_SOURCES):
            raise DatasetError(f"cadc: unknown source {source!r}; use auto, raw or labeled")
        if root is None:
            raise DatasetError("cadc: no dataset root given: pass root=<CADC folder>")
        self._root = Path(root).expanduser()
        if not self._root.is_dir():
            raise DatasetError(f"cadc: dataset root folder not found: {self._root}")
        self._profile: SensorProfile = profile if isinstance(profile, SensorProfile) else get_profile(profile)
        self._dirs: dict[str, Path] = {}  # "date/drive" -> point folder
        self._items = self._discover()

    def _data_dir(self, drive_dir: Path) -> Path | None:
        order = ("raw", "labeled") if self.source == "auto" else (self.source,)
        for s in order:
            d = drive_dir / CADC_SOURCES[s]
            if d.is_dir():
                return d
        return None

    def _find_drives(self) -> dict[str, Path]:
        """``"date/drive"`` -> point folder; ``root`` is a drive, a date or the dataset root."""
        root = self._root
        if self._data_dir(root) is not None:
            return {f"{root.parent.name}/{root.name}": self._data_dir(root)}
        for dates in ([root], sorted(p for p in root.iterdir() if p.is_dir())):
            found = {f"{date.name}/{drive.name}": self._data_dir(drive)
                     for date in dates for drive in sorted(p for p in date.iterdir() if p.is_dir())
                     if self._data_dir(drive) is not None}
            if found:
                return found
        where = " or ".join(str(CADC_SOURCES[s]) for s in (("raw", "labeled") if self.source == "auto" else (self.source,)))
        raise DatasetError(f"cadc: no drive folder with {where} under {root}")

    def _pick_drives(self, names: list[str]) -> list[str]:
        if self.drives is None:
            return names
        want = [self.drives] if isinstance(self.drives, str) else list(self.drives)
        pick: list[str] = []
        for w in map(str, want):
            hit = [n for n in names if n == w or n.split("/")[-1] == w]
            if not hit:
                raise DatasetError(f"cadc: unknown drive {w!r} under {self._root} (present: {', '.join(names)})")
            pick += [h for h in hit if h not in pick]
        return pick

    def _discover(self) -> list[tuple[str, str]]:
        found = self._find_drives()
        items = []
        for n in self._pick_drives(list(found)):
            stems = sorted(p.stem for p in found[n].glob("*.bin"))
            if not stems:
                raise DatasetError(f"cadc: no .bin files in {found[n]}")
            self._dirs[n] = found[n]
            items += [(n, s) for s in stems]
        return select_frames(items, self.frames, str(self._root))

    def scan_ids(self) -> list[str]:
        return [f"{q}/{s}" for q, s in self._items]

    def sequence_of(self, index: int) -> str:
        return self._items[index][0]

    def paths(self, index: int) -> tuple[Path]:
        q, s = self._items[index]
        return (self._dirs[q] / f"{s}.bin",)

    def cache_protocol(self, index: int) -> dict:
        return {"dedup": bool(self.dedup), "profile": self._profile, "item": list(self._items[index]),
                "paths": [str(p) for p in self.paths(index)]}

    def read(self, index: int):
        (path,) = self.paths(index)
        raw = read_bin(path)  # (N, 4) float32
        if raw[:, 3].min() < 0 or raw[:, 3].max() > 1:
            raise DatasetError(
                f"cadc: intensity outside [0, 1] (got {raw[:, 3].min():g}..{raw[:, 3].max():g}) in {path}; "
                "is this a KITTI-style export with 0..255 intensity? use the 'kitti' dataset instead"
            )
        q, s = self._items[index]
        return build_scan(raw, dedup=self.dedup, profile=self._profile, intensity_scale="unit",
                          source_id=f"cadc/{q}/{s}",
                          meta={"dataset": "cadc", "sequence": q, "frame": s, "path": str(path)})

    def preflight(self, indices) -> None:
        preflight_files((self.paths(i) for i in indices), 4)

    def protocol(self) -> dict:
        return {
            "dataset": "cadc", "has_labels": False,
            "dedup": bool(self.dedup),
            "dedup_rule": "np.unique(points, axis=0) over (x, y, z, intensity); index map in scan.meta['raw_index']"
            if self.dedup else "none",
            "drives": sorted({q for q, _ in self._items}), "n_scans": len(self._items),
            "source": self.source, "sensor": self._profile.name,
        }

    def fingerprint(self) -> str:
        return files_fingerprint([self.paths(i)[0] for i in range(len(self._items))], self._root)

    def __len__(self) -> int:
        return len(self._items)
