"""Content-addressed on-disk cache of decoded, de-duplicated scans.

Reading a WADS frame is cheap; de-duplicating it and assigning rings is not, and a run loads
every scan once per filter (one work unit per filter x sequence). The dataset layer therefore
stores each loaded :class:`~snowbench.scan.Scan` once, as uncompressed ``.npy`` files that later
units and later runs memory-map. Every load returns a new Scan object (per-filter isolation:
its arrays are read-only, its ``meta`` dict its own).

Within one run, a process also keeps the scans it loaded in memory (:func:`remember_scans`,
which the runner opens around each unit with the run's id), so that the run's later units in
that process skip the entry's reads and CRC checks (about 10 ms a WADS frame): up to
``SNOWBENCH_SCAN_MEMORY`` bytes (K/M/G suffix; default 256M, ``0`` turns it off, and it is off
under an address-space limit unless set), the first scans loaded kept, none evicted (a unit
walks its scans in order, so evicting the oldest would miss every time once the run's scans
do not fit). Those units get new Scan objects over the same read-only arrays, whose owning
arrays are made read-only too. A block with another run's id forgets the scans first, and
:func:`forget_scans` frees them.

Where: ``$SNOWBENCH_CACHE/scans-v1/`` (default ``$XDG_CACHE_HOME/snowbench`` or
``~/.cache/snowbench``). Delete that folder to clear the cache.

Key (SHA-256 of): the dataset kind; every source file's resolved path, size and ``mtime_ns``
(a stat, not a content hash: a hit must not read the sources, and a hash costs a full read of
every file on every load); the protocol that shapes the arrays (de-dup on/off, label map,
relabelling, sensor profile, ...); and a hash of the loader code (the dataset layer's modules),
so editing a reader invalidates its entries.

Entry: a folder ``<key[:2]>/<key>/`` with one ``.npy`` per array and ``entry.json`` (the key's
inputs, every array's dtype, shape and CRC-32, the scalar metadata). Arrays are stored in the
smallest dtype that holds them exactly (:func:`_narrowed`: integers in the narrowest integer
type their range fits, whole-number floats such as WADS's 0..255 intensities as integers) and
cast back to their own dtype on read, so a hit equals a fresh build bit for bit, dtypes
included; the coordinates and the index maps (int32, :func:`snowbench.scan.index_dtype`) are
stored as they are and memory-mapped. A WADS frame's entry is about 3.5 MB (5.8 MB with int64
index maps and no narrowing; docs/scale.md). Entries of an older entry version
(``_ENTRY_VERSION`` is in the key) are never read again; the size bound removes them as the
cache fills. Written into a temporary folder and renamed into place, so concurrent writers of
one key never mix files (the loser of the race discards its copy). On read every array's dtype,
shape and CRC-32 and the recorded source fingerprint are checked; an entry that fails is
removed and rebuilt, never trusted.

Size bound: ``SNOWBENCH_CACHE_SIZE`` (bytes, or with a K/M/G suffix; default 4G); after each
write the least recently used entries (by the time of their last hit) are removed until the
cache fits. ``SNOWBENCH_NO_CACHE=1`` in the environment, or :func:`use_cache` ``(False)`` around
the loads (``run_benchmark(cache=False)``, ``snowbench run --no-cache``), disables the cache:
scans are then built from the sources on every load, exactly as without this module.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
import zlib
from collections.abc import Callable, Iterable
from dataclasses import fields, is_dataclass
from pathlib import Path

import numpy as np

from snowbench.errors import ConfigError

__all__ = ["cache_root", "cache_enabled", "use_cache", "cache_max_bytes", "cached_scan", "scan_key", "source_fingerprint",
           "clear_cache", "remember_scans", "forget_scans", "scan_memory_bytes", "remember_room", "scan_nbytes", "CACHE_FORMAT"]

log = logging.getLogger("snowbench.cache")

CACHE_FORMAT = "scans-v1"
# 2: arrays narrowed to their smallest exact dtype (entry.json "as": the dtype to restore) and the
# index maps int32. Part of every key, so entries written by version 1 (int64 maps) are not hit.
_ENTRY_VERSION = 2
DEFAULT_MAX_BYTES = 4 << 30
STALE_TEMP_S = 3600  # temporary folders older than this (a killed writer's) are removed on eviction
_SCAN_FIELDS = ("xyz", "intensity", "reflectivity", "ring", "label")
# Stored as they are (memory-mapped on a hit): the coordinates and the index maps.
_AS_IS = ("xyz", "meta.raw_index", "meta.raw_inverse")
# Integer types a stored array may be narrowed to, smallest first.
_NARROW_INTS = tuple(np.dtype(t) for t in ("u1", "i1", "u2", "i2", "u4", "i4"))
# Modules whose code shapes a loaded scan; their bytes are part of every key.
_CODE_MODULES = ("snowbench.scan", "snowbench.sensors", "snowbench.datasets._io")


def cache_root() -> Path:
    """``$SNOWBENCH_CACHE/scans-v1`` (default base: ``$XDG_CACHE_HOME/snowbench`` or ``~/.cache/snowbench``)."""
    base = os.environ.get("SNOWBENCH_CACHE")
    if not base:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = str(Path(xdg) / "snowbench") if xdg else str(Path.home() / ".cache" / "snowbench")
    return Path(base).expanduser() / CACHE_FORMAT


_SWITCH: list[bool] = []  # the settings of the use_cache() blocks this process is inside


@contextlib.contextmanager
def use_cache(enabled: bool = True):
    """Inside this block, ``enabled=False`` turns the cache off for this process (the runner
    wraps a run with ``cache=False`` and each of its units in it); ``True`` leaves it as the
    environment says."""
    _SWITCH.append(bool(enabled))
    try:
        yield
    finally:
        _SWITCH.pop()


def cache_enabled() -> bool:
    """False inside :func:`use_cache` ``(False)``, or when ``SNOWBENCH_NO_CACHE`` is set to
    anything but ``""``/``0``."""
    if _SWITCH and not _SWITCH[-1]:
        return False
    return os.environ.get("SNOWBENCH_NO_CACHE", "").strip().lower() in ("", "0", "false", "no")


def cache_max_bytes() -> int:
    """The size bound from ``SNOWBENCH_CACHE_SIZE`` (``"500M"``, ``"4G"``, bytes); default 4 GiB."""
    return _size_from_env("SNOWBENCH_CACHE_SIZE", DEFAULT_MAX_BYTES, "4G")


def _size_from_env(var: str, default: int, example: str) -> int:
    text = os.environ.get(var, "").strip().upper()
    if not text:
        return default
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    try:
        value = int(float(text[:-1]) * mult[text[-1]]) if text[-1] in mult else int(float(text))
    except ValueError:
        raise ConfigError(f"{var}={text!r} is not a size; use bytes or a K/M/G suffix, e.g. {example}") from None
    if value < 0:
        raise ConfigError(f"{var}={text!r} is negative; use bytes or a K/M/G suffix, e.g. {example}")
    return value


DEFAULT_SCAN_MEMORY = 256 << 20
# The run's scans this process keeps (remember_scans): scope = the run id, scans = {key: Scan},
# budget = scan_memory_bytes() as the innermost block found it on entry.
_MEMORY: dict = {"scope": None, "scans": {}, "bytes": 0, "budget": 0}
_MEMORY_SCOPE: list[str] = []  # the scopes of the remember_scans() blocks this process is inside


def scan_memory_bytes() -> int:
    """The in-memory budget from ``SNOWBENCH_SCAN_MEMORY`` (bytes, or a K/M/G suffix): default
    256 MiB, but 0 (off) under an address-space limit (``ulimit -v``) when the variable is unset."""
    if not os.environ.get("SNOWBENCH_SCAN_MEMORY", "").strip():
        from snowbench.executors.local import address_space_limit

        if address_space_limit() is not None:
            return 0
    return _size_from_env("SNOWBENCH_SCAN_MEMORY", DEFAULT_SCAN_MEMORY, "256M")


@contextlib.contextmanager
def remember_scans(scope: str):
    """Inside this block, :func:`cached_scan` keeps the scans it returns in this process's memory
    (up to :func:`scan_memory_bytes`) and serves later loads of the same key from there, in this
    block and in later blocks of the same ``scope`` (the runner's: the run id). Entering with
    another scope forgets what an earlier scope kept; an empty scope keeps nothing."""
    if _MEMORY["scope"] != scope:
        forget_scans()
        _MEMORY["scope"] = scope
    _MEMORY["budget"] = scan_memory_bytes() if scope else 0
    _MEMORY_SCOPE.append(scope)
    try:
        yield
    finally:
        _MEMORY_SCOPE.pop()


def forget_scans() -> None:
    """Free the scans :func:`remember_scans` kept."""
    _MEMORY.update(scope=None, scans={}, bytes=0, budget=0)


def _remembering() -> bool:
    """True inside a :func:`remember_scans` block with a scope."""
    return bool(_MEMORY_SCOPE and _MEMORY_SCOPE[-1])


def _own_meta(scan):
    """A new Scan with the same fields (a Scan caches nothing) and a ``meta`` dict of its own."""
    out = copy.copy(scan)
    object.__setattr__(out, "meta", dict(scan.meta))
    return out


def _remembered(key: str):
    """A new Scan over the arrays kept for ``key``, or None."""
    kept = _MEMORY["scans"].get(key) if _remembering() else None
    return None if kept is None else _own_meta(kept)


def _scan_arrays(scan) -> list[np.ndarray]:
    arrays = [getattr(scan, f) for f in _SCAN_FIELDS] + list(scan.meta.values())
    return [a for a in arrays if isinstance(a, np.ndarray)]


def scan_nbytes(scan) -> int:
    """Bytes of ``scan``'s arrays, as :func:`remember_scans`' budget counts them."""
    return sum(a.nbytes for a in _scan_arrays(scan))


def remember_room() -> int:
    """Bytes left in this process's :func:`remember_scans` budget; 0 outside such a block (or
    with an empty scope)."""
    return max(0, _MEMORY["budget"] - _MEMORY["bytes"]) if _remembering() else 0


def _remember(key: str, scan) -> None:
    """Keep ``scan`` for ``key`` when a remember_scans() block is open and the budget has room."""
    if not _remembering() or key in _MEMORY["scans"]:
        return
    arrays = _scan_arrays(scan)
    size = sum(a.nbytes for a in arrays)
    if _MEMORY["bytes"] + size > _MEMORY["budget"]:
        return
    for a in arrays:
        _seal(a)
    _MEMORY["scans"][key] = _own_meta(scan)  # what the caller does to scan.meta stays out
    _MEMORY["bytes"] += size


def _seal(a: np.ndarray) -> None:
    """Make ``a`` and the arrays it views read-only, so that no view of them can be made
    writeable again (a view of a writeable array can be)."""
    while isinstance(a, np.ndarray):
        if a.flags.writeable:
            a.flags.writeable = False
        a = a.base


@functools.cache
def _code_hash(modules: tuple[str, ...]) -> str:
    import importlib

    h = hashlib.sha256()
    for name in modules:
        path = getattr(importlib.import_module(name), "__file__", None)
        h.update(name.encode() + b"\0")
        if path:
            h.update(Path(path).read_bytes())
    return h.hexdigest()[:16]


def source_fingerprint(paths: Iterable[os.PathLike]) -> list[list]:
    """``[[resolved path, size, mtime_ns], ...]`` of the source files (a stat each, no read)."""
    out = []
    for p in paths:
        p = Path(p).resolve()
        st = p.stat()
        out.append([str(p), int(st.st_size), int(st.st_mtime_ns)])
    return out


def _jsonable(obj, in_dataclass: bool = False):
    """``obj`` as JSON-able values for the cache key. A dataclass becomes a dict of its fields
    with a ``__class__`` entry; dataclasses inside its fields become plain dicts of their fields
    (what ``dataclasses.asdict`` makes of them). The fields are read, not deep-copied as by
    ``asdict``, and plain values return at once: 0.15 instead of 0.51 ms per scan load on the
    2-core AMD EPYC VM (wads-mini)."""
    if obj is None or type(obj) in (str, int, float, bool):  # most values: nothing to convert
        return obj
    if is_dataclass(obj) and not isinstance(obj, type):
        out = {f.name: _jsonable(getattr(obj, f.name), True) for f in fields(obj)}
        return out if in_dataclass else {"__class__": type(obj).__qualname__, **out}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v, in_dataclass) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, in_dataclass) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def scan_key(kind: str, sources: list[list], protocol: dict, code_modules: tuple[str, ...] = ()) -> str:
    blob = json.dumps({"format": CACHE_FORMAT, "entry": _ENTRY_VERSION, "kind": kind, "sources": sources, "protocol": _jsonable(protocol),
                       "code": _code_hash(tuple(_CODE_MODULES) + tuple(code_modules))},
                      sort_keys=True, default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()


# ---- Scan <-> files ------------------------------------------------------------------------
def _split_scan(scan) -> tuple[dict[str, np.ndarray], dict] | None:
    """Arrays and JSON-able scalars of a Scan, or None when its metadata cannot be stored."""
    arrays, meta_arrays, meta = {}, [], {}
    for name in _SCAN_FIELDS:
        a = getattr(scan, name)
        if a is not None:
            arrays[name] = np.ascontiguousarray(a)
    for k, v in scan.meta.items():
        if isinstance(v, np.ndarray):
            if v.dtype.hasobject:
                return None
            arrays[f"meta.{k}"] = np.ascontiguousarray(v)
            meta_arrays.append(k)
        else:
            try:
                if json.loads(json.dumps(v)) != v:
                    return None  # would not round-trip (tuples, NaN, numpy scalars): do not cache
            except (TypeError, ValueError):
                return None
            meta[k] = v
    info = {"intensity_scale": scan.intensity_scale, "source_id": scan.source_id, "meta": meta,
            "meta_arrays": meta_arrays}
    return arrays, info


def _narrowed(a: np.ndarray) -> np.ndarray | None:
    """``a`` in the smallest integer dtype that holds every value exactly (cast back, it equals
    ``a`` bit for bit), or None when no smaller one does. Integers: the narrowest type of their
    range. Floats: only whole, finite numbers without ``-0.0`` (which an integer cannot keep)."""
    if a.size == 0 or a.dtype.kind not in "iuf":
        return None
    if a.dtype.kind == "f":
        if not (np.isfinite(a).all() and (np.rint(a) == a).all()) or (np.signbit(a) & (a == 0)).any():
            return None
    lo, hi = a.min(), a.max()
    for t in _NARROW_INTS:
        if t.itemsize >= a.dtype.itemsize:
            return None
        info = np.iinfo(t)
        if info.min <= lo and hi <= info.max:
            return a.astype(t)
    return None


def _crc(a: np.ndarray) -> int:
    return zlib.crc32(memoryview(np.ascontiguousarray(a)).cast("B"))


def _write_entry(final: Path, key: str, sources: list[list], arrays: dict, info: dict) -> bool:
    """Write an entry atomically (temporary folder + rename); False if another writer won."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key[:16]}.", suffix=".tmp", dir=final.parent))
    try:
        listing = {}
        for i, (name, a) in enumerate(arrays.items()):
            fname = f"{i}.npy"
            small = None if name in _AS_IS else _narrowed(a)
            stored = a if small is None else small
            np.save(tmp / fname, stored, allow_pickle=False)
            listing[name] = {"file": fname, "dtype": stored.dtype.str, "shape": list(a.shape), "crc32": _crc(stored)}
            if small is not None:
                listing[name]["as"] = a.dtype.str
        entry = {"key": key, "sources": sources, "arrays": listing, **info}
        (tmp / "entry.json").write_text(json.dumps(entry, sort_keys=True))
        try:
            os.rename(tmp, final)  # atomic; fails when the folder exists (not empty)
        except OSError:
            return False
        return True
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _read_entry(final: Path, key: str, sources: list[list]) -> tuple[dict, dict] | None:
    """Verified, memory-mapped arrays and info of an entry; None when absent or not trustworthy."""
    if not final.exists():
        return None
    try:
        entry = json.loads((final / "entry.json").read_text())
    except (OSError, ValueError) as exc:
        raise _Corrupt(f"entry.json unreadable ({exc})") from None
    if entry.get("key") != key or entry.get("sources") != sources:
        raise _Corrupt("key or source fingerprint differs from the request")
    arrays = {}
    try:
        for name, spec in entry["arrays"].items():
            a = np.load(final / spec["file"], mmap_mode="r", allow_pickle=False)
            if a.dtype.str != spec["dtype"] or list(a.shape) != spec["shape"]:
                raise _Corrupt(f"array {name}: dtype/shape {a.dtype.str} {a.shape} != recorded {spec['dtype']} {spec['shape']}")
            if _crc(a) != spec["crc32"]:
                raise _Corrupt(f"array {name}: CRC-32 mismatch")
            if "as" in spec:  # stored narrowed: back to its own dtype, read-only like a mapped array
                a = a.astype(spec["as"])
                a.flags.writeable = False
            arrays[name] = a
    except _Corrupt:
        raise
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise _Corrupt(f"array files unreadable ({type(exc).__name__}: {exc})") from None
    return arrays, entry


