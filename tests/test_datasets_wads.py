"""WADS reader on the real wads-mini scans, checked against independent computations on the raw files."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from snowbench.dataset import DatasetError
from snowbench.projection import project_scan
from snowbench.registry import datasets
from snowbench.scan import IGNORED, NOT_SNOW, SNOW

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
WADS = DATA / "wads-mini"
SEQ = WADS / "sequences" / "36"
FRAMES = sorted(p.stem for p in (SEQ / "velodyne").glob("*.bin")) if SEQ.is_dir() else []
pytestmark = [
    pytest.mark.data,
    pytest.mark.skipif(not FRAMES, reason=f"real WADS sample scans not found under {WADS} (../shared/data/wads-mini)"),
]


def WADSDataset(**kw):
    return datasets.create("wads", **kw)


def _raw(frame):
    pts = np.fromfile(SEQ / "velodyne" / f"{frame}.bin", dtype=np.float32).reshape(-1, 4)  # (N, 4)
    lab = np.fromfile(SEQ / "labels" / f"{frame}.label", dtype=np.uint32)  # (N,)
    return pts, lab


@pytest.fixture(scope="module")
def ds():
    return WADSDataset(root=WADS)


def test_discovery(ds):
    assert ds.scan_ids() == [f"36/{f}" for f in FRAMES]
    assert len(ds) == len(FRAMES) == 12
    assert all(ds.sequence_of(i) == "36" for i in range(len(ds)))
    # The root may be the sequences folder itself.
    assert WADSDataset(root=WADS / "sequences").scan_ids() == ds.scan_ids()


@pytest.mark.parametrize("i", range(12))
def test_counts_match_raw_files(ds, i):
    frame = FRAMES[i]
    pts, lab = _raw(frame)
    scan = ds.load(i)
    uniq = np.unique(pts, axis=0)
    assert scan.meta["n_raw_points"] == pts.shape[0] == (SEQ / "velodyne" / f"{frame}.bin").stat().st_size // 16
    assert len(scan) == uniq.shape[0]
    assert np.array_equal(scan.xyz, uniq[:, :3]) and np.array_equal(scan.intensity, uniq[:, 3])
    # Index map: raw rows of the kept points, and the kept point of every raw row.
    assert np.array_equal(pts[scan.meta["raw_index"]], uniq)
    assert np.array_equal(uniq[scan.meta["raw_inverse"]], pts)
    # 110 / 111 counts after de-duplication, computed independently with pandas on (point, label).
    df = pd.DataFrame(pts, columns=list("xyzi"))
    df["semid"] = lab & 0xFFFF
    dd = df.drop_duplicates()
    assert len(dd) == len(scan)  # copies always carry the same label
    assert int((scan.label == SNOW).sum()) == int((dd.semid == 110).sum())
    assert int((scan.label == NOT_SNOW).sum()) == int((dd.semid != 110).sum())
    assert int((scan.meta["semantic"] == 111).sum()) == int((dd.semid == 111).sum())
    assert scan.meta["dedup_label_conflicts"] == 0
    assert scan.intensity_scale == "raw255" and scan.profile.name == "wads64"


def test_raw_mode_keeps_duplicates():
    d = WADSDataset(root=WADS, frames="042223", dedup=False)
    pts, lab = _raw("042223")
    scan = d.load(0)
    assert len(scan) == pts.shape[0]
    assert np.array_equal(scan.xyz, pts[:, :3])
    assert int((scan.label == SNOW).sum()) == int(((lab & 0xFFFF) == 110).sum())
    assert d.protocol()["dedup"] is False


def test_ring_recovery_residual(ds):
    scan = ds.load(0)
    xyz = scan.xyz.astype(np.float64)
    el = np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))
    table = scan.profile.elevation_table()
    assert np.abs(el - table[scan.ring]).max() < 1e-3
    assert scan.meta["ring_residual_max_deg"] < 1e-3


def test_lisnownet_relabel_flag():
    pts, lab = _raw("042224")
    d = WADSDataset(root=WADS, frames=42224, lisnownet_relabel=True)
    scan = d.load(0)
    df = pd.DataFrame(pts, columns=list("xyzi"))
    df["semid"] = lab & 0xFFFF
    dd = df.drop_duplicates()
    assert int((scan.label == IGNORED).sum()) == int(((dd.semid == 110) & (dd.i > 1)).sum()) > 0
    assert int((scan.label == SNOW).sum()) == int(((dd.semid == 110) & (dd.i <= 1)).sum())
    p = d.protocol()
    assert p["lisnownet_relabel"] is True and WADSDataset(root=WADS).protocol()["lisnownet_relabel"] is False


def test_frame_and_sequence_selection():
    train = WADSDataset(root=WADS, frames="042223-042230")
    evals = WADSDataset(root=WADS, sequences=[36], frames=["042231", "042232", "36/042233", 42234])
    assert train.scan_ids() == [f"36/{f}" for f in FRAMES[:8]]
    assert evals.scan_ids() == [f"36/{f}" for f in FRAMES[8:]]
    assert WADSDataset(root=WADS, sequences="36").scan_ids() == [f"36/{f}" for f in FRAMES]
    with pytest.raises(DatasetError, match="unknown sequence '99'"):
        WADSDataset(root=WADS, sequences=[99])
    with pytest.raises(DatasetError, match="unknown frame"):
        WADSDataset(root=WADS, frames="000001")
    with pytest.raises(DatasetError, match="unknown split"):
        WADSDataset(root=WADS, split="kitti")
    with pytest.raises(DatasetError, match="needs sequence"):
        WADSDataset(root=WADS, split="lisnownet", subset="test")
    with pytest.raises(DatasetError, match="no subset 'val'"):
        WADSDataset(root=WADS, split="lisnownet", subset="val")
    part = WADSDataset(root=WADS, split="lisnownet", subset="train", allow_missing=True)
    assert part.protocol()["sequences"] == ["36"] and "15" not in part.protocol()["missing_sequences"]
    assert "11" in part.protocol()["missing_sequences"]


def test_rebuild_pickle_and_laziness(monkeypatch):
    d = WADSDataset(root=str(WADS), frames="042231-042234")
    clone = pickle.loads(pickle.dumps(d))
    again = type(d)(**d.get_params())
    assert clone.scan_ids() == again.scan_ids() == d.scan_ids()
    assert clone.fingerprint() == again.fingerprint() == d.fingerprint()
    assert np.array_equal(clone.load(1).xyz, d.load(1).xyz)
    # Nothing is read before load(): a reader that explodes is never called by the cheap calls.
    import snowbench.datasets.kitti as mod  # the WADS reader is the KITTI-style reader

    def boom(*a, **k):
        raise AssertionError("points read too early")

    monkeypatch.setattr(mod, "read_bin", boom)
    monkeypatch.setenv("SNOWBENCH_NO_CACHE", "1")  # a scan-cache hit would not read the file at all
    lazy = WADSDataset(root=WADS)
    assert len(lazy) == 12 and lazy.scan_ids() and lazy.fingerprint() and lazy.protocol()
    with pytest.raises(AssertionError, match="too early"):
        lazy.load(0)


def test_projection_on_real_scan(ds):
    scan = ds.load(0)
    for width in (2048, 1800):
        proj = project_scan(scan, width=width)
        assert proj.shape == (64, width)
        # Independent pixel count: unique (ring, column) pairs by the LiSnowNet formula.
        az = np.arctan2(scan.xyz[:, 1].astype(np.float64), scan.xyz[:, 0].astype(np.float64))
        col = np.floor((1 - 0.5 * (az / np.pi + 1)) * width).astype(int) % width
        n_pix = len(np.unique(np.asarray(scan.ring, dtype=np.int64) * width + col))
        assert int(proj.valid().sum()) == n_pix
        assert int(proj.collided().sum()) == len(scan) - n_pix
        back = proj.back_project(proj.image(np.arange(len(scan)), fill=-1))
        assert back.min() >= 0  # every point receives a pixel decision
        r = scan.range
        assert np.all(r[back] <= r + 1e-6)  # the representative is never farther than the point


@pytest.mark.slow
def test_projection_collision_share_on_real_frames(ds):
    """The collision share that docs/sources.md#measured reports (14.1-16.5 % per frame)."""
    shares = []
    for i in range(len(ds)):
        scan = ds.load(i)
        for width in (1800, 2048):
            proj = project_scan(scan, width=width)
            # independent count: points minus distinct (ring, column) pairs
            az = np.arctan2(scan.xyz[:, 1].astype(np.float64), scan.xyz[:, 0].astype(np.float64))
            col = np.floor((1 - 0.5 * (az / np.pi + 1)) * width).astype(int) % width
            n_pix = len(np.unique(np.asarray(scan.ring, dtype=np.int64) * width + col))
            assert int(proj.collided().sum()) == len(scan) - n_pix
            shares.append((len(scan) - n_pix) / len(scan))
    assert 0.140 < min(shares) and max(shares) < 0.166, (min(shares), max(shares))
    assert 0.150 < float(np.mean(shares)) < 0.160
