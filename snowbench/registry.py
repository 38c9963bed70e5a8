"""A small lazy registry for filters, datasets, CLI subcommands, trainers and studies.

One registration path: the project's own entries are the tables at the end of this module
(``"module:attr"`` placeholders resolved on first use, so ``import snowbench`` never imports
torch or open3d); third parties add entries through entry-point groups, resolved the same
lazy way::

    [project.entry-points."snowbench.filters"]      # a SnowFilter subclass
    my_filter = "my_pkg.filters:MyFilter"
    [project.entry-points."snowbench.datasets"]     # a Dataset subclass
    my_data = "my_pkg.data:MyDataset"
    [project.entry-points."snowbench.commands"]     # main(argv) -> int: `snowbench NAME ...`
    my_tool = "my_pkg.cli:main"
    [project.entry-points."snowbench.trainers"]     # main(argv) -> int: `snowbench train NAME ...`
    my_filter = "my_pkg.train:main"
    [project.entry-points."snowbench.studies"]      # main(argv) -> int: `snowbench study NAME ...`
    my_filter = "my_pkg.studies:main"

The learned methods shipped with snowbench (LiSnowNet, LIORNet) declare their trainers,
studies and subcommands in the project's own pyproject.toml through these same groups, so the
core CLI names none of them. An entry (built-in or plugin) that fails to import is listed as
unavailable with its error; it never breaks the listing. Registering one name twice from two
origins is an error naming both.
"""

from __future__ import annotations

import difflib
import fnmatch
import importlib
import inspect
import threading
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from snowbench.errors import SnowbenchError

__all__ = [
    "Registry",
    "RegistryEntry",
    "DuplicateNameError",
    "UnknownNameError",
    "UnknownParameterError",
    "UnavailableError",
    "ParameterValueError",
    "filters",
    "datasets",
    "commands",
    "trainers",
    "studies",
    "register_filter",
    "register_dataset",
]


class DuplicateNameError(SnowbenchError, ValueError):
    """Two origins registered the same name."""


class UnknownNameError(SnowbenchError, KeyError):
    """No entry of that name; the message suggests close matches."""

    def __str__(self) -> str:  # KeyError quotes its message otherwise
        return str(self.args[0])


class UnknownParameterError(SnowbenchError, TypeError):
    """A parameter the filter or dataset does not take."""


class UnavailableError(SnowbenchError, ImportError):
    """A registered entry that cannot be loaded (a missing library, a broken plugin)."""


class ParameterValueError(SnowbenchError, ValueError):
    """A constructor rejected a parameter value with a plain ``ValueError`` (a plugin that does
    not use the harness's error types); the message names the entry and keeps the plugin's."""


@dataclass
class RegistryEntry:
    name: str
    origin: str                # "module:attr", "entry point dist==ver: module:attr", or "file.py:line"
    target: Any                # the object once loaded, else the placeholder string / EntryPoint
    loaded: bool = False
    error: str | None = None   # import error of a broken plugin
    distribution: str | None = None  # providing distribution and version (entry points)
    conflict: str | None = None  # another origin claimed the same name (the name is unusable)

    @property
    def available(self) -> bool:
        return self.error is None and self.conflict is None


def _named(prefix: str, name: str, exc: BaseException) -> str:
    """``exc``'s message, after ``prefix`` unless the message already starts with ``name``."""
    msg = str(exc) or type(exc).__name__
    return msg if msg.startswith(name) else f"{prefix}: {msg}"


def _origin_of(obj: Any) -> str:
    try:
        return f"{inspect.getsourcefile(obj)}:{inspect.getsourcelines(obj)[1]}"
    except (TypeError, OSError):
        return f"{getattr(obj, '__module__', '?')}:{getattr(obj, '__qualname__', repr(obj))}"


def _same_target(a: str, obj: Any) -> bool:
    """True when placeholder ``a`` ("module:attr") names ``obj``."""
    mod, _, attr = a.partition(":")
    return getattr(obj, "__module__", None) == mod and getattr(obj, "__qualname__", None) == attr


