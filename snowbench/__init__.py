"""snowbench: a benchmark harness for LiDAR snow-removal filters.

``import snowbench`` is light: it imports none of its modules (not even numpy) until a name is
used, and never torch or open3d. ``snowbench.X`` for a name of ``__all__`` imports the module
that defines it on first use (PEP 562), as does ``snowbench.<submodule>``; so the ``snowbench``
command can start its worker process before anything heavy is imported
(:mod:`snowbench._launch`). Filters and datasets are resolved lazily from the registries.
"""

from __future__ import annotations

import importlib as _importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from snowbench.base import SnowFilter
    from snowbench.dataset import Dataset

__version__ = "0.1.0"

# name -> (module, attribute): what `from snowbench import name` gives. The registries are
# exported under their own names: ``snowbench.filters`` and ``snowbench.datasets`` are the
# subpackages of built-in filters and datasets.
_EXPORTS = {
    "FilterCard": ("snowbench.base", "FilterCard"),
    "FilterParamError": ("snowbench.base", "FilterParamError"),
    "MissingInputError": ("snowbench.base", "MissingInputError"),
    "NotFittedError": ("snowbench.base", "NotFittedError"),
    "SnowFilter": ("snowbench.base", "SnowFilter"),
    "Dataset": ("snowbench.dataset", "Dataset"),
    "DatasetCard": ("snowbench.dataset", "DatasetCard"),
    "DatasetError": ("snowbench.dataset", "DatasetError"),
    "Counts": ("snowbench.metrics", "Counts"),
    "confusion_counts": ("snowbench.metrics", "confusion_counts"),
    "dataset_registry": ("snowbench.registry", "datasets"),
    "filter_registry": ("snowbench.registry", "filters"),
    "register_dataset": ("snowbench.registry", "register_dataset"),
    "register_filter": ("snowbench.registry", "register_filter"),
    "IGNORED": ("snowbench.scan", "IGNORED"),
    "NOT_SNOW": ("snowbench.scan", "NOT_SNOW"),
    "SNOW": ("snowbench.scan", "SNOW"),
    "Scan": ("snowbench.scan", "Scan"),
    "ScanError": ("snowbench.scan", "ScanError"),
    "SeenData": ("snowbench.seen", "SeenData"),
    "SensorProfile": ("snowbench.sensors", "SensorProfile"),
    "get_profile": ("snowbench.sensors", "get_profile"),
}

__all__ = [
    "Scan", "ScanError", "SNOW", "NOT_SNOW", "IGNORED", "SensorProfile", "get_profile",
    "SnowFilter", "FilterCard", "MissingInputError", "FilterParamError", "NotFittedError",
    "Dataset", "DatasetCard", "DatasetError", "Counts", "confusion_counts", "SeenData",
    "filter_registry", "dataset_registry", "register_filter", "register_dataset",
    "list_filters", "get_filter", "create_filter", "list_datasets", "create_dataset",
]


def __getattr__(name: str):
    """The exported name ``name`` (its module imported now), else the submodule ``snowbench.name``."""
    if name in _EXPORTS:
        module, attr = _EXPORTS[name]
        value = getattr(_importlib.import_module(module), attr)
        globals()[name] = value  # later lookups skip this function
        return value
    if not name.startswith("__"):
        try:
            return _importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise  # the submodule exists but needs something missing: say that
    raise AttributeError(f"module 'snowbench' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


def list_filters(pattern: str = "*"):
    """Registry entries of filters matching ``pattern`` (with availability)."""
    from snowbench.registry import filters

    return filters.list(pattern)


def get_filter(name: str):
    from snowbench.registry import filters

    return filters.get(name)


def create_filter(name: str, **params) -> SnowFilter:
    """A new filter ``name`` with ``params`` (a :class:`~snowbench.base.SnowFilter`)."""
    from snowbench.registry import filters

    return filters.create(name, **params)


def list_datasets(pattern: str = "*"):
    from snowbench.registry import datasets

    return datasets.list(pattern)


def create_dataset(name: str, **params) -> Dataset:
    """A new dataset ``name`` with ``params`` (a :class:`~snowbench.dataset.Dataset`)."""
    from snowbench.registry import datasets

    return datasets.create(name, **params)
