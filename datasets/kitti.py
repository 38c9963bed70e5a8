"""Generic KITTI-style point folders (.bin + optional .label) with a label-map YAML.

For datasets that share the SemanticKITTI file format but not WADS's classes: SnowyKITTI,
SemanticSTF, your own exports. Layouts understood (``ROOT`` = the ``root`` argument):

- ``ROOT/sequences/SS/velodyne/*.bin`` (+ ``ROOT/sequences/SS/labels/*.label``);
- ``ROOT/SS/velodyne/*.bin`` (+ ``ROOT/SS/labels/*.label``);
- ``ROOT/velodyne/*.bin`` (+ ``ROOT/labels/*.label``): one sequence named after ``ROOT``;
- ``ROOT/*.bin`` (+ ``ROOT/*.label`` beside them): one sequence named after ``ROOT``.

The label map (a built-in name from ``datasets/configs/``: ``wads``, ``cadc``, ``snowykitti``,
``semanticstf``; a YAML path; or a dict) follows semantic-kitti.yaml: ``label_mask`` (default
0xFFFF), ``learning_map`` raw id -> 1 snow / 0 not snow / -1 ignored, ``learning_map_default``
for ids not listed, plus optional ``sensor``, ``intensity_scale``, ``columns`` and
``has_labels`` defaults. Without a label map, scans carry no labels.

This is also the reader of the ``wads`` dataset: :class:`snowbench.datasets.wads.WADSDataset`
is this class configured by ``configs/wads.yaml`` (its label map, sensor and split presets),
with WADS's selection options on top.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snowbench.dataset import Dataset, DatasetCard, DatasetError
from snowbench.sensors import SensorProfile, estimate_profile, get_profile

from ._io import (
    apply_label_map,
    build_scan,
    files_fingerprint,
    load_label_map,
    preflight_files,
    read_bin,
    read_label,
    select_frames,
)

__all__ = ["KittiStyleDataset"]


class KittiStyleDataset(Dataset):
    """Lazy reader of a KITTI-style folder.

    Parameters
    ----------
    root : str or Path
        Dataset folder (see the module docstring for the layouts).
    label_map : str, Path or dict, optional
        Label-map config; ``None`` = no labels.
    sequences : list, optional
        Sequence folders to read (default: all found).
    frames : str, int or list, optional
        Frame selection as in :class:`snowbench.datasets.wads.WADSDataset`.
    sensor : str or SensorProfile, optional
        Profile name (``"wads64"``, ``"vlp32c"``, or one added with
        :func:`snowbench.sensors.register_sensor`) or ``"generic"`` (estimated from the first
        scan read, see :func:`snowbench.sensors.estimate_profile`). Default: the label map's
        ``sensor`` key, else ``"generic"``.
    intensity_scale : {"raw255", "unit"}, optional
        Default: the label map's key, else the profile's.
    columns : int, optional
        float32 values per point in the .bin files (default: the label map's, else 4).
    dedup : bool
        Exact duplicate removal with ``np.unique(points, axis=0)`` semantics (default True).
    velodyne_dir, labels_dir : str
        Sub-folder names (default ``"velodyne"`` and ``"labels"``).
    """

    card = DatasetCard(name="kitti", title="KITTI-style point folder", has_labels=True, sensor="generic")
    _labels_hint = " (label map given)"  # appended to "labels folder not found"
    _every_sequence_has_files = False     # True: a sequence folder without .bin files is an error

    def __init__(self, root=None, label_map=None, sequences=None, frames=None, sensor=None,
                 intensity_scale=None, columns=None, dedup=True, velodyne_dir="velodyne",
                 labels_dir="labels") -> None:
        self.root = root
        self.label_map = label_map
        self.sequences = sequences
        self.frames = frames
        self.sensor = sensor
        self.intensity_scale = intensity_scale
        self.columns = columns
        self.dedup = dedup
        self.velodyne_dir = velodyne_dir
        self.labels_dir = labels_dir
        if root is None:
            raise DatasetError("kitti: no dataset root given: pass root=<folder>")
        self._root = Path(root).expanduser()
        if not self._root.is_dir():
            raise DatasetError(f"kitti: dataset root folder not found: {self._root}")
        self._configure(label_map, sensor, intensity_scale, columns)
        cfg = self._cfg or {}
        self.card = DatasetCard(
            name="kitti", title=str(cfg.get("title", f"KITTI-style folder {self._root.name}")),
            has_labels=self._has_labels, sensor=self._sensor_name,
            notes=f"label map: {cfg.get('_source', 'none')}",
        )
        self._fp_root = self._root  # fingerprint names are relative to this folder
        self._dirs: dict[str, tuple[Path, Path]] = {}  # sequence -> (points folder, labels folder)
        self._items = self._discover()

    # ---- configuration (shared with the WADS reader) ----------------------------------------
    def _configure(self, label_map, sensor, intensity_scale, columns) -> None:
        """Label map, columns, profile and intensity scale from the arguments and the label map."""
        name = self.card.name
        self._cfg = load_label_map(label_map)
        cfg = self._cfg or {}
        self._has_labels = self._cfg is not None and bool(cfg.get("has_labels", True))
        self._columns = int(columns if columns is not None else cfg.get("columns", 4))
        if self._columns < 3:
            raise DatasetError(f"{name}: columns must be >= 3 (x, y, z), got {self._columns}")
        sensor_name = sensor if sensor is not None else cfg.get("sensor", "generic")
        self._profile: SensorProfile | None = None
        if isinstance(sensor_name, SensorProfile):
            self._profile = sensor_name
        elif sensor_name != "generic":
            try:
                self._profile = get_profile(sensor_name)
            except KeyError as exc:
                raise DatasetError(f"{name}: {exc.args[0]}") from None
        self._sensor_name = sensor_name if isinstance(sensor_name, str) else sensor_name.name
        self._intensity_scale = intensity_scale or cfg.get("intensity_scale") or (
            self._profile.intensity_scale if self._profile else None)

    # ---- discovery -------------------------------------------------------------------------
    def _find_sequences(self) -> None:
        """Fill ``self._dirs`` from the layouts of the module docstring."""
        root = self._root
        base = root / "sequences" if (root / "sequences").is_dir() else root
        if (base / self.velodyne_dir).is_dir():
            self._dirs[root.name] = (base / self.velodyne_dir, base / self.labels_dir)
        elif any(base.glob("*.bin")):
            self._dirs[root.name] = (base, base)
        else:
            for p in sorted(base.iterdir()):
                if (p / self.velodyne_dir).is_dir():
                    self._dirs[p.name] = (p / self.velodyne_dir, p / self.labels_dir)
        if not self._dirs:
            raise DatasetError(f"kitti: no .bin files or {self.velodyne_dir}/ folders under {root}")

    def _pick_sequences(self, seqs: list[str]) -> list[str]:
        if self.sequences is None:
            return seqs
        want = [self.sequences] if isinstance(self.sequences, (str, int)) else list(self.sequences)
        norm = []
        for s in map(str, want):
            hit = [q for q in seqs if q == s or (q.isdigit() and s.isdigit() and int(q) == int(s))]
            if not hit:
                raise DatasetError(f"kitti: unknown sequence {s!r} under {self._root} (present: {', '.join(seqs)})")
            norm += hit
        return norm

    def _list_frames(self, seqs: list[str]) -> list[tuple[str, str]]:
        """``(sequence, stem)`` of every point file of ``seqs``; the labels folder must exist when
        the label map gives labels."""
        items = []
        for q in seqs:
            pts_dir, lab_dir = self._dirs[q]
            if self._has_labels and not lab_dir.is_dir():
                raise DatasetError(f"{self.card.name}: labels folder not found: {lab_dir}{self._labels_hint}")
            stems = sorted(p.stem for p in pts_dir.glob("*.bin"))
            if not stems and self._every_sequence_has_files:
                raise DatasetError(f"{self.card.name}: no .bin files in {pts_dir}")
            items += [(q, s) for s in stems]
        return items

    def _discover(self) -> list[tuple[str, str]]:
        self._find_sequences()
        items = self._list_frames(self._pick_sequences(list(self._dirs)))
        if not items:
            raise DatasetError(f"kitti: no .bin files under {self._root}")
        return select_frames(items, self.frames, str(self._root))

    # ---- Dataset API -------------------------------------------------------------------------
    def scan_ids(self) -> list[str]:
        return [f"{q}/{s}" for q, s in self._items]

    def sequence_of(self, index: int) -> str:
        return self._items[index][0]

    def paths(self, index: int) -> tuple[Path, Path | None]:
        """(point file, label file or ``None`` without labels) of scan ``index``."""
        q, s = self._items[index]
        pts_dir, lab_dir = self._dirs[q]
        return pts_dir / f"{s}.bin", (lab_dir / f"{s}.label" if self._has_labels else None)

    def profile_for(self, raw: np.ndarray | None = None) -> SensorProfile:
        """The sensor profile; a ``generic`` one is estimated once, from the first scan read."""
        if self._profile is None:
            if raw is None:
                raw = read_bin(self.paths(0)[0], self._columns)
            try:
                self._profile = estimate_profile(raw[:, :3], raw[:, 3] if raw.shape[1] > 3 else None,
                                                 intensity_scale=self._intensity_scale)
            except ValueError as exc:
                raise DatasetError(f"{self.card.name}: cannot estimate a generic profile from {self.paths(0)[0]}: {exc}") from None
        return self._profile

    def cache_profile(self) -> SensorProfile:
        return self.profile_for()

    def cache_protocol(self, index: int) -> dict:
        cfg = {k: v for k, v in (self._cfg or {}).items() if k != "_source"}
        return {"dedup": bool(self.dedup), "label_map": cfg if self._has_labels else None, "columns": self._columns,
                "profile": self.profile_for(), "intensity_scale": self._intensity_scale,
                "item": list(self._items[index]), "paths": [str(p) for p in self.paths(index) if p is not None]}

    def _ground_truth(self, semantic: np.ndarray, raw: np.ndarray) -> np.ndarray:
        """(N,) int8 ground truth of the raw points from their (N,) semantic ids (the label map)."""
        return apply_label_map(semantic, self._cfg)

    def read(self, index: int):
        bin_path, label_path = self.paths(index)
        raw = read_bin(bin_path, self._columns)  # (N, C) float32
        profile = self.profile_for(raw if index == 0 else None)
        label = sem = word = None
        if label_path is not None:
            word = read_label(label_path, raw.shape[0])  # (N,) uint32
            mask = int(self._cfg.get("label_mask", 0xFFFF))
            sem = word & np.uint32(mask)  # (N,) semantic ids; uint16 where the mask fits 16 bits
            if mask <= 0xFFFF:
                sem = sem.astype(np.uint16)
            label = self._ground_truth(sem, raw)
        q, s = self._items[index]
        name = self.card.name
        scale = self._intensity_scale or profile.intensity_scale
        return build_scan(raw[:, :4] if raw.shape[1] > 4 else raw, dedup=self.dedup, profile=profile,
                          intensity_scale=scale, source_id=f"{name}/{q}/{s}", label_raw=sem, label=label,
                          label_word=word, meta={"dataset": name, "sequence": q, "frame": s, "path": str(bin_path)})

    def preflight(self, indices) -> None:
        preflight_files((self.paths(i) for i in indices), self._columns)

    def protocol(self) -> dict:
        return {
            "dataset": "kitti", "root_name": self._root.name,
            "label_map": (self._cfg or {}).get("_source"),
            "dedup": bool(self.dedup),
            "dedup_rule": "np.unique(points, axis=0) over (x, y, z, intensity); index map in scan.meta['raw_index']"
            if self.dedup else "none",
            "sensor": self._sensor_name, "n_scans": len(self._items),
        }

    def fingerprint(self) -> str:
        files = []
        for i in range(len(self._items)):
            b, lab = self.paths(i)
            files += [b] + ([lab] if lab is not None else [])
        return files_fingerprint(files, self._fp_root)

    def __len__(self) -> int:
        return len(self._items)