class Registry:
    """Name → object registry with lazy placeholders and entry-point discovery."""

    def __init__(self, kind: str, group: str) -> None:
        self.kind = kind
        self.group = group
        self._entries: dict[str, RegistryEntry] = {}
        self._lock = threading.RLock()
        self._eps_loaded = False

    # ---- registration ---------------------------------------------------------------------
    def register(self, name: str, target: Any = None, *, origin: str | None = None, distribution: str | None = None):
        """Register ``target`` under ``name``; without a target, return a class decorator."""
        if target is None:
            def deco(obj):
                self._add(name, obj, origin or _origin_of(obj), loaded=True)
                return obj
            return deco
        loaded = not isinstance(target, (str, metadata.EntryPoint))
        self._add(name, target, origin or (target if isinstance(target, str) else _origin_of(target)),
                  loaded=loaded, distribution=distribution)
        return target

    def _add(self, name: str, target: Any, origin: str, *, loaded: bool, distribution: str | None = None) -> None:
        with self._lock:
            cur = self._entries.get(name)
            if cur is not None:
                # Upgrading a placeholder to the object it names is not a clash.
                if isinstance(cur.target, str) and loaded and _same_target(cur.target, target):
                    cur.target, cur.loaded, cur.error = target, True, None
                    return
                if cur.loaded and loaded and cur.target is target:
                    return
                raise DuplicateNameError(
                    f"{self.kind} name {name!r} is registered twice: by {cur.origin} and by {origin}; "
                    f"rename one of them"
                )
            self._entries[name] = RegistryEntry(name, origin, target, loaded, None, distribution)

    def unregister(self, name: str) -> None:
        with self._lock:
            self._entries.pop(name, None)

    # ---- entry points ---------------------------------------------------------------------
    def load_entry_points(self, force: bool = False) -> None:
        with self._lock:
            if self._eps_loaded and not force:
                return
            self._eps_loaded = True
            for ep in metadata.entry_points(group=self.group):
                dist = f"{ep.dist.name}=={ep.dist.version}" if getattr(ep, "dist", None) else None
                origin = f"entry point {self.group}:{ep.name} = {ep.value}" + (f" ({dist})" if dist else "")
                if ep.name in self._entries:
                    cur = self._entries[ep.name]
                    if cur.origin == origin:
                        continue  # this very entry point, seen by an earlier (forced) scan
                    if isinstance(cur.target, str) and cur.target == ep.value:
                        continue  # the same object declared twice (e.g. editable install)
                    if cur.loaded and _same_target(ep.value, cur.target):
                        continue
                try:
                    self._add(ep.name, ep, origin, loaded=False, distribution=dist)
                except DuplicateNameError as exc:
                    # Listing must survive a clash; the name itself becomes unusable until
                    # one side renames, and every use reports both origins.
                    self._entries[ep.name].conflict = str(exc)

    # ---- lookup -----------------------------------------------------------------------------
    def _resolve(self, entry: RegistryEntry) -> Any:
        if entry.loaded:
            return entry.target
        try:
            # Duck-typed: where the importlib_metadata backport is loaded (Dask workers), its
            # distribution finder hands out EntryPoint objects of its own class.
            if not isinstance(entry.target, str) and callable(getattr(entry.target, "load", None)):
                obj = entry.target.load()
            else:
                mod, _, attr = str(entry.target).partition(":")
                obj = importlib.import_module(mod)
                for part in attr.split("."):
                    obj = getattr(obj, part)
        except Exception as exc:  # a broken plugin must not break the listing
            entry.error = f"{type(exc).__name__}: {exc}"
            raise
        entry.target, entry.loaded, entry.error = obj, True, None
        return obj

    def names(self) -> list[str]:
        self.load_entry_points()
        return sorted(self._entries)

    def entry(self, name: str) -> RegistryEntry:
        self.load_entry_points()
        try:
            return self._entries[name]
        except KeyError:
            close = difflib.get_close_matches(name, self._entries, n=3, cutoff=0.5)
            hint = f" Did you mean: {', '.join(close)}?" if close else ""
            raise UnknownNameError(
                f"unknown {self.kind} {name!r}.{hint} Available: {', '.join(sorted(self._entries))}"
            ) from None

    def get(self, name: str) -> Any:
        """The registered object (class or factory), importing it on first use."""
        entry = self.entry(name)
        if entry.conflict is not None:
            raise DuplicateNameError(entry.conflict)
        if entry.error is not None and not entry.loaded:
            raise UnavailableError(f"{self.kind} {name!r} is unavailable: {entry.error} (from {entry.origin})")
        try:
            return self._resolve(entry)
        except Exception as exc:
            raise UnavailableError(f"{self.kind} {name!r} is unavailable: {entry.error} (from {entry.origin})") from exc

    def create(self, name: str, **params: Any) -> Any:
        """Instantiate ``name`` with ``params``; ``None`` values are dropped (default kept)."""
        cls = self.get(name)
        params = {k: v for k, v in params.items() if v is not None}
        try:
            sig = inspect.signature(cls)
            unknown = [k for k in params if k not in sig.parameters]
        except (TypeError, ValueError):
            unknown = []
        if unknown:
            valid = [p for p in sig.parameters if p != "self"]
            raise UnknownParameterError(
                f"{self.kind} {name!r} has no parameter(s) {', '.join(map(repr, unknown))}; valid: {', '.join(valid) or '(none)'}"
            )
        try:
            return cls(**params)
        except SnowbenchError:
            raise
        except ValueError as exc:  # a plugin's own validation: bad input, said as such (not a bug)
            raise ParameterValueError(_named(f"{self.kind} {name!r}", name, exc)) from exc

    def list(self, pattern: str = "*", *, load: bool = True) -> list[RegistryEntry]:
        """Entries whose names match ``pattern`` (fnmatch); with ``load``, try importing each
        so that availability is known (errors are recorded, never raised)."""
        out = []
        for name in self.names():
            if not fnmatch.fnmatch(name, pattern):
                continue
            entry = self._entries[name]
            if load and not entry.loaded and entry.error is None:
                try:
                    self._resolve(entry)
                except Exception:  # noqa: BLE001 - recorded in entry.error
                    pass
            out.append(entry)
        return out

    def is_builtin(self, name: str) -> bool:
        """True for the project's own entries: the built-in tables, and entry points of the
        snowbench distribution itself. Third-party plugins are not built-in: a plain
        ``snowbench run`` leaves them out."""
        entry = self.entry(name)
        if entry.distribution is None:
            return not entry.origin.startswith("entry point")
        return entry.distribution.split("==")[0].lower().replace("_", "-") == "snowbench"

    def __contains__(self, name: str) -> bool:
        self.load_entry_points()
        return name in self._entries


