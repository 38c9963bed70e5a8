"""snowbench: a benchmark harness for LiDAR snow-removal filters.

``import snowbench`` is light: it never imports torch or open3d. Filters and datasets are
resolved lazily from the registries.
"""

from snowbench.base import (
    FilterCard,
    FilterParamError,
    MissingInputError,
    NotFittedError,
    SnowFilter,
)
from snowbench.dataset import Dataset, DatasetCard, DatasetError
from snowbench.metrics import Counts, confusion_counts

# The registries are exported under their own names: ``snowbench.filters`` and
# ``snowbench.datasets`` are the subpackages of built-in filters and datasets.
from snowbench.registry import datasets as dataset_registry
from snowbench.registry import filters as filter_registry
from snowbench.registry import register_dataset, register_filter
from snowbench.scan import IGNORED, NOT_SNOW, SNOW, Scan, ScanError
from snowbench.seen import SeenData
from snowbench.sensors import SensorProfile, get_profile

__version__ = "0.1.0"

__all__ = [
    "Scan", "ScanError", "SNOW", "NOT_SNOW", "IGNORED", "SensorProfile", "get_profile",
    "SnowFilter", "FilterCard", "MissingInputError", "FilterParamError", "NotFittedError",
    "Dataset", "DatasetCard", "DatasetError", "Counts", "confusion_counts", "SeenData",
    "filter_registry", "dataset_registry", "register_filter", "register_dataset",
    "list_filters", "get_filter", "create_filter", "list_datasets", "create_dataset",
]


def list_filters(pattern: str = "*"):
    """Registry entries of filters matching ``pattern`` (with availability)."""
    return filter_registry.list(pattern)


def get_filter(name: str):
    return filter_registry.get(name)


def create_filter(name: str, **params) -> SnowFilter:
    return filter_registry.create(name, **params)


def list_datasets(pattern: str = "*"):
    return dataset_registry.list(pattern)


def create_dataset(name: str, **params) -> Dataset:
    return dataset_registry.create(name, **params)
