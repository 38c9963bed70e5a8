"""Shared file readers and checks of the dataset layer (KITTI-style .bin/.label files).

Every malformed input raises one :class:`snowbench.dataset.DatasetError` whose message names
the file, so a bad file never surfaces as a numpy reshape error deep inside a filter.
"""

from __future__ import annotations

import hashlib
import os
import stat
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from snowbench.dataset import DatasetError
from snowbench.errors import InputError
from snowbench.scan import index_dtype

__all__ = [
    "read_bin",
    "read_label",
    "dedup_points",
    "files_fingerprint",
    "parse_frames",
    "select_frames",
    "require_dir",
]


def require_dir(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{what} folder not found: {path}")
    return path


def _file_size(path: Path, what: str) -> int:
    """``path``'s size in bytes; DatasetError naming it when it is missing, a directory or
    cannot be looked at (a symbolic-link loop, no permission)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise DatasetError(f"{what} not found: {path}") from None
    except OSError as exc:
        raise DatasetError(f"{what} cannot be read: {path} ({exc.strerror or exc})") from None
    if stat.S_ISDIR(st.st_mode):
        raise DatasetError(f"{what} is a directory, not a file: {path}")
    return st.st_size


def check_bin(path, columns: int = 4) -> int:
    """The point count of a KITTI-style point file from its size alone (no read).

    Errors (one DatasetError naming the file): missing, a directory, not readable (e.g. a
    symbolic-link loop), empty, size not a multiple of ``4 * columns`` bytes (truncated).
    """
    path = Path(path)
    size = _file_size(path, "point file")
    rec = 4 * columns
    if size == 0:
        raise DatasetError(f"point file is empty (0 bytes): {path}")
    if size % rec:
        raise DatasetError(
            f"point file is truncated or not float32 x {columns}: {path} has {size} bytes, not a multiple of {rec}"
        )
    return size // rec


def check_label(path, n_points: int) -> None:
    """A SemanticKITTI label file must exist and hold one uint32 per point (size only)."""
    path = Path(path)
    size = _file_size(path, "label file")
    if size % 4:
        raise DatasetError(f"label file is truncated: {path} has {size} bytes, not a multiple of 4 (uint32)")
    if size // 4 != n_points:
        raise DatasetError(
            f"label file has {size // 4} labels but its point file has {n_points} points: {path}"
        )


def preflight_files(paths: Iterable[tuple], columns: int = 4) -> None:
    """``check_bin`` (and ``check_label`` where a label path is given) for every pair."""
    for pair in paths:
        n = check_bin(pair[0], columns)
        if len(pair) > 1 and pair[1] is not None:
            check_label(pair[1], n)


def read_bin(path, columns: int = 4) -> np.ndarray:
    """A KITTI-style point file: float32 x ``columns`` per point -> (N, columns) float32.

    Errors (one DatasetError naming the file): missing, empty, size not a multiple of
    ``4 * columns`` bytes (truncated), NaN or inf anywhere.
    """
    path = Path(path)
    check_bin(path, columns)
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, columns)  # (N, columns) float32
    finite = np.isfinite(pts)
    if not finite.all():
        bad = int(np.count_nonzero(~finite.all(axis=1)))
        raise DatasetError(f"point file holds {bad} point(s) with NaN or inf: {path}")
    return pts


def read_label(path, n_points: int) -> np.ndarray:
    """A SemanticKITTI label file: uint32 per point -> (N,) uint32; the count must match the points."""
    path = Path(path)
    check_label(path, n_points)
    return np.fromfile(path, dtype=np.uint32)  # (N,) uint32


def dedup_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact duplicate removal with ``np.unique(points, axis=0)`` semantics.

    Returns ``(unique, raw_index, raw_inverse)``, equal in value to
    ``np.unique(points, axis=0, return_index=True, return_inverse=True)``: ``unique`` (M, C)
    the lexicographically sorted distinct rows (the order the published evaluations use),
    ``raw_index`` (M,) the first raw row of each, ``raw_inverse`` (N,) the unique row of every
    raw row. The two index maps have the dtype :func:`snowbench.scan.index_dtype` ``(N)``: int32
    for up to 2**31 rows (``np.unique`` gives int64). Rows compare as numbers, as in
    ``np.unique``: ``-0.0`` equals ``0.0`` (the kept row is the first raw copy, sign included). Input must be NaN-free (``read_bin``
    rejects NaN); a NaN is a ValueError here.

    float32 rows of up to 4 columns (the point files) take :func:`_dedup_word_sort` (one stable
    sort of a 64-bit key of the first two columns, the few rows that tie on it sorted again by
    the last two): on WADS frame 042223 on the loaded 2-core development machine 54 ms, against
    98 ms for :func:`_dedup_rank_keys` (which takes over, below 2**20 rows, where more than
    :data:`WORD_SORT_MAX_TIES` such ties would be re-sorted) and 299 ms for ``np.unique``;
    anything else takes :func:`_dedup_lexsort`. ``benchmarks/bench_runner.py`` times np.unique, the
    lexsort, the rank keys and this path side by side; tests/test_datasets_io.py checks the
    equality with ``np.unique`` on real frames.
    """
    points = np.asarray(points)
    if points.ndim != 2:
        raise InputError(f"dedup_points: points must have shape (N, C), got {points.shape}")
    n = points.shape[0]
    if n == 0:
        return points.copy(), np.zeros(0, index_dtype(0)), np.zeros(0, index_dtype(0))
    if points.dtype.kind == "f" and np.isnan(points).any():
        raise InputError("dedup_points: points hold NaN (np.unique's order is undefined for NaN rows)")
    small_f32 = points.dtype == np.float32 and points.shape[1] <= 4
    if small_f32:
        found = _dedup_word_sort(points)
        if found is not None:
            return _dedup_from_order(points, *found)
    order = _dedup_rank_keys(points) if small_f32 and n < (1 << 20) else _dedup_lexsort(points)
    return _dedup_from_order(points, order)


#: At most this many ties on the first word are re-sorted by :func:`_dedup_word_sort` (a loop
#: over their runs); beyond it :func:`dedup_points` takes the rank keys. A WADS frame has 1-4.
WORD_SORT_MAX_TIES = 1024


def _dedup_word_sort(points: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(order, new) of float32 (N, C<=4) points, or None beyond :data:`WORD_SORT_MAX_TIES`.

    ``order`` (N,) is the stable lexicographic row order and ``new`` (N,) bool marks the
    sorted rows that start a new distinct row. A stable sort by the first word (columns 0-1,
    :func:`_sortable_words`) orders the rows by those columns and, among rows equal there, by
    row number; only runs of equal first words whose second words (columns 2-3) differ are
    then sorted again, stably, by the second word. Rows are equal exactly when both words are.
    """
    n = points.shape[0]
    words = _sortable_words(points)
    order = np.argsort(words[0], kind="stable")
    w0 = words[0][order]
    new = np.empty(n, dtype=bool)
    new[0] = True
    np.not_equal(w0[1:], w0[:-1], out=new[1:])
    if len(words) == 1:
        return order, new
    w1 = words[1][order]
    diff = w1[1:] != w1[:-1]
    ties = np.flatnonzero(diff & ~new[1:])  # sorted rows j, j + 1 equal in word 0, not in word 1
    if ties.size > WORD_SORT_MAX_TIES:
        return None
    if ties.size:
        starts = np.flatnonzero(new)
        ends = np.append(starts[1:], n)
        for r in np.unique(np.searchsorted(starts, ties, side="right") - 1).tolist():
            a, b = starts[r], ends[r]
            p = np.argsort(w1[a:b], kind="stable")  # the run's rows are in row order: ties keep it
            order[a:b] = order[a:b][p]
            w1[a:b] = w1[a:b][p]
        np.not_equal(w1[1:], w1[:-1], out=diff)
    new[1:] |= diff
    return order, new


def _dedup_lexsort(points: np.ndarray) -> np.ndarray:
    """(N,) the stable lexicographic order of the rows (first column = primary key)."""
    return np.lexsort(points.T[::-1])


def _sortable_words(points: np.ndarray) -> list[np.ndarray]:
    """float32 (N, C<=4) -> up to two (N,) uint64 words whose unsigned order is the rows' order.

    Each float maps to a uint32 with the same order (sign bit flipped for positives, all bits
    for negatives: the XOR mask is the sign spread by an arithmetic shift, with the top bit
    set); adding 0.0 first folds -0.0 into +0.0 so that equal numbers get equal keys. Two
    columns pack into one word, the earlier column in the high half (on a little-endian machine
    by writing the pair low half first and viewing it as one uint64).
    """
    n, c_count = points.shape
    bits = (points + np.float32(0.0)).view(np.uint32)  # (N, C) uint32
    keys = bits ^ ((bits.view(np.int32) >> np.int32(31)).view(np.uint32) | np.uint32(0x80000000))
    words = []
    for c in range(0, c_count, 2):
        if c + 1 < c_count and sys.byteorder == "little":
            pair = np.empty((n, 2), dtype=np.uint32)
            pair[:, 0], pair[:, 1] = keys[:, c + 1], keys[:, c]
            words.append(pair.view(np.uint64).reshape(n))
            continue
        w = keys[:, c].astype(np.uint64) << np.uint64(32)
        if c + 1 < c_count:
            w |= keys[:, c + 1]
        words.append(w)
    return words


def _dense_rank(w: np.ndarray) -> tuple[np.ndarray, int]:
    """(N,) uint64 dense ranks of ``w`` (equal values, equal ranks) and the number of ranks."""
    o = np.argsort(w)  # not stable: ties get equal ranks, so their order does not matter
    ws = w[o]
    step = np.empty(w.shape[0], dtype=np.uint64)
    step[0] = 0
    np.not_equal(ws[1:], ws[:-1], out=step[1:], casting="unsafe")
    rank = np.empty_like(step)
    rank[o] = np.cumsum(step)
    return rank, int(rank[o[-1]]) + 1


def _dedup_rank_keys(points: np.ndarray) -> np.ndarray:
    """(N,) the stable lexicographic row order of float32 (N, <=4) points via one 64-bit sort.

    Each row becomes the unique integer ``((rank(word0) * n_ranks(word1) + rank(word1)) << b) |
    row`` (b bits hold the row number); sorting these equals a stable sort by (row value, row
    number), and the low bits give the order back. Falls back to the lexsort where the key
    would not fit 64 bits.
    """
    n = points.shape[0]
    words = _sortable_words(points)
    ranks = [_dense_rank(w) for w in words]
    bits = max(int(n - 1).bit_length(), 1)
    span = 1
    for _, d in ranks:
        span *= d
    if span << bits >= 1 << 64:
        return _dedup_lexsort(points)
    key = ranks[0][0]
    for r, d in ranks[1:]:
        key *= np.uint64(d)
        key += r
    key <<= np.uint64(bits)
    key |= np.arange(n, dtype=np.uint64)
    key.sort()
    return (key & np.uint64((1 << bits) - 1)).astype(np.int64)


def _dedup_from_order(points: np.ndarray, order: np.ndarray, new: np.ndarray | None = None):
    """(unique, raw_index, raw_inverse) from the stable row order; ``new`` (N,) bool, True where
    a sorted row starts a new distinct value, is computed from the rows when not given."""
    n = points.shape[0]
    if new is None:
        srt = points[order]  # (N, C) rows in sorted order
        new = np.empty(n, dtype=bool)
        new[0] = True
        np.any(srt[1:] != srt[:-1], axis=1, out=new[1:])
    dt = index_dtype(n)
    raw_index = order[new].astype(dt)
    raw_inverse = np.empty(n, dtype=dt)
    raw_inverse[order] = np.cumsum(new) - 1
    return points[raw_index], raw_index, raw_inverse


def files_fingerprint(paths: Iterable[Path], root: Path) -> str:
    """SHA-256 over (relative name, size) of every file: cheap, and changes when a file does."""
    h = hashlib.sha256()
    root = Path(root)
    for p in sorted(Path(p) for p in paths):
        try:
            rel = p.relative_to(root).as_posix()
        except ValueError:
            rel = p.as_posix()
        h.update(f"{rel}\t{os.path.getsize(p) if p.exists() else -1}\n".encode())
    return h.hexdigest()[:16]


def _frame_key(stem: str):
    return int(stem) if stem.isdigit() else stem


def parse_frames(frames) -> list | None:
    """Normalise a frame selection.

    Accepts ``None`` (all), one frame (``"042223"``, ``42223`` or ``"36/042223"`` to name the
    sequence too), an inclusive range string ``"042223-042230"`` (or ``"042223:042230"``), or a
    list of those. Returns a list of ``(sequence or None, key)`` pairs where key is an int for
    numeric stems (so ``"042223"`` and ``42223`` match), a string otherwise, or an ``(lo, hi)``
    tuple for a range.
    """
    if frames is None:
        return None
    items = [frames] if isinstance(frames, (str, int, np.integer)) else list(frames)
    out: list = []
    for f in items:
        if isinstance(f, (int, np.integer)):
            out.append((None, int(f)))
            continue
        s = str(f).strip()
        seq = None
        if "/" in s:
            seq, _, s = s.rpartition("/")
        for sep in ("-", ":"):
            lo, mid, hi = s.partition(sep)
            if mid and lo.strip().isdigit() and hi.strip().isdigit():
                out.append((seq, (int(lo), int(hi))))
                break
        else:
            out.append((seq, _frame_key(s)))
    return out


def _seq_match(want: str | None, seq: str) -> bool:
    if want is None:
        return True
    return want == seq or (want.isdigit() and seq.isdigit() and int(want) == int(seq))


def select_frames(items: Sequence[tuple[str, str]], frames, where: str) -> list[tuple[str, str]]:
    """The ``(sequence, stem)`` pairs picked by a :func:`parse_frames` selection, in input order.

    A selector that matches no file at all is an error naming ``where``.
    """
    keys = parse_frames(frames)
    if keys is None:
        return list(items)
    chosen: set[tuple[str, str]] = set()
    for want_seq, k in keys:
        if isinstance(k, tuple):
            lo, hi = k
            hit = [(q, s) for q, s in items if _seq_match(want_seq, q) and s.isdigit() and lo <= int(s) <= hi]
            what = f"frame range {lo}-{hi}"
        else:
            hit = [(q, s) for q, s in items if _seq_match(want_seq, q) and _frame_key(s) == k]
            what = f"frame {k!r}"
        if not hit:
            scope = f" in sequence {want_seq}" if want_seq is not None else ""
            raise DatasetError(f"unknown {what}{scope}: no such file under {where}")
        chosen.update(hit)
    return [it for it in items if it in chosen]


def build_scan(raw: np.ndarray, *, dedup: bool, profile, intensity_scale: str, source_id: str,
               label_raw: np.ndarray | None = None, label: np.ndarray | None = None,
               meta: dict | None = None, label_word: np.ndarray | None = None):
    """A :class:`Scan` from raw (N, >=4) points: optional de-duplication, ring from the profile.

    ``label_raw`` (N,) is any per-raw-point array (the semantic ids) carried through
    de-duplication into ``meta["semantic"]``; ``label_word`` (N,) the full label words, into
    ``meta["raw_label"]``; ``label`` (N,) int8 is the ground truth (1 snow, 0 not, -1 ignored).
    Each kept point takes the values of its first raw copy. De-duplication compares all
    columns, like ``np.unique(points, axis=0)``; ``meta["dedup_label_conflicts"]`` counts the
    raw rows whose ``label_raw`` (else ``label``) differs from their kept point's.
    """
    from snowbench.scan import Scan
    from snowbench.sensors import ring_from_elevation

    n_raw = raw.shape[0]
    if dedup:
        pts, raw_index, raw_inverse = dedup_points(raw)
    else:
        pts, raw_index = raw, np.arange(n_raw, dtype=index_dtype(n_raw))
        raw_inverse = raw_index
    meta = dict(meta or {})
    meta.update(n_raw_points=int(n_raw), n_duplicates=int(n_raw - pts.shape[0]),
                raw_index=raw_index, raw_inverse=raw_inverse)
    if label_raw is not None:
        meta["semantic"] = label_raw[raw_index]
    if label_word is not None:
        meta["raw_label"] = label_word[raw_index]
    if label is not None:
        per_row = label_raw if label_raw is not None else label
        meta["dedup_label_conflicts"] = int(np.count_nonzero(per_row != per_row[raw_index][raw_inverse])) if dedup else 0
        label = label[raw_index]
    xyz = np.ascontiguousarray(pts[:, :3])  # (N, 3) float32
    intensity = pts[:, 3] if pts.shape[1] > 3 else None  # (N,) float32
    ring = None
    if profile is not None:
        ring, residual = ring_from_elevation(xyz, profile.elevation_table())
        meta["ring_residual_max_deg"] = float(residual.max()) if residual.size else 0.0
    return Scan(xyz=xyz, intensity=intensity, intensity_scale=intensity_scale, ring=ring, label=label,
                profile=profile, source_id=source_id, meta=meta)


def load_label_map(label_map) -> dict | None:
    """A label-map config: a built-in name (``datasets/configs/<name>.yaml``), a YAML path or a dict."""
    import yaml

    if label_map is None:
        return None
    if isinstance(label_map, dict):
        cfg = dict(label_map)
        src = "<dict>"
    else:
        p = Path(label_map)
        if not p.suffix:
            p = Path(__file__).with_name("configs") / f"{label_map}.yaml"
        if not p.is_file():
            known = sorted(q.stem for q in Path(__file__).with_name("configs").glob("*.yaml"))
            raise DatasetError(f"label map not found: {p} (built-in maps: {', '.join(known)})")
        try:
            cfg = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise DatasetError(f"label map {p} is not valid YAML: {exc}") from None
        src = str(p)
    lm = cfg.get("learning_map") or {}
    bad = {k: v for k, v in lm.items() if v not in (-1, 0, 1)}
    if bad:
        raise DatasetError(f"label map {src}: learning_map values must be 1 (snow), 0 (not snow) or -1 (ignored), got {bad}")
    if cfg.get("learning_map_default", 0) not in (-1, 0, 1):
        raise DatasetError(f"label map {src}: learning_map_default must be 1, 0 or -1")
    cfg["_source"] = src
    return cfg


def apply_label_map(semantic: np.ndarray, cfg: dict) -> np.ndarray:
    """(N,) raw semantic ids -> (N,) int8 ground truth through ``cfg['learning_map']``."""
    lm = {int(k): int(v) for k, v in (cfg.get("learning_map") or {}).items()}
    default = int(cfg.get("learning_map_default", 0))
    semantic = np.asarray(semantic)
    if semantic.dtype in (np.uint8, np.uint16):  # the readers' semantic ids: a lookup table, no sort
        lut = np.full(int(semantic.max()) + 1 if semantic.size else 0, default, dtype=np.int8)
        for k, v in lm.items():
            if 0 <= k < lut.size:
                lut[k] = v
        return lut[semantic]
    ids, inv = np.unique(semantic, return_inverse=True)
    table = np.array([lm.get(int(i), default) for i in ids], dtype=np.int8)
    return table[inv.reshape(-1)]