class _Corrupt(Exception):
    pass


def _discard(final: Path) -> None:
    """Move an entry aside, then delete it (readers holding its memory maps keep their data)."""
    trash = final.with_name(f".{final.name}.{os.getpid()}.{os.urandom(4).hex()}.trash")
    try:
        os.rename(final, trash)
    except OSError:
        return  # already gone (another process discarded or replaced it)
    shutil.rmtree(trash, ignore_errors=True)


def _touch(final: Path) -> None:
    try:
        os.utime(final / "entry.json")  # last-use time for the LRU bound
    except OSError:
        pass


def _entry_size(d: Path) -> int:
    total = 0
    try:
        for f in os.scandir(d):
            try:
                total += f.stat().st_size
            except OSError:
                pass
    except OSError:
        pass
    return total


def evict(root: Path | None = None, max_bytes: int | None = None, keep: Path | None = None) -> int:
    """Remove least recently used entries until the cache holds at most ``max_bytes``; return bytes freed."""
    root = cache_root() if root is None else Path(root)
    max_bytes = cache_max_bytes() if max_bytes is None else int(max_bytes)
    entries = []
    now = time.time()
    for sub in root.glob("??"):
        for d in sub.iterdir():
            if d.name.startswith("."):
                # A temporary or discarded folder: left behind only by a killed writer once old.
                try:
                    if now - d.stat().st_mtime > STALE_TEMP_S:
                        shutil.rmtree(d, ignore_errors=True)
                except OSError:
                    pass
                continue
            try:
                used = (d / "entry.json").stat().st_mtime_ns
            except OSError:
                used = 0
            entries.append((used, d, _entry_size(d)))
    total = sum(s for _, _, s in entries)
    freed = 0
    for _, d, size in sorted(entries, key=lambda e: e[0]):
        if total <= max_bytes:
            break
        if keep is not None and d == keep:
            continue
        _discard(d)
        total -= size
        freed += size
    return freed


