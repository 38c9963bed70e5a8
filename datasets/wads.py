"""WADS (Winter Adverse Driving dataSet, Kurup & Bos, Michigan Tech) in the SemanticKITTI layout.

The reader is the KITTI-style reader (:class:`snowbench.datasets.kitti.KittiStyleDataset`)
configured by ``configs/wads.yaml``: its label map (110 -> snow), sensor (``wads64``), intensity
scale and columns, and the split presets below (``release_sequences``, ``splits``,
``role_splits``). This module adds WADS's selection options and protocol flags on top.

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

from snowbench.dataset import DatasetCard, DatasetError
from snowbench.protocols import check_eval_protocol
from snowbench.scan import IGNORED
from snowbench.sensors import SensorProfile, get_profile

from ._io import load_label_map, select_frames
from .kitti import KittiStyleDataset

__all__ = ["WADSDataset", "WADS_SEQUENCES", "WADS_SPLITS", "WADS_ROLE_SPLITS", "SNOW_ID", "ACCUMULATED_SNOW_ID",
           "resolve_sequences_root", "wads_frames", "WADS_MINI_TRAIN", "WADS_MINI_VAL", "WADS_MINI_ALL",
           "WADS_MINI_FINGERPRINT"]

SNOW_ID = 110
ACCUMULATED_SNOW_ID = 111

#: The WADS config (configs/wads.yaml): label map, sensor and the split presets below.
CONFIG = load_label_map("wads")

#: The 20 sequences of the public WADS release.
WADS_SEQUENCES: tuple[str, ...] = tuple(CONFIG["release_sequences"])

#: Sequence-level split presets (``split=NAME``, part chosen by ``subset=``); see configs/wads.yaml.
WADS_SPLITS: dict[str, dict[str, tuple[str, ...]]] = {
    name: {part: tuple(seqs) for part, seqs in parts.items()} for name, parts in CONFIG["splits"].items()}

#: Frame-level role splits of the wads-mini frames (``split="train"`` / ``"val"``, CLI ``--split``).
WADS_ROLE_SPLITS: dict[str, tuple[str, ...]] = {name: tuple(frames) for name, frames in CONFIG["role_splits"].items()}


def wads_frames(sequence: str, first: int, last: int) -> tuple[str, ...]:
    """WADS scan ids ``"SS/FFFFFF"`` of frames ``first..last`` (inclusive) of one sequence."""
    return tuple(f"{sequence}/{i:06d}" for i in range(int(first), int(last) + 1))


def _role_ids(ranges) -> tuple[str, ...]:
    """The scan ids of role-split ranges ``"SS/FIRST-LAST"``."""
    out: tuple[str, ...] = ()
    for r in ranges:
        seq, _, span = r.partition("/")
        lo, _, hi = span.partition("-")
        out += wads_frames(seq, int(lo), int(hi or lo))
    return out


#: The 12 labelled wads-mini frames and their role splits (``wads`` ``split="train"/"val"``), as
#: scan ids; the seen-data records of filters tuned or calibrated on them use these.
WADS_MINI_TRAIN = _role_ids(WADS_ROLE_SPLITS["train"])
WADS_MINI_VAL = _role_ids(WADS_ROLE_SPLITS["val"])
WADS_MINI_ALL = WADS_MINI_TRAIN + WADS_MINI_VAL
#: ``WADSDataset(root=wads-mini).fingerprint()`` of all 12 frames (names and sizes).
WADS_MINI_FINGERPRINT = str(CONFIG["role_splits_fingerprint"])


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


class WADSDataset(KittiStyleDataset):
    """Labelled WADS scans, read lazily (the KITTI-style reader with configs/wads.yaml).

    Parameters
    ----------
    root : str or Path
        Folder holding ``sequences/`` (or the sequence folders directly).
    split : {None, "lisnownet", "outdet", "train", "val"}
        ``"lisnownet"`` / ``"outdet"``: a papers' sequence-level preset, part chosen by
        ``subset``. ``"train"`` / ``"val"``: the frame-level role splits of the wads-mini
        frames (:data:`WADS_ROLE_SPLITS`: 36/042223-042230 and 36/042231-042234; ``subset`` is
        ignored). ``None`` takes every sequence found under ``root``. The presets are the
        ``splits`` and ``role_splits`` of configs/wads.yaml.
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
        Sensor profile name, default ``"wads64"`` (any name of :data:`snowbench.sensors.PROFILES`).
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
    _labels_hint = ""
    _every_sequence_has_files = True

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
        self.velodyne_dir, self.labels_dir = "velodyne", "labels"
        # An unknown profile name stays an UnknownProfileError (a KeyError), as before.
        prof: SensorProfile = profile if isinstance(profile, SensorProfile) else get_profile(profile)
        self._configure(CONFIG, prof, None, None)
        self._missing: list[str] = []
        self._seq_root = resolve_sequences_root(root)
        self._root = self._fp_root = self._seq_root
        self._dirs: dict[str, tuple[Path, Path]] = {}
        self._items = self._discover()  # list of (sequence, stem)

    # ---- discovery -------------------------------------------------------------------------
    def _role_frames(self) -> tuple[str, ...] | None:
        return WADS_ROLE_SPLITS.get(self.split) if isinstance(self.split, str) else None

    def _role_sequences(self, role: tuple[str, ...], present: list[str]) -> list[str]:
        if self.frames is not None:
            raise DatasetError(f"wads: split {self.split!r} already selects frames {', '.join(role)}; "
                               f"give either split= or frames=, not both")
        want = sorted({f.split("/")[0] for f in role})
        missing = [q for q in want if q not in present]
        if missing:
            raise DatasetError(f"wads: split {self.split!r} is the wads-mini frames {', '.join(role)}; "
                               f"sequence {', '.join(missing)} not found under {self._seq_root}")
        return want

    def _preset_sequences(self, present: list[str]) -> list[str]:
        if self.split not in WADS_SPLITS:
            raise DatasetError(f"wads: unknown split {self.split!r}; known: {', '.join(WADS_SPLITS)} "
                               f"(sequence presets, with subset=) or {', '.join(WADS_ROLE_SPLITS)} (wads-mini frames)")
        parts = WADS_SPLITS[self.split]
        if self.subset not in parts:
            raise DatasetError(f"wads: split {self.split!r} has no subset {self.subset!r}; it has {', '.join(parts)}")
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

    def _explicit_sequences(self, present: list[str]) -> list[str]:
        items = [self.sequences] if isinstance(self.sequences, (str, int)) else list(self.sequences)
        want = [_norm_seq(s) for s in items]
        for s in want:
            if s not in present:
                raise DatasetError(f"wads: unknown sequence {s!r}: no folder {self._seq_root / s / 'velodyne'} "
                                   f"(present: {', '.join(present) or 'none'})")
        return want

    def _wanted_sequences(self, present: list[str]) -> list[str]:
        if self.split is not None and self.sequences is not None:
            raise DatasetError("wads: give either split= or sequences=, not both")
        role = self._role_frames()
        if role is not None:
            return self._role_sequences(role, present)
        if self.split is not None:
            return self._preset_sequences(present)
        if self.sequences is not None:
            return self._explicit_sequences(present)
        if not present:
            raise DatasetError(f"wads: no sequence folder with a velodyne/ subfolder under {self._seq_root}")
        return present

    def _select_role_frames(self, items: list[tuple[str, str]], role: tuple[str, ...]) -> list[tuple[str, str]]:
        try:
            chosen = select_frames(items, list(role), str(self._seq_root))
        except DatasetError as exc:
            raise DatasetError(f"wads: split {self.split!r} needs the wads-mini frames {', '.join(role)}: {exc}") from None
        want = len(_role_ids(role))
        if len(chosen) != want:
            raise DatasetError(f"wads: split {self.split!r} needs all {want} wads-mini frames {', '.join(role)}; "
                               f"found {len(chosen)} under {self._seq_root}")
        return chosen

    def _discover(self) -> list[tuple[str, str]]:
        present = sorted(p.name for p in self._seq_root.iterdir() if (p / "velodyne").is_dir())
        wanted = self._wanted_sequences(present)
        for seq in wanted:
            self._dirs[seq] = (self._seq_root / seq / "velodyne", self._seq_root / seq / "labels")
        items = self._list_frames(wanted)
        role = self._role_frames()
        if role is not None:
            return self._select_role_frames(items, role)
        return select_frames(items, self.frames, str(self._seq_root))

    # ---- reading -----------------------------------------------------------------------------
    def _ground_truth(self, semantic: np.ndarray, raw: np.ndarray) -> np.ndarray:
        """The label map's ground truth; with ``lisnownet_relabel``, 110 points with raw
        intensity > 1 are ignored (-1)."""
        label = super()._ground_truth(semantic, raw)
        if self.lisnownet_relabel:
            label[(semantic == SNOW_ID) & (raw[:, 3] > 1)] = IGNORED
        return label

    def cache_protocol(self, index: int) -> dict:
        return {**super().cache_protocol(index), "lisnownet_relabel": bool(self.lisnownet_relabel)}

    def paths(self, index: int) -> tuple[Path, Path]:
        """(point file, label file) of scan ``index``."""
        return super().paths(index)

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
            "scored": _SCORED[self.eval_protocol],
            "split": self.split,
            "subset": self.subset if self.split in WADS_SPLITS else None,
            "sequences": sorted({q for q, _ in self._items}),
            "missing_sequences": list(self._missing),
            "frames": None if self.frames is None else str(self.frames),
            "n_scans": len(self._items),
            "sensor": self._profile.name,
        }


_SCORED = {
    "points": "every point",
    "pixels_nearest": "points that won their pixel in snowbench's projection (nearest wins)",
    "lisnownet_official": "range-image pixels as umautobots/lisnownet eval.py (far-to-near interleaved "
                          "writes, last wins; 110 with intensity/255 > 1/255 counted as negative; "
                          "full 32-bit label == 110; per-frame std ddof=0 in official_per_frame)",
}
