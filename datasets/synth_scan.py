"""Synthetic scans as :class:`~snowbench.scan.Scan` objects and as SemanticKITTI files.

:func:`generate_scan` turns the generator's points (:mod:`snowbench.datasets.synth_generator`)
into a labelled scan (optionally de-duplicated like the WADS protocol);
:func:`write_semantickitti` / :func:`read_semantickitti` store and read them in the
SemanticKITTI layout, through the same checks as the other KITTI-style readers.
"""

from __future__ import annotations

import errno
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from snowbench.dataset import DatasetError
from snowbench.results import atomic_path, atomic_write_text
from snowbench.scan import NOT_SNOW, SNOW, Scan, index_dtype
from snowbench.sensors import WADS64

from ._io import dedup_points, read_bin, read_label
from .synth_generator import (
    DEFAULT_SNOWFALL_MMH,
    GENERATOR_VERSION,
    MIN_SNOWFALL_MMH,
    SNOW_ID,
    _config,
    _profile,
    generate_points,
    scan_seed,
)

__all__ = ["generate_scan", "write_semantickitti", "read_semantickitti"]


_DEDUP_RULE = ("np.unique(points, axis=0) over (x, y, z, intensity); points in np.unique order; "
               "index map in scan.meta['raw_index'] / ['raw_inverse']")


def _make_scan(points, semantic, ring, profile, source_id, dedup, meta) -> Scan:
    n_raw = len(points)
    if dedup:
        pts, raw_index, raw_inverse = dedup_points(points)
    else:
        pts, raw_index = points, np.arange(n_raw, dtype=index_dtype(n_raw))
        raw_inverse = raw_index
    sem = semantic[raw_index]
    meta = dict(meta)
    meta.update(semantic=sem, n_raw_points=int(n_raw), n_duplicates=int(n_raw - len(pts)),
                raw_index=raw_index, raw_inverse=raw_inverse, deduplicated=bool(dedup))
    label = np.where(sem == SNOW_ID, SNOW, NOT_SNOW).astype(np.int8)
    return Scan(xyz=np.ascontiguousarray(pts[:, :3]), intensity=np.ascontiguousarray(pts[:, 3]),
                intensity_scale=profile.intensity_scale, ring=None if ring is None else ring[raw_index],
                label=label, profile=profile, source_id=source_id, meta=meta)


def generate_scan(seed: int, snowfall_mmh: float = DEFAULT_SNOWFALL_MMH, profile=WADS64,
                  dual_returns: bool | None = None, dedup: bool = False, config="wads-like",
                  source_id: str | None = None) -> Scan:
    """One synthetic scan as a :class:`Scan` (label 1 = snow, 0 = not snow).

    ``meta["semantic"]`` holds the SemanticKITTI ids (110 snow, 111 accumulated snow, 40 road,
    50 building, 10 car, 80 pole, 81 sign, 70 vegetation, 71 trunk, 72 terrain).
    ``dual_returns`` defaults to the profile's (WADS64: on, so raw scans hold duplicates);
    ``dedup=True`` removes exact duplicates with ``np.unique(points, axis=0)`` semantics and
    keeps the index map in ``meta["raw_index"]`` / ``meta["raw_inverse"]``.
    """
    prof = _profile(profile)
    pts, sem, ring = generate_points(seed, snowfall_mmh, prof, dual_returns, config)
    sid = source_id or f"synthetic/{prof.name}/{float(snowfall_mmh):g}mmh/{int(seed)}"
    meta = {"dataset": "synthetic", "seed": int(seed), "snowfall_mmh": float(snowfall_mmh),
            "config": _config(config).name, "dual_returns": prof.dual_return if dual_returns is None else bool(dual_returns)}
    return _make_scan(pts, sem, ring, prof, sid, dedup, meta)


# ---- SemanticKITTI files -------------------------------------------------------------------

