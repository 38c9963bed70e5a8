"""WADS (Winter Adverse Driving dataSet, Kurup & Bos, Michigan Tech) in the SemanticKITTI layout.

Layout: ``ROOT/sequences/SS/velodyne/FFFFFF.bin`` and ``ROOT/sequences/SS/labels/FFFFFF.label``
(``ROOT`` may also be the ``sequences`` folder itself). ``.bin`` = float32 x 4 (x, y, z,
intensity 0..255 as whole numbers); ``.label`` = uint32 per point, semantic id = ``label & 0xFFFF``.

Ground truth (WADS, Kurup & Bos 2021; docs/sources.md#wads): 110 (active falling snow) -> 1 = snow; 111 (accumulated
snow, a surface a filter must keep) and every other id -> 0 = not snow.

Protocol flags (recorded by :meth:`WADSDataset.protocol`):

- ``dedup`` (default True): exact duplicates (dual returns, ~40 % of raw points) are removed
  with ``np.unique(points, axis=0)`` semantics before scoring, as LiSnowNet, 3D-OutDet and CRFOR
  do. Points then come in ``np.unique`` order; ``scan.meta["raw_index"]`` (first raw row of each
  point) and ``scan.meta["raw_inverse"]`` (the point of every raw row) keep the index map, and
  each point takes its first raw row's label (the copies always share one).
- ``lisnownet_relabel`` (default False): LiSnowNet's evaluation marks 110 points with raw
  intensity > 1 as ignored (label -1) (umautobots/lisnownet ``tools/datasets/base.py``, "a dirty
  fix"). Opt-in only.
- ``eval_protocol`` (default ``"points"``): what is scored, see :mod:`snowbench.protocols`.
  ``"points"`` scores every point; ``"pixels_nearest"`` only the points that won their pixel
  in snowbench's projection; ``"lisnownet_official"`` reproduces the official LiSnowNet
  ``eval.py`` (range-image pixels, its pixel winner, 110 with intensity > 1 counted as
  negatives, full 32-bit label compared with 110). It needs ``dedup=True`` and excludes
  ``lisnownet_relabel`` (the official rule relabels on its own). ``scan.meta["raw_label"]``
  keeps every point's full 32-bit label word for it.

Citation: Kurup, A. and Bos, J., "DSOR: A scalable statistical filter for removing falling snow
from LiDAR point clouds in severe winter weather", arXiv:2109.07078, 2021; Bos, J. et al.,
"Autonomy at the end of the earth", SPIE 11415, 2020. Licence CC BY-NC-SA 4.0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snowbench.cache import cached_scan
from snowbench.dataset import Dataset, DatasetCard, DatasetError
from snowbench.protocols import check_eval_protocol
from snowbench.scan import IGNORED, NOT_SNOW, SNOW, Scan
from snowbench.sensors import SensorProfile, get_profile, ring_from_elevation

from ._io import (
    dedup_points,
    files_fingerprint,
    preflight_files,
    read_bin,
    read_label,
    select_frames,
)

__all__ = ["WADSDataset", "WADS_SEQUENCES", "WADS_SPLITS", "WADS_ROLE_SPLITS", "SNOW_ID", "ACCUMULATED_SNOW_ID", "resolve_sequences_root"]

SNOW_ID = 110
ACCUMULATED_SNOW_ID = 111

# The 20 sequences of the public WADS release.
WADS_SEQUENCES = ("11", "12", "13", "14", "15", "16", "17", "18", "20", "22", "23", "24", "26",
                  "28", "30", "34", "35", "36", "37", "76")

# Split presets. lisnownet: umautobots/lisnownet tools/datasets/wads.py (37 dropped as a copy of
# 36). outdet: test/val from 3D-OutDet (docs/sources.md#3d-outdet); its train list here is "every
# other sequence", **unverified** against the 3D-OutDet code.
WADS_SPLITS: dict[str, dict[str, tuple[str, ...]]] = {
    "lisnownet": {
        "train": ("11", "12", "13", "14", "16", "17", "18", "20", "23", "24", "26", "28", "34", "35", "36", "76"),
        "test": ("15", "22", "30"),
    },
    "outdet": {
        "train": ("14", "15", "18", "20", "24", "28", "34", "36", "37"),
        "val": ("11", "16"),
        "test": ("12", "13", "17", "22", "23", "26", "30", "35", "76"),
    },
}


# Frame-level role splits of the wads-mini frames (sequence 36, 042223-042234), selected by name
# (``split="train"`` / ``"val"``, CLI ``--split``). ``val`` frames are validation frames: the
# recipe changes and defaults declared in the filters' cards were chosen while looking at them
# (docs/liornet.md, docs/classical-lior.md). There is no test split in the repository: a test set
# is what a user brings (any other WADS frames).
WADS_ROLE_SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("36/042223-042230",),
    "val": ("36/042231-042234",),
}


def resolve_sequences_root(root) -> Path:
    """``ROOT/sequences`` when it exists, else ``ROOT`` (which then holds the sequence folders)."""
    if root is None:
        raise DatasetError("no dataset root given: pass root=<folder holding sequences/ or the sequence folders>")
    root = Path(root).expanduser()
    if not root.is_dir():
        raise DatasetError(f"dataset root folder not found: {root}")
    seq = root / "sequences"
    return seq if seq.is_dir() else root


def _norm_seq(s) -> str:
    s = str(s).strip()
    return f"{int(s):02d}" if s.isdigit() else s


class WADSDataset(Dataset):
    """Labelled WADS scans, read lazily.

    Parameters
    ----------
    root : str or Path
        Folder holding ``sequences/`` (or the sequence folders directly).
    split : {None, "lisnownet", "outdet", "train", "val"}
        ``"lisnownet"`` / ``"outdet"``: a papers' sequence-level preset, part chosen by
        ``subset``. ``"train"`` / ``"val"``: the frame-level role splits of the wads-mini
        frames (:data:`WADS_ROLE_SPLITS`: 36/042223-042230 and 36/042231-042234; ``subset`` is
        ignored). ``None`` takes every sequence found under ``root``.
    subset : {"train", "val", "test"}
        Part of a paper preset (default ``"test"``); ignored otherwise. ``lisnownet`` has no
        ``val``.
    sequences : list of str/int, optional
        Explicit sequence selection (cannot be combined with ``split``).
    frames : str, int or list, optional
        Frame selection inside the chosen sequences: ``"042223"``, ``42223``, ``"36/042223"``,
        an inclusive range ``"042223-042230"``, or a list of those. Unknown frames are an error.
    dedup : bool
        Remove exact duplicate points (``np.unique`` semantics), default True.
    lisnownet_relabel : bool
        Mark 110 points with raw intensity > 1 as ignored (an approximation of LiSnowNet's
        relabel; the official code counts them as negatives, see ``eval_protocol``), default False.
    eval_protocol : {"points", "pixels_nearest", "lisnownet_official"}
        What is scored (:mod:`snowbench.protocols`), default ``"points"`` (every point).
    allow_missing : bool
        With a preset, skip preset sequences absent under ``root`` instead of failing (the
        protocol then lists only the sequences read). Default False.
    profile : str
        Sensor profile name, default ``"wads64"``.
    """

    card = DatasetCard(
        name="wads",
        title="WADS: Winter Adverse Driving dataSet (SemanticKITTI layout)",
        citation="Kurup & Bos 2021 (DSOR, arXiv:2109.07078); Bos et al. 2020 (SPIE 11415)",
        has_labels=True,
        sensor="wads64",
        license="CC BY-NC-SA 4.0",
        notes="positive class 110 (falling snow); 111 (accumulated snow) is not snow",
    )

    def __init__(self, root=None, split=None, subset="test", sequences=None, frames=None,
                 dedup=True, lisnownet_relabel=False, allow_missing=False, profile="wads64",
                 eval_protocol="points") -> None:
        self.root = root
        self.split = split
        self.subset = subset
        self.sequences = sequences
        self.frames = frames
        self.dedup = dedup
        self.lisnownet_relabel = lisnownet_relabel
        self.eval_protocol = eval_protocol
        try:
            check_eval_protocol(eval_protocol, "wads")
        except ValueError as exc:
            raise DatasetError(str(exc)) from None
        if eval_protocol == "lisnownet_official" and (not dedup or lisnownet_relabel):
            raise DatasetError("wads: eval_protocol='lisnownet_official' needs dedup=True and lisnownet_relabel=False "
                               "(the official evaluation de-duplicates and relabels on its own)")
        self.allow_missing = allow_missing
        self.profile = profile
        self._profile: SensorProfile = profile if isinstance(profile, SensorProfile) else get_profile(profile)
        self._missing: list[str] = []
        self._seq_root = resolve_sequences_root(root)
        self._items = self._discover()  # list of (sequence, stem)

    # ---- discovery -------------------------------------------------------------------------
    def _role_frames(self) -> tuple[str, ...] | None:
        return WADS_ROLE_SPLITS.get(self.split) if isinstance(self.split, str) else None

    def _wanted_sequences(self, present: list[str]) -> list[str]:
        if self.split is not None and self.sequences is not None:
            raise DatasetError("wads: give either split= or sequences=, not both")
        role = self._role_frames()
        if role is not None:
            if self.frames is not None:
                raise DatasetError(f"wads: split {self.split!r} already selects frames {', '.join(role)}; "
                                   f"give either split= or frames=, not both")
            want = sorted({f.split("/")[0] for f in role})
            missing = [q for q in want if q not in present]
            if missing:
                raise DatasetError(f"wads: split {self.split!r} is the wads-mini frames {', '.join(role)}; "
                                   f"sequence {', '.join(missing)} not found under {self._seq_root}")
            return want
        if self.split is not None:
            if self.split not in WADS_SPLITS:
                raise DatasetError(f"wads: unknown split {self.split!r}; known: {', '.join(WADS_SPLITS)} "
                                   f"(sequence presets, with subset=) or {', '.join(WADS_ROLE_SPLITS)} (wads-mini frames)")
            parts = WADS_SPLITS[self.split]
            if self.subset not in parts:
                raise DatasetError(
                    f"wads: split {self.split!r} has no subset {self.subset!r}; it has {', '.join(parts)}"
                )
            want = list(parts[self.subset])
            missing = [s for s in want if s not in present]
            if missing and not self.allow_missing:
                raise DatasetError(
                    f"wads: split {self.split}/{self.subset} needs sequence(s) {', '.join(missing)}, "
                    f"not found under {self._seq_root} (pass allow_missing=True to use the rest)"
                )
            self._missing = missing
            want = [s for s in want if s in present]
            if not want:
                raise DatasetError(f"wads: none of split {self.split}/{self.subset}'s sequences is under {self._seq_root}")
            return want
        if self.sequences is not None:
            items = [self.sequences] if isinstance(self.sequences, (str, int)) else list(self.sequences)
            want = [_norm_seq(s) for s in items]
            for s in want:
                if s not in present:
                    raise DatasetError(
                        f"wads: unknown sequence {s!r}: no folder {self._seq_root / s / 'velodyne'} "
                        f"(present: {', '.join(present) or 'none'})"
                    )
            return want
        if not present:
            raise DatasetError(f"wads: no sequence folder with a velodyne/ subfolder under {self._seq_root}")
        return present

    def _discover(self) -> list[tuple[str, str]]:
        present = sorted(p.name for p in self._seq_root.iterdir() if (p / "velodyne").is_dir())
        items: list[tuple[str, str]] = []
        for seq in self._wanted_sequences(present):
            vel = self._seq_root / seq / "velodyne"
            lab = self._seq_root / seq / "labels"
            if not lab.is_dir():
                raise DatasetError(f"wads: labels folder not found: {lab}")
            stems = sorted(p.stem for p in vel.glob("*.bin"))
            if not stems:
                raise DatasetError(f"wads: no .bin files in {vel}")
            items += [(seq, s) for s in stems]
        role = self._role_frames()
        if role is not None:
            try:
                chosen = select_frames(items, list(role), str(self._seq_root))
            except DatasetError as exc:
                raise DatasetError(f"wads: split {self.split!r} needs the wads-mini frames {', '.join(role)}: {exc}") from None
            want = sum(int(hi) - int(lo) + 1 for lo, hi in (f.split("/")[1].split("-") for f in role))
            if len(chosen) != want:
                raise DatasetError(f"wads: split {self.split!r} needs all {want} wads-mini frames {', '.join(role)}; "
                                   f"found {len(chosen)} under {self._seq_root}")
            return chosen
        return select_frames(items, self.frames, str(self._seq_root))

    # ---- Dataset API -------------------------------------------------------------------------
    def scan_ids(self) -> list[str]:
        return [f"{q}/{s}" for q, s in self._items]

    def sequence_of(self, index: int) -> str:
        return self._items[index][0]

    def paths(self, index: int) -> tuple[Path, Path]:
        """(point file, label file) of scan ``index``."""
        q, s = self._items[index]
        return (self._seq_root / q / "velodyne" / f"{s}.bin", self._seq_root / q / "labels" / f"{s}.label")

    def load(self, index: int) -> Scan:
        """Scan ``index``, through the on-disk scan cache (:mod:`snowbench.cache`) when enabled."""
        paths = self.paths(index)
        protocol = {"dedup": bool(self.dedup), "lisnownet_relabel": bool(self.lisnownet_relabel),
                    "profile": self._profile, "item": list(self._items[index]), "paths": [str(p) for p in paths]}
        return cached_scan("wads", paths, protocol, lambda: self._load_uncached(index), profile=self._profile,
                           code_modules=(__name__,))

    def _load_uncached(self, index: int) -> Scan:
        bin_path, label_path = self.paths(index)
        raw = read_bin(bin_path)  # (N_raw, 4) float32
        raw_label = read_label(label_path, raw.shape[0])  # (N_raw,) uint32
        n_raw = raw.shape[0]
        if self.dedup:
            pts, raw_index, raw_inverse = dedup_points(raw)  # (N, 4), (N,), (N_raw,)
            raw_sem = (raw_label & 0xFFFF).astype(np.uint16)
            sem = raw_sem[raw_index]
            word = raw_label[raw_index]  # (N,) uint32 of the first raw copy, as np.unique(return_index=True)
            conflicts = int(np.count_nonzero(raw_sem != sem[raw_inverse]))
        else:
            pts = raw
            raw_index = np.arange(n_raw, dtype=np.int64)
            raw_inverse = raw_index
            sem = (raw_label & 0xFFFF).astype(np.uint16)
            word = raw_label
            conflicts = 0
        xyz = pts[:, :3]  # (N, 3) float32
        intensity = pts[:, 3]  # (N,) float32, 0..255
        label = np.where(sem == SNOW_ID, SNOW, NOT_SNOW).astype(np.int8)  # (N,)
        if self.lisnownet_relabel:
            label[(sem == SNOW_ID) & (intensity > 1)] = IGNORED
        ring, residual = ring_from_elevation(xyz, self._profile.elevation_table())
        q, s = self._items[index]
        meta = {
            "dataset": "wads", "sequence": q, "frame": s, "path": str(bin_path),
            "n_raw_points": int(n_raw), "n_duplicates": int(n_raw - pts.shape[0]),
            "raw_index": raw_index, "raw_inverse": raw_inverse, "semantic": sem, "raw_label": word,
            "dedup_label_conflicts": conflicts,
            "ring_residual_max_deg": float(residual.max()) if residual.size else 0.0,
        }
        return Scan(xyz=xyz, intensity=intensity, intensity_scale="raw255", ring=ring, label=label,
                    profile=self._profile, source_id=f"wads/{q}/{s}", meta=meta)

    def preflight(self, indices) -> None:
        preflight_files((self.paths(i) for i in indices), 4)

    def protocol(self) -> dict:
        return {
            "dataset": "wads",
            "positive_class": "semantic id 110 (label & 0xFFFF); 111 and all others are not snow",
            "dedup": bool(self.dedup),
            "dedup_rule": ("np.unique(points, axis=0) over (x, y, z, intensity); points in np.unique order; "
                           "label of the first raw copy; index map in scan.meta['raw_index'] / ['raw_inverse']")
            if self.dedup else "none (raw files, duplicates kept)",
            "lisnownet_relabel": bool(self.lisnownet_relabel),
            "relabel_rule": "110 with raw intensity > 1 -> ignored" if self.lisnownet_relabel else "none",
            "eval_protocol": self.eval_protocol,
            "scored": {"points": "every point",
                       "pixels_nearest": "points that won their pixel in snowbench's projection (nearest wins)",
                       "lisnownet_official": "range-image pixels as umautobots/lisnownet eval.py (far-to-near interleaved "
                                             "writes, last wins; 110 with intensity/255 > 1/255 counted as negative; "
                                             "full 32-bit label == 110; per-frame std ddof=0 in official_per_frame)",
                       }[self.eval_protocol],
            "split": self.split,
            "subset": self.subset if self.split in WADS_SPLITS else None,
            "sequences": sorted({q for q, _ in self._items}),
            "missing_sequences": list(self._missing),
            "frames": None if self.frames is None else str(self.frames),
            "n_scans": len(self._items),
            "sensor": self._profile.name,
        }

    def fingerprint(self) -> str:
        files = [p for i in range(len(self._items)) for p in self.paths(i)]
        return files_fingerprint(files, self._seq_root)

    def __len__(self) -> int:
        return len(self._items)
