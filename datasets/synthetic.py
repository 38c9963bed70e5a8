"""The synthetic snowfall datasets: ``synthetic`` (generated per index) and
``synthetic-default`` (the fixed default set of ``snowbench run``, written once to a cache).

The code lives in modules by role; every name this module always offered is re-exported here:

- :mod:`snowbench.datasets.synth_generator`: the physics, its constants and their origin
  (:class:`SynthConfig`), :func:`generate_points`;
- :mod:`snowbench.datasets.synth_scene` / :mod:`snowbench.datasets.synth_snow`: the street and
  the falling snow;
- :mod:`snowbench.datasets.synth_scan`: :func:`generate_scan` and the SemanticKITTI files;
- :mod:`snowbench.datasets.synth_cli`: ``snowbench synth``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np

from snowbench.dataset import Dataset, DatasetCard, DatasetError
from snowbench.scan import Scan
from snowbench.seen import SeenData
from snowbench.sensors import PROFILES, WADS64

from .synth_cli import synth_main
from .synth_generator import (
    ACCUMULATED_SNOW_ID,
    CONFIGS,
    DEFAULT_SNOWFALL_MMH,
    GENERATOR_VERSION,
    MIN_SNOWFALL_MMH,
    SNOW_ID,
    SynthConfig,
    generate_points,
    scan_seed,
)
from .synth_scan import (
    _DEDUP_RULE,
    _make_scan,
    _rates,
    generate_scan,
    read_semantickitti,
    write_semantickitti,
)
from .wads import WADS_MINI_ALL, WADS_MINI_FINGERPRINT

__all__ = [
    "SynthConfig", "CONFIGS", "generate_scan", "generate_points", "write_semantickitti",
    "read_semantickitti", "SyntheticDataset", "DefaultSyntheticDataset", "synth_main",
    "DEFAULT_SNOWFALL_MMH", "SNOW_ID", "ACCUMULATED_SNOW_ID", "GENERATOR_VERSION", "MIN_SNOWFALL_MMH",
    "scan_seed",
]

# Modules whose code makes a generated scan (the scan cache is keyed by their source).
_GENERATOR_MODULES = (__name__, "snowbench.datasets.synth_generator", "snowbench.datasets.synth_scan",
                      "snowbench.datasets.synth_scene", "snowbench.datasets.synth_snow")


#: What the generator's TUNED constants were fitted to: aggregate label statistics (snow fraction,
#: snow range and height distribution, snow and non-snow intensity) of all 12 labelled wads-mini
#: frames, as ``benchmarks/synth_stats.py`` prints them beside the synthetic ones. No per-point
#: label is copied into a generated scan, but a model trained on generated scans learned from
#: those statistics, so it inherits this record (:func:`snowbench.seen.expand_transitive`).
# The text is recorded verbatim in the shipped checkpoints' provenance, so it keeps the file
# name of its time (the constants now live in datasets/synth_generator.py, re-exported here).
GENERATOR_CALIBRATION = (
    SeenData("wads", WADS_MINI_ALL, "label_statistics", "calibrated",
             "synthetic generator's TUNED constants (rho_particle, overlap_m/overlap_power, p_threshold, "
             "incidence_exponent, intensity_gain; datasets/synthetic.py) fitted to wads-mini label statistics "
             "(benchmarks/synth_stats.py)", WADS_MINI_FINGERPRINT),
)

class SyntheticDataset(Dataset):
    """Synthetic snowfall scans generated lazily per index (deterministic by ``seed``).

    Parameters
    ----------
    n_scans : int
        Scans per snowfall rate (default 10); scan i of every rate shows the same street.
    snowfall_mmh : float or list of float
        Snowfall rate(s), mm/h liquid-water equivalent (default 1.0, moderate snow). Each rate
        is one sequence (``"00"``, ``"01"``, ...).
    sensor : str
        ``"wads64"`` (default) or ``"vlp32c"``.
    seed : int
        Base seed (default 0).
    dual_returns : bool or None
        None = the sensor's own mode (WADS64 dual, VLP-32C single).
    dedup : bool
        Remove exact duplicates like the WADS protocol (default True).
    config : str
        Generator constants (``"wads-like"``).
    """

    card = DatasetCard(name="synthetic", title="Synthetic snowfall (physically based, seeded)",
                       citation="snowbench synthetic generator", has_labels=True, sensor="wads64",
                       license="MIT", notes="110 = falling snow; 111 = accumulated snow (not snow)",
                       seen_data=GENERATOR_CALIBRATION)

    def __init__(self, n_scans: int = 10, snowfall_mmh=DEFAULT_SNOWFALL_MMH, sensor: str = "wads64",
                 seed: int = 0, dual_returns: bool | None = None, dedup: bool = True,
                 config: str = "wads-like") -> None:
        self.n_scans = n_scans
        self.snowfall_mmh = snowfall_mmh
        self.sensor = sensor
        self.seed = seed
        self.dual_returns = dual_returns
        self.dedup = dedup
        self.config = config
        if not isinstance(n_scans, (int, np.integer)) or isinstance(n_scans, bool) or n_scans < 1:
            raise DatasetError(f"synthetic: n_scans must be a positive integer, got {n_scans!r}")
        self._rates = _rates(snowfall_mmh)
        if sensor not in PROFILES:
            raise DatasetError(f"synthetic: unknown sensor {sensor!r}; use one of {', '.join(sorted(PROFILES))}")
        if config not in CONFIGS:
            raise DatasetError(f"synthetic: unknown config {config!r}; known: {', '.join(sorted(CONFIGS))}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise DatasetError(f"synthetic: seed must be a non-negative integer, got {seed!r}")

    def scan_ids(self):
        return [f"synthetic/{k:02d}/{i:06d}" for k in range(len(self._rates)) for i in range(int(self.n_scans))]

    def __len__(self) -> int:
        return len(self._rates) * int(self.n_scans)

    def sequence_of(self, index: int) -> str:
        return f"{index // int(self.n_scans):02d}"

    cache_code_modules = _GENERATOR_MODULES

    def cache_protocol(self, index: int) -> dict:
        """The scan cache's key: the parameters, the index, numpy's version and the generator's
        version (its code is in the key through ``cache_code_modules``)."""
        return {"params": self.get_params(), "index": int(index), "numpy": np.__version__,
                "generator_version": GENERATOR_VERSION}

    def cache_profile(self):
        return PROFILES[self.sensor]

    def read(self, index: int) -> Scan:
        k, i = divmod(int(index), int(self.n_scans))
        return generate_scan(scan_seed(self.seed, i), self._rates[k], PROFILES[self.sensor], self.dual_returns,
                             dedup=self.dedup, config=self.config, source_id=self.scan_ids()[index])

    def protocol(self) -> dict:
        return {"dataset": "synthetic", "positive_class": "semantic id 110; 111 and all others are not snow",
                "dedup": bool(self.dedup), "dedup_rule": _DEDUP_RULE if self.dedup else "none (raw, duplicates kept)",
                "snowfall_mmh": self._rates, "sensor": self.sensor,
                "config": self.config, "seed": int(self.seed), "n_scans": len(self)}

    def fingerprint(self) -> str:
        return json.dumps(self.get_params(), sort_keys=True)




# The fixed default set: 8 scenes x 3 snowfall rates (light, moderate, heavy), WADS-64.
DEFAULT_SET = {"n_scans": 8, "snowfall_mmh": [0.5, 1.0, 2.0], "sensor": "wads64", "seed": 2024}
DEFAULT_VERSION = "synthetic-default-v1"
# SHA-256 over the reference files of DEFAULT_SET (GENERATOR_VERSION 3; generated with numpy
# 2.4 on x86-64). The bytes survive rounding changes of numpy's kernels as far as measured
# (benchmarks/synth_rounding.py): every result of np.sin/cos/exp/expm1 moved one ulp up, or
# down, and numpy's baseline kernels instead of its AVX2 ones, all give this digest on an AVX2
# AMD EPYC. A machine that still produces other bytes makes ensure() warn, so results are known
# to be comparable only within that machine.
DEFAULT_SET_SHA256 = "824c0e808ab10ce08c6afeef981a08b6b24035ee1d9de325a2ba0a058999ddde"
# fingerprint() of the reference set, as recorded by checkpoints trained on it (the shipped
# LiSnowNet / LIORNet weights): SHA-256 over the .bin files' names and bytes, first 16 digits.
DEFAULT_SET_FINGERPRINT = "4340a786e4945cba"
_REFERENCE_SET = dict(DEFAULT_SET)


def _bin_fingerprint(root: Path, n_rates: int, n_scans: int) -> str:
    h = hashlib.sha256()
    for k in range(n_rates):
        for i in range(n_scans):
            p = root / "sequences" / f"{k:02d}" / "velodyne" / f"{i:06d}.bin"
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _set_digest(root: Path, n_rates: int, n_scans: int) -> str:
    """SHA-256 over (relative name, SHA-256 of bytes) of every .bin and .label of a set."""
    h = hashlib.sha256()
    for k in range(n_rates):
        for i in range(n_scans):
            for sub, ext in (("velodyne", ".bin"), ("labels", ".label")):
                q = root / "sequences" / f"{k:02d}" / sub / f"{i:06d}{ext}"
                h.update(q.relative_to(root).as_posix().encode())
                h.update(hashlib.sha256(q.read_bytes()).hexdigest().encode())
    return h.hexdigest()


def default_cache_dir() -> Path:
    base = os.environ.get("SNOWBENCH_CACHE")
    root = Path(base) if base else Path.home() / ".cache" / "snowbench"
    return root / DEFAULT_VERSION


class DefaultSyntheticDataset(Dataset):
    """The built-in default: a fixed seeded set written once to a cache and read from files.

    24 scans (8 streets x snowfall 0.5 / 1.0 / 2.0 mm/h, WADS-64, dual returns). Generated
    on first use into ``cache_dir`` (default ``$SNOWBENCH_CACHE/synthetic-default-v1`` or
    ``~/.cache/snowbench/synthetic-default-v1``), atomically (temporary folder, then rename),
    and always read back from the files, so every run sees byte-identical scans.

    Parameters
    ----------
    cache_dir : str or None
        Where the files live (None = the default above).
    dedup : bool
        Remove exact duplicates (default True, the WADS protocol).
    """

    card = DatasetCard(name="synthetic-default", title="Synthetic snowfall, fixed default set (24 scans)",
                       citation="snowbench synthetic generator", has_labels=True, sensor="wads64",
                       license="MIT", notes="8 streets x snowfall 0.5 / 1.0 / 2.0 mm/h",
                       seen_data=GENERATOR_CALIBRATION)

    def __init__(self, cache_dir: str | None = None, dedup: bool = True) -> None:
        self.cache_dir = cache_dir
        self.dedup = dedup
        self._ready: Path | None = None

    @property
    def root(self) -> Path:
        return Path(self.cache_dir) if self.cache_dir is not None else default_cache_dir()

    def scan_ids(self):
        n = DEFAULT_SET["n_scans"]
        return [f"synthetic-default/{k:02d}/{i:06d}" for k in range(len(DEFAULT_SET["snowfall_mmh"])) for i in range(n)]

    def sequence_of(self, index: int) -> str:
        return f"{index // DEFAULT_SET['n_scans']:02d}"

    def _path(self, index: int) -> Path:
        k, i = divmod(int(index), DEFAULT_SET["n_scans"])
        return self.root / "sequences" / f"{k:02d}" / "velodyne" / f"{i:06d}.bin"

    @staticmethod
    def _manifest_ok(root: Path) -> bool:
        """True when ``root`` holds a complete set written by this generator version."""
        try:
            m = json.loads((root / "synthetic.json").read_text())
        except (OSError, ValueError):
            return False
        want = {"generator_version": GENERATOR_VERSION, "n_scans": DEFAULT_SET["n_scans"],
                "snowfall_mmh": [float(r) for r in DEFAULT_SET["snowfall_mmh"]], "sensor": DEFAULT_SET["sensor"],
                "seed": DEFAULT_SET["seed"], "config": asdict(CONFIGS["wads-like"])}
        return all(m.get(k) == v for k, v in want.items())

    def ensure(self) -> Path:
        """Generate the files if the cache lacks them (or holds another version); return the folder.

        Written into a temporary sibling folder and renamed into place, so a reader never sees
        a half-written set and two processes racing both end with the same complete one.
        """
        if self._ready is not None:
            return self._ready
        root = self.root
        if not self._manifest_ok(root):
            root.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.tmp-", dir=root.parent))
            old = None
            t0 = time.monotonic()
            n_set = len(DEFAULT_SET["snowfall_mmh"]) * DEFAULT_SET["n_scans"]
            # Said once per machine: the first run otherwise sits silent while the set is written.
            print(f"synthetic-default: generating {n_set} scans into {root} (first use only; later runs "
                  "read these files)...", file=sys.stderr, flush=True)
            try:
                write_semantickitti(tmp, **DEFAULT_SET)
                digest = _set_digest(tmp, len(DEFAULT_SET["snowfall_mmh"]), DEFAULT_SET["n_scans"])
                (tmp / "sha256.txt").write_text(digest + "\n")
                shape = (len(DEFAULT_SET["snowfall_mmh"]), DEFAULT_SET["n_scans"])
                (tmp / "fingerprint.txt").write_text(_bin_fingerprint(tmp, *shape) + "\n")
                if DEFAULT_SET == _REFERENCE_SET and digest != DEFAULT_SET_SHA256:
                    warnings.warn(f"synthetic-default: the generated files differ from the reference set "
                                  f"(sha256 {digest[:12]} != {DEFAULT_SET_SHA256[:12]}), probably numpy "
                                  f"rounding on this platform; scores are comparable within this machine only",
                                  RuntimeWarning, stacklevel=2)
                if root.exists() and not self._manifest_ok(root):  # stale or partial: move aside
                    old = Path(tempfile.mkdtemp(prefix=f".{root.name}.old-", dir=root.parent))
                    os.rename(root, old / "set")
                try:
                    os.rename(tmp, root)
                except OSError:
                    if not self._manifest_ok(root):  # not a lost race with an equal set: a real failure
                        raise
                print(f"synthetic-default: {n_set} scans written in {time.monotonic() - t0:.0f} s",
                      file=sys.stderr, flush=True)
            finally:
                for p in (tmp, old):
                    if p is not None and p.exists():
                        shutil.rmtree(p, ignore_errors=True)
        self._ready = root
        return root

    cache_code_modules = ("snowbench.datasets.synth_scan",)

    def paths(self, index: int) -> tuple[Path, Path]:
        """(point file, label file) of scan ``index`` (the set is generated first if needed)."""
        self.ensure()
        bin_path = self._path(index)
        return bin_path, bin_path.parent.parent / "labels" / (bin_path.stem + ".label")

    def cache_protocol(self, index: int) -> dict:
        return {"dedup": bool(self.dedup), "index": int(index), "paths": [str(p) for p in self.paths(index)]}

    def cache_profile(self):
        return WADS64

    def read(self, index: int) -> Scan:
        pts, sem = read_semantickitti(self._path(index))
        from snowbench.sensors import ring_from_elevation
        ring, _ = ring_from_elevation(pts[:, :3], WADS64.elevation_table())
        k, i = divmod(int(index), DEFAULT_SET["n_scans"])
        meta = {"dataset": "synthetic-default", "path": str(self._path(index)),
                "snowfall_mmh": DEFAULT_SET["snowfall_mmh"][k], "scene": i}
        return _make_scan(pts, sem, ring, WADS64, self.scan_ids()[index], self.dedup, meta)

    def protocol(self) -> dict:
        return {"dataset": "synthetic-default", "version": DEFAULT_VERSION,
                "positive_class": "semantic id 110; 111 and all others are not snow",
                "dedup": bool(self.dedup), "dedup_rule": _DEDUP_RULE if self.dedup else "none (raw, duplicates kept)",
                "generator_version": GENERATOR_VERSION, **{k: v for k, v in DEFAULT_SET.items()}}

    def fingerprint(self) -> str:
        """SHA-256 over the point files' names and bytes (first 16 hex digits), recorded when
        the set was written (computed and stored on first call for older caches)."""
        root = self.ensure()
        try:
            return (root / "fingerprint.txt").read_text().strip()
        except OSError:
            fp = _bin_fingerprint(root, len(DEFAULT_SET["snowfall_mmh"]), DEFAULT_SET["n_scans"])
            try:
                tmp = root / f".fingerprint.{os.getpid()}.tmp"
                tmp.write_text(fp + "\n")
                os.replace(tmp, root / "fingerprint.txt")
            except OSError:  # a read-only cache still answers
                pass
            return fp