def clear_cache(root: Path | None = None) -> None:
    """Delete every cached scan (the folder ``cache_root()``)."""
    shutil.rmtree(cache_root() if root is None else Path(root), ignore_errors=True)


# ---- the load path -------------------------------------------------------------------------
def cached_scan(kind: str, sources: Iterable[os.PathLike], protocol: dict, build: Callable[[], object], *,
                profile=None, code_modules: tuple[str, ...] = ()):
    """The Scan ``build()`` returns, from the cache when an entry for this key exists.

    ``sources`` are the files ``build`` reads; ``protocol`` everything else that changes the
    arrays (de-dup, label map, sensor profile, ...); ``profile`` the SensorProfile the scan
    carries (put its identity in ``protocol``); ``code_modules`` the modules whose code builds
    the scan. Errors of ``build`` (bad files) propagate unchanged; a cache that cannot be
    written (read-only, full disk) only logs a warning.
    """
    if not cache_enabled():
        return build()
    from snowbench.scan import Scan

    try:
        srcs = source_fingerprint(sources)
    except OSError:
        return build()  # a missing source: the reader raises its own error naming the file
    key = scan_key(kind, srcs, protocol, tuple(code_modules))
    kept = _remembered(key)
    if kept is not None:
        return kept
    root = cache_root()
    final = root / key[:2] / key
    try:
        got = _read_entry(final, key, srcs)
    except _Corrupt as exc:
        log.warning("scan cache: entry %s is corrupt (%s); rebuilding it", final, exc)
        _discard(final)
        got = None
    if got is not None:
        arrays, entry = got
        _touch(final)
        meta = dict(entry["meta"])
        for k in entry["meta_arrays"]:
            meta[k] = arrays[f"meta.{k}"]
        scan = Scan(**{f: arrays.get(f) for f in _SCAN_FIELDS}, intensity_scale=entry["intensity_scale"],
                    profile=profile, source_id=entry["source_id"], meta=meta)
        _remember(key, scan)
        return scan
    scan = build()
    parts = _split_scan(scan)
    if parts is None:
        return scan
    _remember(key, scan)
    try:
        if _write_entry(final, key, srcs, *parts):
            evict(root, keep=final)
    except OSError as exc:
        log.warning("scan cache: cannot write %s (%s); continuing without it", final, exc)
    return scan
