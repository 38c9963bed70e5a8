"""A new dataset is one class (scan_ids, paths, read) and one registration; the base class gives it
the scan cache, pickling by parameters and a run. This test is the walk-through of the "a
dataset" row of docs/architecture.md."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from snowbench.dataset import Dataset, DatasetCard, DatasetError
from snowbench.executors import SerialExecutor
from snowbench.registry import datasets
from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark
from snowbench.scan import Scan
from snowbench.sensors import WADS64

READS: list[tuple[str, int]] = []  # (root, index) of every uncached read, this process


class NpyFolder(Dataset):
    """Scans stored as ``ROOT/*.npy`` arrays of (N, 5) float32: x, y, z, intensity, label.

    Parameters
    ----------
    root : str or Path
        Folder of the ``.npy`` files.
    """

    card = DatasetCard(name="npy-folder-test", title="npy folder (test reader)", has_labels=True, sensor="wads64")

    def __init__(self, root=None) -> None:
        self.root = root
        if root is None or not Path(root).is_dir():
            raise DatasetError(f"npy-folder-test: folder not found: {root}")
        self._files = sorted(Path(root).glob("*.npy"))

    def scan_ids(self):
        return [f"npy/{p.stem}" for p in self._files]

    def paths(self, index):
        return (self._files[index],)

    def read(self, index):
        READS.append((str(self.root), index))
        a = np.load(self._files[index])  # (N, 5) float32
        return Scan(xyz=a[:, :3], intensity=a[:, 3], label=a[:, 4].astype(np.int8), profile=WADS64,
                    source_id=self.scan_ids()[index])


@pytest.fixture
def npy_root(tmp_path):
    rng = np.random.default_rng(5)
    root = tmp_path / "npy"
    root.mkdir()
    for k in range(3):
        n = 500 + 100 * k
        a = np.column_stack([rng.uniform(-30, 30, (n, 3)), rng.integers(0, 60, n), rng.random(n) < 0.1])
        np.save(root / f"{k:03d}.npy", a.astype(np.float32))
    datasets.register("npy-folder-test", NpyFolder)
    yield root
    datasets.unregister("npy-folder-test")


def test_base_class_caches_by_paths(npy_root):
    READS.clear()
    d = datasets.create("npy-folder-test", root=str(npy_root))
    first = d.load(1)
    again = datasets.create("npy-folder-test", root=str(npy_root)).load(1)
    assert READS == [(str(npy_root), 1)]  # the second load came from the cache
    assert np.array_equal(first.xyz, again.xyz) and np.array_equal(first.label, again.label)
    assert again.profile is WADS64 and again.source_id == "npy/001"
    # Rewriting the file (another size) invalidates its entry.
    a = np.load(npy_root / "001.npy")
    np.save(npy_root / "001.npy", a[:-10])
    assert len(datasets.create("npy-folder-test", root=str(npy_root)).load(1)) == len(a) - 10
    assert READS == [(str(npy_root), 1), (str(npy_root), 1)]
    clone = pickle.loads(pickle.dumps(d))
    assert clone.get_params() == {"root": str(npy_root)} and clone.scan_ids() == d.scan_ids()


def test_registered_dataset_runs_and_counts(npy_root, tmp_path):
    run = run_benchmark([FilterSpec.of("all"), FilterSpec.of("none")], [DatasetSpec.of("npy-folder-test", root=str(npy_root))],
                        run_dir=tmp_path / "run", executor=SerialExecutor(), warmup=0)
    rec = pd.read_csv(run / "records.csv")
    assert sorted(rec.scan_id.unique()) == ["npy/000", "npy/001", "npy/002"], rec.to_string()
    for k in range(3):
        lab = np.load(npy_root / f"{k:03d}.npy")[:, 4]
        row_all = rec[(rec["filter"] == "all") & (rec.scan_id == f"npy/{k:03d}")].iloc[0]
        row_none = rec[(rec["filter"] == "none") & (rec.scan_id == f"npy/{k:03d}")].iloc[0]
        assert (row_all.tp, row_all.fp, row_all.fn) == (int((lab == 1).sum()), int((lab == 0).sum()), 0)
        assert (row_none.tp, row_none.fn, row_none.tn) == (0, int((lab == 1).sum()), int((lab == 0).sum()))


def test_cache_profile_must_match_the_read_scans(npy_root):
    class NoSensorCard(NpyFolder):
        card = DatasetCard(name="npy-nosensor-test", title="npy folder, card without sensor")

    d = NoSensorCard(root=str(npy_root))
    assert d.cache_profile() is None
    with pytest.raises(DatasetError, match=r"read\(0\) gave a scan with sensor profile 'wads64' but cache_profile\(\) is None"):
        d.load(0)
    NoSensorCard.cache_profile = lambda self: WADS64
    try:
        assert d.load(0).profile is WADS64
    finally:
        del NoSensorCard.cache_profile