filters = Registry("filter", "snowbench.filters")
datasets = Registry("dataset", "snowbench.datasets")


commands = Registry("command", "snowbench.commands")
trainers = Registry("trainer", "snowbench.trainers")
studies = Registry("study", "snowbench.studies")


def register_filter(name: str):
    """Class decorator registering a filter at run time (a notebook, a test, a script).

    Packages should declare an entry point instead (it is found without importing them); the
    project's own filters are in the built-in table below."""
    return filters.register(name)


def register_dataset(name: str):
    """Class decorator registering a dataset at run time (see :func:`register_filter`)."""
    return datasets.register(name)


# Built-ins, as lazy placeholders (nothing heavy is imported until used).
_BUILTIN_FILTERS = {
    "none": "snowbench.filters.baselines:NoneFilter",
    "all": "snowbench.filters.baselines:AllFilter",
    "random": "snowbench.filters.baselines:RandomFilter",
    "zero_intensity": "snowbench.filters.baselines:ZeroIntensityFilter",
    "dror": "snowbench.filters.dror:DROR",
    "dsor": "snowbench.filters.dsor:DSOR",
    "lior": "snowbench.filters.lior:LIOR",
    "dlior": "snowbench.filters.dlior:DLIOR",
    "ddior": "snowbench.filters.ddior:DDIOR",
    "ror": "snowbench.filters.open3d_ref:ROR",
    "sor": "snowbench.filters.open3d_ref:SOR",
    "lisnownet": "snowbench.filters.lisnownet:LiSnowNet",
    "liornet": "liornet.filter:LIORNetFilter",
}
_BUILTIN_DATASETS = {
    "toy": "snowbench.datasets.toy:ToyDataset",
    "synthetic": "snowbench.datasets.synthetic:SyntheticDataset",
    "synthetic-default": "snowbench.datasets.synthetic:DefaultSyntheticDataset",
    "wads": "snowbench.datasets.wads:WADSDataset",
    "cadc": "snowbench.datasets.cadc:CADCDataset",
    "kitti": "snowbench.datasets.kitti:KittiStyleDataset",
    "pointfiles": "snowbench.datasets.pointfiles:PointFileDataset",
}
# Core subcommands implemented next to their feature (they parse their own arguments); the
# learned methods' subcommands, trainers and studies come through entry points (pyproject.toml).
_BUILTIN_COMMANDS = {
    "synth": "snowbench.datasets.synth_cli:synth_main",
    "report": "snowbench.report.build:report_main",
    "compare": "snowbench.report.compare:compare_main",
}


# Every built-in is registered; one whose module is missing or fails to import is listed as
# unavailable with its error (never silently dropped).
for _n, _t in _BUILTIN_FILTERS.items():
    filters.register(_n, _t)
for _n, _t in _BUILTIN_DATASETS.items():
    datasets.register(_n, _t)
for _n, _t in _BUILTIN_COMMANDS.items():
    commands.register(_n, _t)
