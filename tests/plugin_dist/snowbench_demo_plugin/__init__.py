"""The README's example plugin: a complete third-party filter and dataset."""

import numpy as np

from snowbench import Dataset, DatasetCard, FilterCard, FilterParamError, Scan, SeenData, SnowFilter


class LowIntensity(SnowFilter):
    """Flags points darker than ``max_intensity`` (raw 0-255 scale) within ``max_range_m``."""

    card = FilterCard(name="demo_low_intensity", title="Low intensity", inputs=("intensity",),
                      citation="example plugin")

    def __init__(self, max_intensity: float = 1.0, max_range_m: float = 20.0):
        self.max_intensity = max_intensity
        self.max_range_m = max_range_m

    def validate_params(self):
        if self.max_range_m <= 0:
            raise FilterParamError("demo_low_intensity: max_range_m must be > 0")

    def _score(self, scan):
        return (self.max_intensity - scan.intensity_as("raw255")).astype(np.float32)

    def _predict(self, scan):
        return (scan.intensity_as("raw255") < self.max_intensity) & (scan.range < self.max_range_m)


class TunedLowIntensity(LowIntensity):
    """The same rule with a default "tuned" on the labels of demo/0, declared on the card, and
    "trained" on demo/1's points through ``seen_data()`` (as a learned plugin would report its
    checkpoint's training data)."""

    card = FilterCard(name="demo_tuned", title="Tuned low intensity", inputs=("intensity",),
                      citation="example plugin",
                      seen_data=(SeenData("demo_points", ("demo/0",), "labels", "tuned",
                                          "max_intensity chosen on this scan's labels"),))

    def seen_data(self):
        return super().seen_data() + (SeenData("demo_points", ("demo/1",), "points", "trained",
                                               "plugin weights"),)


class DemoDataset(Dataset):
    card = DatasetCard(name="demo_points", title="Demo points")

    def __init__(self, n_scans: int = 2):
        self.n_scans = n_scans

    def scan_ids(self):
        return [f"demo/{i}" for i in range(self.n_scans)]

    def load(self, i):
        rng = np.random.default_rng(i)
        xyz = rng.normal(size=(100, 3)) * 5
        return Scan(xyz=xyz, intensity=rng.integers(0, 5, 100), label=(rng.random(100) < 0.2).astype(np.int8),
                    source_id=self.scan_ids()[i])
