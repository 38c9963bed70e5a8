"""The dataset interface: a lazy, indexable collection of Scans.

A dataset knows its length and scan ids without loading points, yields :class:`Scan` objects
lazily, takes its configuration as explicit keyword arguments (``get_params`` round-trips, so
a worker process can rebuild it from its spec), and reports the protocol flags that change
scores (de-duplication, relabelling) so that results record them.

A reader implements ``scan_ids()``, ``paths(i)`` (the files behind scan ``i``) and ``read(i)``
(build scan ``i`` from them); the base class's ``load(i)`` puts ``read`` behind the on-disk
scan cache (:mod:`snowbench.cache`), keyed by the files of ``paths(i)`` and
``cache_protocol(i)``. A reader that overrides ``load`` itself (an in-code scene) skips the
cache.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar

from snowbench.errors import SnowbenchError
from snowbench.scan import Scan
from snowbench.sensors import PROFILES, SensorProfile

__all__ = ["DatasetCard", "Dataset", "DatasetError", "ScanIndexError"]


class DatasetError(SnowbenchError, ValueError):
    """A dataset's files are missing, truncated or inconsistent; the message names the file."""


class ScanIndexError(SnowbenchError, IndexError):
    """A scan index outside the dataset."""


@dataclass(frozen=True)
class DatasetCard:
    name: str
    title: str
    citation: str = ""
    has_labels: bool = True
    sensor: str = ""
    license: str = ""
    notes: str = ""
    #: What a generator's constants were calibrated from (:class:`snowbench.seen.SeenData`);
    #: models trained on this dataset inherit it (:func:`snowbench.seen.expand_transitive`).
    seen_data: tuple = ()

    def to_dict(self) -> dict:
        d = asdict(self)
        d["seen_data"] = [r.to_dict() for r in self.seen_data]
        return d


class Dataset:
    """Base class of datasets. Subclasses implement ``scan_ids``, ``paths(i)`` and ``read(i)``
    (or ``load(i)`` directly, which bypasses the scan cache)."""

    card: ClassVar[DatasetCard] = DatasetCard(name="base", title="base")
    #: Modules, besides the reader's own, whose code shapes a scan (their bytes are part of every
    #: cache key, so editing them invalidates the cached scans).
    cache_code_modules: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return sorted(p for p in sig.parameters if p != "self")

    def get_params(self) -> dict:
        return {n: getattr(self, n) for n in self._param_names()}

    def scan_ids(self) -> list[str]:
        raise NotImplementedError

    def paths(self, index: int) -> tuple[Path | None, ...]:
        """The source files behind scan ``index``, as ``Path`` objects (``None`` for an optional
        file that this dataset does not read, e.g. a label file without a label map). They key
        the scan cache; ``()`` (the default) = a scan read from no file (generated in code)."""
        return ()

    def read(self, index: int) -> Scan:
        """Build scan ``index`` from its sources, without the cache (what a reader implements)."""
        raise NotImplementedError(f"{type(self).__name__} implements neither read(index) nor load(index)")

    def cache_protocol(self, index: int) -> dict | None:
        """Everything besides the bytes of ``paths(index)`` that shapes scan ``index``'s arrays,
        for the cache key; ``None`` = do not cache. Default: the dataset's parameters, the scan
        id and the source paths."""
        return {"params": self.get_params(), "scan_id": self.scan_ids()[index],
                "paths": [str(p) for p in self.paths(index) if p is not None]}

    def cache_profile(self) -> SensorProfile | None:
        """The sensor profile a cached scan is given back with (profiles are not stored in the
        cache); :meth:`load` refuses a ``read`` whose scan carries another one. Default: the
        ``_profile`` attribute the built-in readers set, else the registered profile named by
        ``card.sensor``, else ``None``."""
        prof = getattr(self, "_profile", None)
        if prof is None and self.card.sensor in PROFILES:
            prof = PROFILES[self.card.sensor]
        return prof

    def load(self, index: int) -> Scan:
        """Scan ``index``: :meth:`read` through the on-disk scan cache (:mod:`snowbench.cache`)
        when it is enabled and :meth:`cache_protocol` is not ``None``."""
        protocol = self.cache_protocol(index)
        if protocol is None:
            return self._load_uncached(index)
        from snowbench.cache import cached_scan

        sources = [p for p in self.paths(index) if p is not None]
        profile = self.cache_profile()

        def build() -> Scan:
            scan = self._load_uncached(index)
            if scan.profile != profile:
                raise DatasetError(f"{self.card.name}: read({index}) gave a scan with sensor profile "
                                   f"{getattr(scan.profile, 'name', None)!r} but cache_profile() is "
                                   f"{getattr(profile, 'name', None)!r}: a cached copy would come back with the "
                                   f"wrong one; override cache_profile()")
            return scan

        return cached_scan(self.card.name, sources, protocol, build, profile=profile, code_modules=self._code_modules())

    def _code_modules(self) -> tuple[str, ...]:
        """This module, the modules of the reader's classes (its MRO) and ``cache_code_modules``."""
        mro = [c.__module__ for c in type(self).__mro__ if c.__module__ not in ("builtins", __name__)]
        return tuple(dict.fromkeys((__name__, *mro, *self.cache_code_modules)))

    def _load_uncached(self, index: int) -> Scan:
        # The name the cache tests and older callers use for the uncached build.
        return self.read(index)

    def preflight(self, indices) -> None:
        """Cheap checks of the files behind scans ``indices`` before a run starts (sizes, label
        counts, headers: no full read). Raise :class:`DatasetError` naming the file. Content
        errors found only by reading (NaN) stay per-scan errors. Default: nothing to check."""

    def protocol(self) -> dict:
        """Protocol flags that change scores (recorded in every run manifest)."""
        return {}

    def scored_view(self, scan: Scan, mask, score=None):
        """The elements this dataset's evaluation protocol scores (:func:`snowbench.protocols.scored_view`).

        Datasets with an ``eval_protocol`` parameter use it; all others score every point.
        """
        from snowbench.protocols import scored_view

        return scored_view(getattr(self, "eval_protocol", "points"), scan, mask, score)

    def sequence_of(self, index: int) -> str:
        """Sequence a scan belongs to (stateful filters reset at each new sequence)."""
        return ""

    @property
    def has_labels(self) -> bool:
        return self.card.has_labels

    def fingerprint(self) -> str:
        """Identifies the data actually read (override with file sizes/checksums)."""
        return ""

    def __len__(self) -> int:
        return len(self.scan_ids())

    def __getitem__(self, index: int) -> Scan:
        n = len(self)
        if not -n <= index < n:
            raise ScanIndexError(f"{self.card.name}: scan index {index} out of range (0..{n - 1})")
        return self.load(index % n)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self.load(i)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    def __reduce__(self):
        # Pickle by parameters: a worker process (or a remote one) rebuilds the dataset and
        # re-discovers its files exactly as the parent did, instead of receiving file lists.
        return (_rebuild_dataset, (type(self), self.get_params()))


def _rebuild_dataset(cls, params: dict) -> Dataset:
    return cls(**params)
