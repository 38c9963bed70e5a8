"""Tests of the synthetic snowfall generator (datasets/synthetic.py, synth_generator.py, synth_scan.py,
synth_scene.py, synth_snow.py, synth_cli.py).

Checks against independent computations: numpy reading of the written files, np.unique for
duplicates, the sensor ring table, scipy quadrature for the particle size distribution, and a
brute-force Monte Carlo of *all* flakes in a beam for the thinned Poisson sampler.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from snowbench.datasets import synthetic as syn
from snowbench.datasets.synth_snow import BeamModel, SnowSampler, snow_psd

import snowbench
from snowbench.dataset import DatasetError
from snowbench.sensors import VLP32C, WADS64, ring_from_elevation

SEEDS = tuple(range(6))


@pytest.fixture(scope="module")
def wads_like_scans():
    return [syn.generate_scan(syn.scan_seed(7, i), dedup=True) for i in SEEDS]


# ---- WADS statistics (../shared/data/README.md) ---------------------------------------------

def test_default_scans_match_wads_statistics(wads_like_scans):
    """Pooled over a set of default scans, as the README's sequence-36 figures are pooled.

    Real WADS: snow 6.7 % (4.7-8.4 % per frame), 98.4 % of snow at intensity 0, snow range
    median 6.6 m and 95th percentile 11.3 m, non-snow intensity median 8.
    """
    snow = np.concatenate([sc.label == 1 for sc in wads_like_scans])
    r = np.concatenate([sc.range for sc in wads_like_scans])
    inten = np.concatenate([sc.intensity for sc in wads_like_scans])
    assert 0.047 <= snow.mean() <= 0.084, f"pooled snow fraction {snow.mean():.4f}"
    assert (inten[snow] == 0).mean() >= 0.95
    assert 5.0 <= np.median(r[snow]) <= 8.0
    assert np.percentile(r[snow], 95) <= 15.0
    assert 4.0 <= np.median(inten[~snow]) <= 20.0
    # Streets differ (open squares vs. built-up blocks): each scan stays within a wider band.
    for sc in wads_like_scans:
        frac = (sc.label == 1).mean()
        assert 0.025 <= frac <= 0.12, f"{sc.source_id}: snow fraction {frac:.4f}"
        assert 5.0 <= np.median(sc.range[sc.label == 1]) <= 8.0


def test_snow_labels_agree_with_semantic_ids(wads_like_scans):
    sc = wads_like_scans[0]
    sem = sc.meta["semantic"]
    np.testing.assert_array_equal(sc.label == 1, sem == 110)
    present = set(np.unique(sem).tolist())
    assert {110, 111, 40, 50}.issubset(present)
    assert present <= {0, 10, 40, 50, 70, 71, 72, 80, 81, 110, 111}


# ---- determinism and geometry ----------------------------------------------------------------

def test_deterministic_by_seed_and_seed_changes_scan():
    a = syn.generate_points(5)
    b = syn.generate_points(5)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    c = syn.generate_points(6)
    assert a[0].shape != c[0].shape or not np.array_equal(a[0], c[0])


def test_same_scene_across_snowfall_rates_and_more_snow_when_heavier():
    light = syn.generate_scan(11, 0.3, dedup=True)
    heavy = syn.generate_scan(11, 3.0, dedup=True)
    none = syn.generate_scan(11, 0.0, dedup=True)
    assert (none.label == 1).sum() == 0
    assert (light.label == 1).sum() < (heavy.label == 1).sum()
    # Buildings: the same street, whatever the weather (counts within the snow's occlusion).
    nb = [(s.meta["semantic"] == 50).sum() for s in (none, light, heavy)]
    assert nb[0] >= nb[1] >= nb[2] > 0.8 * nb[0]


def test_rings_ranges_and_ground_geometry():
    pts, sem, ring = syn.generate_points(3)
    xyz = pts[:, :3].astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    ring2, resid = ring_from_elevation(xyz, WADS64.elevation_table())
    np.testing.assert_array_equal(ring2, ring)
    assert resid.max() < 1e-3
    # Ranges are quantised to the 4 mm step (float32 rounding aside).
    q = r / 0.004
    assert np.abs(q - np.round(q)).max() < 0.01
    # Road and accumulated snow lie on the ground plane z = -mounting height (range noise 2 cm).
    ground = (sem == 40) | (sem == 111)
    assert np.abs(xyz[ground, 2] + WADS64.mounting_height_m).max() < 0.1
    assert r.max() <= WADS64.max_range_m + 0.01
    # Intensity: whole counts 0..255.
    assert np.array_equal(pts[:, 3], np.round(pts[:, 3])) and pts[:, 3].min() >= 0 and pts[:, 3].max() <= 255


def test_dual_returns_make_exact_duplicates_with_equal_labels():
    pts, sem, _ = syn.generate_points(4, dual_returns=True)
    uniq, inv, cnt = np.unique(pts, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    assert cnt.max() == 2 and 0.2 < 1 - len(uniq) / len(pts) < 0.5  # WADS: about 40 % copies
    first = np.full(len(uniq), -1)
    first[inv[::-1]] = sem[::-1]
    np.testing.assert_array_equal(first[inv], sem)  # copies carry the same label
    single, _, _ = syn.generate_points(4, dual_returns=False)
    assert len(np.unique(single, axis=0)) == len(single)


def test_vlp32c_profile():
    sc = syn.generate_scan(2, profile=VLP32C)
    assert sc.intensity_scale == "unit" and sc.intensity.max() <= 1.0
    np.testing.assert_allclose(sc.intensity * 255, np.round(sc.intensity * 255), atol=1e-3)
    assert set(np.unique(sc.ring).tolist()) <= set(range(32))
    assert len(np.unique(np.column_stack([sc.xyz, sc.intensity]), axis=0)) == len(sc)  # single return
    assert (sc.label == 1).sum() > 0


# ---- particle physics -------------------------------------------------------------------------

def test_psd_moments_against_quadrature():
    from scipy.integrate import quad

    psd = snow_psd(1.0)
    n, _ = quad(lambda d: psd.n0_m3_mm * np.exp(-psd.lam_per_mm * d), 0, np.inf)
    assert n == pytest.approx(psd.number_m3, rel=1e-6)
    ext, _ = quad(lambda d: 2 * np.pi / 4 * (d * 1e-3) ** 2 * psd.n0_m3_mm * np.exp(-psd.lam_per_mm * d), 0, np.inf)
    assert ext == pytest.approx(psd.extinction_per_m(), rel=1e-6)
    # Gunn-Marshall melted Lambda = 25.5 S^-0.48 cm^-1, flakes larger by (1/0.1)^(1/3).
    assert psd.lam_per_mm == pytest.approx(2.55 / 10 ** (1 / 3), rel=1e-9)
    with pytest.raises(ValueError, match="snowfall_mmh"):
        snow_psd(-1.0)
    with pytest.raises(ValueError, match="snowfall_mmh"):
        syn.generate_points(0, 1e-256)  # the fits blow up as S -> 0 (found by hypothesis)


def test_thinned_sampler_matches_brute_force_monte_carlo():
    """Simulate every flake in the beam volume (all sizes) and keep the detectable ones."""
    psd = snow_psd(1.0)
    beam = BeamModel(overlap_m=2.0)
    rho_p, p_th, alpha, r_end = 0.25, 2e-5, psd.extinction_per_m(), 10.0
    sampler = SnowSampler(psd, beam, rho_p, p_th, alpha, r_max_m=20.0, dr_m=0.005)
    rng = np.random.default_rng(0)
    n_beams = 4000
    grid = np.linspace(0, r_end, 20001)
    area = beam.area_m2(grid)
    vol = np.trapezoid(area, grid)  # m^3 of one beam's footprint volume
    k = rng.poisson(psd.number_m3 * vol, n_beams)
    total = k.sum()
    cdf = np.concatenate([[0], np.cumsum(0.5 * (area[1:] + area[:-1]) * np.diff(grid))]) / vol
    r = np.interp(rng.random(total), cdf, grid)
    d = rng.exponential(1 / psd.lam_per_mm, total)
    frac = np.minimum(1, np.pi / 4 * (d * 1e-3) ** 2 / beam.area_m2(r))
    power = rho_p * frac * beam.overlap(r) * np.exp(-2 * alpha * r) / r ** 2
    det = power >= p_th
    mc_mean = det.sum() / n_beams
    expected = float(sampler.expected_count(np.array([r_end]))[0])
    assert expected == pytest.approx(mc_mean, rel=0.05)
    b, rs, pw, _ = sampler.sample(np.full(n_beams, r_end), np.random.default_rng(1))
    assert (pw >= p_th * (1 - 1e-6)).all() and rs.max() <= r_end
    assert np.median(rs) == pytest.approx(np.median(r[det]), rel=0.05)


# ---- files -------------------------------------------------------------------------------------

def test_semantickitti_round_trip(tmp_path):
    paths = syn.write_semantickitti(tmp_path, 2, [0.5, 2.0], seed=3)
    assert [p.relative_to(tmp_path).as_posix() for p in paths] == [
        "sequences/00/velodyne/000000.bin", "sequences/00/velodyne/000001.bin",
        "sequences/01/velodyne/000000.bin", "sequences/01/velodyne/000001.bin"]
    pts, sem, _ = syn.generate_points(syn.scan_seed(3, 1), 2.0)
    raw = np.fromfile(tmp_path / "sequences/01/velodyne/000001.bin", dtype=np.float32).reshape(-1, 4)
    lab = np.fromfile(tmp_path / "sequences/01/labels/000001.label", dtype=np.uint32)
    np.testing.assert_array_equal(raw, pts)
    np.testing.assert_array_equal(lab & 0xFFFF, sem)
    assert (lab >> 16).max() == 0


def test_round_trip_through_wads_reader(tmp_path):
    wads = pytest.importorskip("snowbench.datasets.wads", reason="WADS reader (datasets/wads.py) not there yet")
    syn.write_semantickitti(tmp_path, 1, 1.0, seed=9)
    ds = wads.WADSDataset(root=tmp_path, sequences=["00"])
    got = ds.load(0)
    want = syn.generate_scan(syn.scan_seed(9, 0), 1.0, dedup=True)
    np.testing.assert_array_equal(got.xyz, want.xyz)
    np.testing.assert_array_equal(got.intensity, want.intensity)
    np.testing.assert_array_equal(got.label, want.label)


# ---- datasets ----------------------------------------------------------------------------------

def test_synthetic_dataset_registry_params_and_pickle():
    ds = snowbench.create_dataset("synthetic", n_scans=2, snowfall_mmh=[0.5, 1.5], seed=4)
    assert len(ds) == 4 and ds.scan_ids()[3] == "synthetic/01/000001"
    assert ds.sequence_of(2) == "01"
    assert ds.get_params()["snowfall_mmh"] == [0.5, 1.5]
    ds2 = pickle.loads(pickle.dumps(ds))
    a, b = ds[1], ds2[1]
    np.testing.assert_array_equal(a.xyz, b.xyz)
    raw = syn.generate_points(syn.scan_seed(4, 1), 0.5)[0]
    assert len(a) == len(np.unique(raw, axis=0))
    assert ds.protocol()["dedup"] is True
    for bad in ({"n_scans": 0}, {"snowfall_mmh": -1}, {"sensor": "hdl64"}, {"snowfall_mmh": "lots"}, {"seed": -1}):
        with pytest.raises(DatasetError):
            syn.SyntheticDataset(**bad)


def test_default_dataset_cache_is_atomic_and_files_are_read_back(tmp_path, monkeypatch):
    monkeypatch.setattr(syn, "DEFAULT_SET", {"n_scans": 2, "snowfall_mmh": [1.0], "sensor": "wads64", "seed": 5})
    cache = tmp_path / "cache"
    ds = syn.DefaultSyntheticDataset(cache_dir=str(cache))
    assert len(ds) == 2
    s0 = ds[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache"]  # no temporary folder left
    assert (cache / "synthetic.json").exists()
    # A later instance reads the same files without regenerating them.
    mtime = (cache / "sequences/00/velodyne/000000.bin").stat().st_mtime_ns
    ds2 = pickle.loads(pickle.dumps(syn.DefaultSyntheticDataset(**ds.get_params())))
    np.testing.assert_array_equal(ds2[0].xyz, s0.xyz)
    assert (cache / "sequences/00/velodyne/000000.bin").stat().st_mtime_ns == mtime
    assert ds.fingerprint() == ds2.fingerprint()
    want = syn.generate_scan(syn.scan_seed(5, 0), 1.0, dedup=True)
    np.testing.assert_array_equal(s0.xyz, want.xyz)
    np.testing.assert_array_equal(s0.label, want.label)


def test_default_dataset_uses_env_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SNOWBENCH_CACHE", str(tmp_path))
    assert syn.DefaultSyntheticDataset().root == Path(tmp_path) / "synthetic-default-v1"


# ---- CLI ---------------------------------------------------------------------------------------

def test_synth_main_writes_and_rejects_bad_values(tmp_path, capsys):
    out = tmp_path / "out"
    assert syn.synth_main(["--out", str(out), "--scans", "1", "--snowfall-mmh", "0.8", "--sensor", "vlp32c", "--seed", "2"]) == 0
    raw = np.fromfile(out / "sequences/00/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(raw, syn.generate_points(syn.scan_seed(2, 0), 0.8, VLP32C)[0])
    capsys.readouterr()
    assert syn.synth_main(["--out", str(out), "--scans", "0"]) != 0
    assert "--scans" in capsys.readouterr().err
    assert syn.synth_main(["--out", str(out), "--snowfall-mmh", "-3"]) != 0
    assert syn.synth_main(["--out", str(out), "--sensor", "hdl64"]) != 0
    capsys.readouterr()
    assert syn.synth_main(["--out", str(out), "--seed", "-1"]) != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--seed" in err  # one line, naming the option
    assert syn.synth_main(["--help"]) == 0


def test_default_dataset_regenerates_a_stale_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(syn, "DEFAULT_SET", {"n_scans": 1, "snowfall_mmh": [1.0], "sensor": "wads64", "seed": 5})
    cache = tmp_path / "c"
    (cache / "sequences/00/velodyne").mkdir(parents=True)
    (cache / "sequences/00/velodyne/000000.bin").write_bytes(b"\0" * 32)
    (cache / "synthetic.json").write_text('{"generator_version": 0}')
    s = syn.DefaultSyntheticDataset(cache_dir=str(cache))[0]
    want = syn.generate_scan(syn.scan_seed(5, 0), 1.0, dedup=True)
    np.testing.assert_array_equal(s.xyz, want.xyz)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]


@pytest.mark.slow
def test_bench_generate_wads64_scan(benchmark):
    """Speed target (not asserted): <= 1 s per 64-ring scan on one core; see benchmarks/synth_stats.py."""
    pts, _, _ = benchmark(syn.generate_points, 1)
    assert len(pts) > 100_000


@pytest.mark.open3d
def test_ray_caster_against_open3d_meshes():
    """Independent check of the analytic prism intersections: Open3D's BVH ray caster on
    triangle meshes of the same boxes and (finely faceted) cylinders, plus the ground."""
    o3d = pytest.importorskip("open3d")
    from snowbench.datasets.synth_scene import Scene, cast_rays

    boxes = np.array([[4.0, 9.0, -3.0, 2.0, 0.0, 6.0], [-8.0, -6.0, -1.0, 1.0, 0.5, 1.5],
                      [-2.0, 2.0, 5.0, 7.0, 0.0, 3.0]])
    cyls = np.array([[0.0, -6.0, 0.5, 0.0, 8.0], [-4.0, 4.0, 1.0, 2.0, 4.0]])
    scene = Scene(boxes=boxes, box_sem=np.array([50, 10, 50], np.uint32), box_rho=np.full(3, 0.3),
                  box_kappa=np.zeros(3), cyls=cyls, cyl_sem=np.array([80, 71], np.uint32),
                  cyl_rho=np.full(2, 0.2), cyl_kappa=np.zeros(2), road_y=0.0, road_half_width=4.0,
                  patches=np.zeros((0, 3)), yaw=0.3)
    h = 1.7
    elev = np.deg2rad(np.linspace(-25, 15, 41))
    az = np.deg2rad(np.arange(0, 360, 0.5) + 0.1)
    hits = cast_rays(scene, elev, az, h, np.random.default_rng(0))

    rs = o3d.t.geometry.RaycastingScene()
    for b in boxes:
        m = o3d.geometry.TriangleMesh.create_box(b[1] - b[0], b[3] - b[2], b[5] - b[4])
        m.translate((b[0], b[2], b[4] - h))
        rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    for c in cyls:
        m = o3d.geometry.TriangleMesh.create_cylinder(radius=c[2], height=c[4] - c[3], resolution=720, split=1)
        m.translate((c[0], c[1], (c[3] + c[4]) / 2 - h))
        rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    g = o3d.geometry.TriangleMesh()
    g.vertices = o3d.utility.Vector3dVector([[-1e3, -1e3, -h], [1e3, -1e3, -h], [1e3, 1e3, -h], [-1e3, 1e3, -h]])
    g.triangles = o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(g))
    phi = az[None, :] + scene.yaw  # street frame
    d = np.stack(np.broadcast_arrays(np.cos(elev)[:, None] * np.cos(phi), np.cos(elev)[:, None] * np.sin(phi),
                                     np.sin(elev)[:, None]), -1).reshape(-1, 3)
    rays = np.hstack([np.zeros_like(d), d]).astype(np.float32)
    t_o3d = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(hits.t.shape)
    t_o3d = np.where(t_o3d > 1.5e3, np.inf, t_o3d)  # rays that only meet the far edge of the ground mesh
    both = np.isfinite(t_o3d) & np.isfinite(hits.t)
    assert np.array_equal(np.isfinite(t_o3d), np.isfinite(hits.t))
    err = np.abs(t_o3d[both] - hits.t[both])
    # Facets of the 720-gon cylinders deviate by r(1 - cos(pi/720)) < 1e-5 m, float32 rays ~1e-5 relative.
    assert np.quantile(err, 0.999) < 1e-3 and err.max() < 0.05
    assert (hits.sem[hits.t < 1e3] != 0).all()


@pytest.mark.slow
def test_default_set_reproduces_the_reference_bytes(tmp_path):
    """The built-in set is byte-identical to the reference recorded in the code (the
    guarantee that every run, here or on CI, scores the same scans)."""
    import warnings

    ds = syn.DefaultSyntheticDataset(cache_dir=str(tmp_path / "d"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds.ensure()
    assert (tmp_path / "d" / "sha256.txt").read_text().strip() == syn.DEFAULT_SET_SHA256
    assert ds.fingerprint() == syn.DEFAULT_SET_FINGERPRINT  # what the shipped checkpoints record
    assert len(ds) == 24 and ds.sequence_of(23) == "02"
    sc = ds[9]
    assert sc.meta["snowfall_mmh"] == 1.0 and 0.02 < (sc.label == 1).mean() < 0.15


def test_flakes_replace_the_surface_of_their_own_firing_and_lie_in_front_of_it():
    """Same street with and without snow, single return: match points by firing (ring, azimuth
    step) and check that every flake sits in front of the surface its beam would have hit."""
    def by_firing(pts, ring):
        az = np.degrees(np.arctan2(pts[:, 1].astype(np.float64), pts[:, 0].astype(np.float64))) % 360.0
        steps = az / WADS64.azimuth_resolution_deg
        off = np.median(steps % 1.0)
        col = np.floor(steps - off + 0.5).astype(np.int64) % 1800
        return ring.astype(np.int64) * 1800 + col

    clear, sem0, ring0 = syn.generate_points(21, 0.0, dual_returns=False)
    snowy, sem1, ring1 = syn.generate_points(21, 2.0, dual_returns=False)
    k0, k1 = by_firing(clear, ring0), by_firing(snowy, ring1)
    assert len(np.unique(k0)) == len(k0) and len(np.unique(k1)) == len(k1)  # one point per firing
    r0 = dict(zip(k0.tolist(), np.linalg.norm(clear[:, :3], axis=1).tolist(), strict=True))
    r1 = np.linalg.norm(snowy[:, :3], axis=1)
    snow = sem1 == 110
    behind = np.array([r0.get(k, np.inf) for k in k1[snow].tolist()])
    assert snow.sum() > 1000
    assert (r1[snow] < behind + 0.1).all()
    # Where a flake answered, the clear scan's surface is mostly present (flakes are not
    # restricted to the open sky), and non-snow points keep their clear-weather range.
    assert np.isfinite(behind).mean() > 0.5
    surf = ~snow & np.isin(k1, k0)
    same = np.array([r0[k] for k in k1[surf].tolist()])
    assert np.quantile(np.abs(r1[surf] - same), 0.99) < 0.15


@pytest.mark.slow
def test_invariants_hold_for_any_seed_rate_and_sensor():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    @settings(max_examples=6, deadline=None, derandomize=True)
    @given(seed=st.integers(0, 2**40), rate=st.sampled_from([0.0]) | st.floats(syn.MIN_SNOWFALL_MMH, 6.0),
           sensor=st.sampled_from(["wads64", "vlp32c"]),
           dual=st.sampled_from([None, True, False]))
    def check(seed, rate, sensor, dual):
        prof = syn.PROFILES[sensor]
        pts, sem, ring = syn.generate_points(seed, rate, prof, dual)
        assert pts.dtype == np.float32 and pts.shape[1] == 4 and len(pts) == len(sem) == len(ring)
        xyz = pts[:, :3].astype(np.float64)
        r = np.linalg.norm(xyz, axis=1)
        ring2, resid = ring_from_elevation(xyz, prof.elevation_table())
        assert np.array_equal(ring2, ring) and resid.max() < 1e-3
        assert r.min() > 0 and r.max() <= prof.max_range_m + 0.01
        scale = 1.0 if prof.intensity_scale == "raw255" else 255.0
        counts = pts[:, 3] * scale
        assert np.abs(counts - np.round(counts)).max() < 1e-3 and counts.min() >= 0 and counts.max() <= 255.001
        assert r[sem == 110].max(initial=0) < 60.0 and (rate > 0 or not (sem == 110).any())
        _, cnt = np.unique(pts, axis=0, return_counts=True)
        is_dual = prof.dual_return if dual is None else dual
        assert cnt.max() <= (2 if is_dual else 1)

    check()


def test_written_files_are_read_through_the_kitti_readers_checks(tmp_path):
    """read_semantickitti shares datasets/_io.py's checks: a truncated point file, a NaN and a
    short label file are each one DatasetError naming the file."""
    (b,) = syn.write_semantickitti(tmp_path, 1, 1.0, seed=3)
    pts, sem = syn.read_semantickitti(b)
    assert pts.shape[1] == 4 and sem.shape == (len(pts),) and (sem == syn.SNOW_ID).any()
    lab = b.parent.parent / "labels" / (b.stem + ".label")
    good_bin, good_lab = b.read_bytes(), lab.read_bytes()
    b.write_bytes(good_bin[:-3])
    with pytest.raises(DatasetError, match=r"truncated.*000000\.bin"):
        syn.read_semantickitti(b)
    bad = np.frombuffer(good_bin, np.float32).copy()
    bad[5] = np.nan
    b.write_bytes(bad.tobytes())
    with pytest.raises(DatasetError, match="NaN"):
        syn.read_semantickitti(b)
    b.write_bytes(good_bin)
    lab.write_bytes(good_lab[:-4])
    with pytest.raises(DatasetError, match=r"labels but its point file has .*000000\.label"):
        syn.read_semantickitti(b)
