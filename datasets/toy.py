"""A tiny in-code scene (ground plane, a wall, scattered snow) for tests and quick demos.

Not a benchmark: it exercises the pipeline in milliseconds. The realistic default is the
synthetic snowfall generator (``synthetic-default``).
"""

from __future__ import annotations

import numpy as np

from snowbench.dataset import Dataset, DatasetCard
from snowbench.scan import NOT_SNOW, SNOW, Scan
from snowbench.sensors import WADS64

__all__ = ["ToyDataset", "make_toy_scan"]


def make_toy_scan(seed: int = 0, n_surface: int = 4000, n_snow: int = 300, source_id: str = "toy/0") -> Scan:
    """Ground plane and a wall (dense, bright) plus sparse, dark snow points near the sensor."""
    rng = np.random.default_rng(seed)
    n_ground = n_surface * 3 // 4
    ground = np.column_stack([rng.uniform(-20, 20, n_ground), rng.uniform(-20, 20, n_ground),
                              np.full(n_ground, -1.8) + rng.normal(0, 0.01, n_ground)])
    n_wall = n_surface - n_ground
    wall = np.column_stack([np.full(n_wall, 8.0) + rng.normal(0, 0.01, n_wall),
                            rng.uniform(-6, 6, n_wall), rng.uniform(-1.8, 2.0, n_wall)])
    direction = rng.normal(size=(n_snow, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    snow = direction * rng.gamma(2.0, 2.5, size=(n_snow, 1))
    snow[:, 2] = np.abs(snow[:, 2]) - 1.0
    xyz = np.vstack([ground, wall, snow]).astype(np.float32)
    intensity = np.concatenate([rng.integers(4, 40, n_surface), rng.integers(0, 2, n_snow)]).astype(np.float32)
    label = np.concatenate([np.full(n_surface, NOT_SNOW), np.full(n_snow, SNOW)]).astype(np.int8)
    return Scan(xyz=xyz, intensity=intensity, intensity_scale="raw255", label=label,
                profile=WADS64, source_id=source_id)


class ToyDataset(Dataset):
    """``n_scans`` toy scans, seeded by index.

    Parameters
    ----------
    n_scans : int
        Number of scans (default 3).
    seed : int
        Base seed (default 0).
    """

    card = DatasetCard(name="toy", title="Toy scene", citation="built in", has_labels=True, sensor="wads64")

    def __init__(self, n_scans: int = 3, seed: int = 0) -> None:
        self.n_scans = n_scans
        self.seed = seed

    def scan_ids(self):
        return [f"toy/{i:03d}" for i in range(int(self.n_scans))]

    def sequence_of(self, index):
        return "toy"

    def cache_protocol(self, index):
        return None  # built in code in milliseconds: nothing to cache

    def read(self, index):
        return make_toy_scan(seed=self.seed * 1000 + index, source_id=self.scan_ids()[index])