def _rates(snowfall_mmh) -> list[float]:
    rates = list(snowfall_mmh) if isinstance(snowfall_mmh, (list, tuple)) else [snowfall_mmh]
    out = []
    for r in rates:
        try:
            f = float(r)
        except (TypeError, ValueError):
            raise DatasetError(f"snowfall_mmh must be a number of mm/h (or a list of them), got {r!r}") from None
        if not np.isfinite(f) or f < 0 or 0 < f < MIN_SNOWFALL_MMH:
            raise DatasetError(f"snowfall_mmh must be 0 (no snow) or >= {MIN_SNOWFALL_MMH:g} mm/h, got {r!r}")
        out.append(f)
    if not out:
        raise DatasetError("snowfall_mmh: empty list of snowfall rates")
    return out


def _write_array(arr: np.ndarray, path: Path) -> None:
    """``arr``'s bytes to ``path`` atomically; a short write (numpy's "N requested and M
    written", no errno) is reported as ``OSError(ENOSPC)`` "disk full" naming ``path``."""
    try:
        with atomic_path(path) as tmp:
            arr.tofile(tmp)
    except OSError as exc:
        if exc.errno is None and "requested and" in str(exc):
            raise OSError(errno.ENOSPC, f"disk full, {exc}", str(path)) from None
        raise


def write_semantickitti(out_dir, n_scans: int, snowfall_mmh=DEFAULT_SNOWFALL_MMH, sensor="wads64",
                        seed: int = 0, dual_returns: bool | None = None, config="wads-like",
                        first_sequence: int = 0) -> list[Path]:
    """Write ``n_scans`` scans per snowfall rate in the SemanticKITTI layout.

    ``out_dir/sequences/SS/velodyne/NNNNNN.bin`` (float32 x 4: x, y, z, intensity on the
    sensor's scale) and ``labels/NNNNNN.label`` (uint32 semantic id, instance 0), raw (dual
    return duplicates kept, as WADS files are). Rate k goes to sequence ``first_sequence + k``;
    scan i of every rate shares its scene. A ``synthetic.json`` beside ``sequences`` records the
    parameters. Returns the written .bin paths.
    """
    rates = _rates(snowfall_mmh)
    if not isinstance(n_scans, (int, np.integer)) or n_scans < 1:
        raise DatasetError(f"n_scans must be a positive integer, got {n_scans!r}")
    prof = _profile(sensor)
    cfg = _config(config)
    out = Path(out_dir)
    written = []
    for k, rate in enumerate(rates):
        seq = out / "sequences" / f"{first_sequence + k:02d}"
        (seq / "velodyne").mkdir(parents=True, exist_ok=True)
        (seq / "labels").mkdir(parents=True, exist_ok=True)
        for i in range(int(n_scans)):
            pts, sem, _ = generate_points(scan_seed(seed, i), rate, prof, dual_returns, cfg)
            b = seq / "velodyne" / f"{i:06d}.bin"
            # Atomic: a full disk never leaves a half file whose size still passes the reader.
            _write_array(pts.astype(np.float32), b)
            _write_array(sem.astype(np.uint32), seq / "labels" / f"{i:06d}.label")
            written.append(b)
    manifest = {"generator": "snowbench.datasets.synthetic", "generator_version": GENERATOR_VERSION,
                "n_scans": int(n_scans), "snowfall_mmh": rates,
                "sensor": prof.name, "seed": int(seed), "dual_returns": dual_returns,
                "first_sequence": int(first_sequence), "config": asdict(cfg)}
    atomic_write_text(out / "synthetic.json", json.dumps(manifest, indent=1))
    return written


def read_semantickitti(bin_path) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 4) float32, semantic (N,) uint32) of one written scan; the checks (missing,
    empty, truncated, NaN, label count) are the KITTI-style readers' (:mod:`._io`)."""
    bin_path = Path(bin_path)
    pts = read_bin(bin_path, 4)  # (N, 4) float32
    lab = read_label(bin_path.parent.parent / "labels" / (bin_path.stem + ".label"), len(pts))
    return pts, lab & 0xFFFF
