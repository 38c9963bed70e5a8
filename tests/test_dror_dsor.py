"""DROR, DSOR and the Open3D ROR/SOR wrappers against independent brute-force references.

The references below are written straight from the definitions of the official code (docs/sources.md#dror and docs/sources.md#dsor; and, for
ROR/SOR, from Open3D's PointCloud.cpp): all pairwise distances with numpy, then the counting
or averaging rule, with no kd-tree. Masks must be *identical*, not close. The real-frame
check counts come from the official C++ code (docs/sources.md#measured).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from snowbench.filters.dror import DROR, dror_search_radius
from snowbench.filters.dsor import DSOR

from snowbench.base import FilterParamError, MissingInputError
from snowbench.metrics import confusion_counts, precision, recall
from snowbench.registry import filters as filter_registry
from snowbench.scan import Scan
from snowbench.sensors import WADS64

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "wads-mini" / "sequences" / "36"


# ---- independent references ----------------------------------------------------------------
def pairwise_sq_f32(xyz):
    """(N, N) float32 squared distances, summed x, y, z in float32 as FLANN does."""
    p = np.asarray(xyz, dtype=np.float32)
    d = np.zeros((len(p), len(p)), dtype=np.float32)
    for c in range(3):
        diff = p[:, None, c] - p[None, :, c]  # (N, N) float32
        d += diff * diff
    return d


def ref_dror(xyz, beta=3.0, alpha_deg=0.16, k_min=3, sr_min=0.04, formula="code", inclusive=False):
    """Official DROR.h decisions by a ball count over all pairs; True = snow."""
    p = np.asarray(xyz, dtype=np.float32)
    rxy = np.float32(np.sqrt(p[:, 0].astype(np.float64) ** 2 + p[:, 1].astype(np.float64) ** 2))
    a = alpha_deg * math.pi / 180.0
    if formula == "code":
        sr = beta * 2.0 * rxy.astype(np.float64) * math.sin(a)
    else:
        sr = beta * rxy.astype(np.float64) * a
    sr = np.float32(np.maximum(sr, sr_min))
    sr2 = np.float32(sr.astype(np.float64) ** 2)
    d2 = pairwise_sq_f32(p)
    within = (d2 <= sr2[:, None]) if inclusive else (d2 < sr2[:, None])
    count = within.sum(axis=1)  # the point itself is in its own row (distance 0)
    return ~(count >= k_min)


def ref_dsor(xyz, k=5, s=0.01, r_m=0.05):
    """Official dsor.hpp decisions from sorted pairwise distances; True = snow."""
    p = np.asarray(xyz, dtype=np.float32).astype(np.float64)
    d = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))  # (N, N) float64
    d.sort(axis=1)
    di = d[:, 1:k].mean(axis=1)  # column 0 is the point itself
    mu, sigma = di.mean(), di.std(ddof=1)
    t = (mu + s * sigma) * r_m * np.linalg.norm(p, axis=1)
    return ~(di < t)


def ref_open3d_ror(xyz, nb_points, radius):
    p = np.asarray(xyz, dtype=np.float64)
    d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    return ~((d2 < radius * radius).sum(axis=1) > nb_points)


def ref_open3d_sor(xyz, nb_neighbors, std_ratio):
    p = np.asarray(xyz, dtype=np.float64)
    d = np.sort(np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)), axis=1)[:, :nb_neighbors]
    avg = d.mean(axis=1)  # Open3D averages the zero self-distance too
    mu, sigma = avg.mean(), avg.std(ddof=1)
    return ~((avg > 0) & (avg < mu + std_ratio * sigma))


# ---- clouds ---------------------------------------------------------------------------------
def lidar_like_cloud(seed, n=1500):
    """A scanned wall (6 rings, 0.2° azimuth step, random drop-outs and range noise) plus
    isolated 'flakes', so both outcomes occur for every filter."""
    rng = np.random.default_rng(seed)
    m = n * 4 // 5
    ncol = int(np.ceil(m / 6 / 0.7))
    az = np.radians(0.2) * np.arange(ncol)  # (C,)
    elev = np.radians(np.linspace(-8, 2, 6))  # (6,)
    A, E = np.meshgrid(az, elev)
    r = 6 + 2 * np.sin(3 * A) + rng.normal(0, 0.03, A.shape) + rng.exponential(0.05, A.shape)
    wall = np.c_[(r * np.cos(E) * np.cos(A)).ravel(), (r * np.cos(E) * np.sin(A)).ravel(), (r * np.sin(E)).ravel()]
    wall = wall[rng.permutation(len(wall))[:m]]  # drop-outs leave some wall points isolated
    flakes = np.c_[rng.uniform(1, 8, n - m), rng.uniform(-1, 4, n - m), rng.uniform(-1, 1, n - m)]
    return np.vstack([wall, flakes]).astype(np.float32)


def boundary_cloud():
    """Points whose neighbours sit exactly at SR = SR_min = 0.25 m (exact in binary).

    Near the origin the dynamic radius is below SR_min, so SR = 0.25 and SR² = 0.0625 exactly;
    triples spaced by exactly 0.25 m have neighbours at d² == SR², which the strict rule must
    not count."""
    pts = []
    for i in range(6):
        base = np.array([0.5 + 0.125 * i, -0.5 + 0.25 * i, 0.25 * (i % 3)])
        pts += [base, base + [0.25, 0, 0], base + [0.5, 0, 0]]  # middle point: 2 at exactly SR
        pts += [base + [0, 2.0, 0], base + [0, 2.0, 0.125]]  # a pair well inside
    return np.array(pts, dtype=np.float32)


def frame(stem="042223", dedup=True):
    if not (DATA / "velodyne" / f"{stem}.bin").exists():
        pytest.skip(f"wads-mini not found at {DATA} (the ../shared/data folder beside the repository)")
    pts = np.fromfile(DATA / "velodyne" / f"{stem}.bin", dtype=np.float32).reshape(-1, 4)  # (N, 4)
    lab = np.fromfile(DATA / "labels" / f"{stem}.label", dtype=np.uint32) & 0xFFFF  # (N,)
    if dedup:
        pts, first = np.unique(pts, axis=0, return_index=True)
        lab = lab[first]
    return Scan(xyz=pts[:, :3], intensity=pts[:, 3], label=(lab == 110).astype(np.int8),
                profile=WADS64, source_id=f"wads/36/{stem}")


def crop(scan, center_xy=(8.0, 0.0), max_points=3500):
    """The ``max_points`` points nearest to ``center_xy`` horizontally: a full-density patch."""
    d = np.hypot(scan.xyz[:, 0] - center_xy[0], scan.xyz[:, 1] - center_xy[1])
    return scan.subset(np.sort(np.argsort(d, kind="stable")[:max_points]))


# ---- DROR -----------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("formula", ["code", "paper"])
def test_dror_equals_bruteforce_on_random_clouds(seed, formula):
    xyz = lidar_like_cloud(seed)
    got = DROR(azimuth_resolution_deg=0.2, radius_formula=formula).predict_snow(Scan(xyz=xyz))
    want = ref_dror(xyz, alpha_deg=0.2, formula=formula)
    assert 0 < want.sum() < len(xyz)  # both outcomes occur, so the comparison means something
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("k_min", [1, 2, 3, 4, 6])
def test_dror_min_neighbors_counts_the_point_itself(k_min):
    xyz = lidar_like_cloud(7)
    got = DROR(azimuth_resolution_deg=0.16, min_neighbors=k_min).predict_snow(Scan(xyz=xyz))
    np.testing.assert_array_equal(got, ref_dror(xyz, k_min=k_min))
    if k_min == 1:
        assert not got.any()  # the point alone satisfies k_min = 1
    # count_self=False needs k_min *other* points: the reference with k_min + 1
    got_ns = DROR(azimuth_resolution_deg=0.16, min_neighbors=k_min, count_self=False).predict_snow(Scan(xyz=xyz))
    np.testing.assert_array_equal(got_ns, ref_dror(xyz, k_min=k_min + 1))


def test_dror_boundary_points_use_the_strict_comparison():
    xyz = boundary_cloud()
    scan = Scan(xyz=xyz)
    f = DROR(azimuth_resolution_deg=0.2, min_search_radius_m=0.25, min_neighbors=2)
    got = f.predict_snow(scan)
    strict = ref_dror(xyz, alpha_deg=0.2, sr_min=0.25, k_min=2)
    inclusive = ref_dror(xyz, alpha_deg=0.2, sr_min=0.25, k_min=2, inclusive=True)
    assert (strict != inclusive).sum() >= 18  # the construction really sits on the threshold
    np.testing.assert_array_equal(got, strict)
    # all SR are the floor here, so every spaced triple is snow and every close pair is kept
    assert got.reshape(6, 5)[:, :3].all() and not got.reshape(6, 5)[:, 3:].any()


def test_dror_equals_bruteforce_on_real_subsample():
    scan = crop(frame())
    for alpha in (0.16, 0.2):
        got = DROR(azimuth_resolution_deg=alpha).predict_snow(scan)
        want = ref_dror(scan.xyz, alpha_deg=alpha)
        assert 0 < want.sum() < len(scan)
        np.testing.assert_array_equal(got, want)


def test_dror_check_values_of_the_official_code():
    scan = frame()
    assert len(scan) == 121_699
    mask = DROR(azimuth_resolution_deg=0.16).predict_snow(scan)
    assert int(mask.sum()) == 9_779
    c = confusion_counts(mask, scan.label)
    assert round(precision(c), 4) == 0.7602 and round(recall(c), 4) == 0.8366
    raw = frame(dedup=False)
    assert len(raw) == 209_297
    assert int(DROR(azimuth_resolution_deg=0.16).predict_snow(raw).sum()) == 9_801
    # the 3-D range variant flips exactly the 29 points the official code's run reports
    m3 = DROR(azimuth_resolution_deg=0.16, range_for_radius="3d").predict_snow(scan)
    assert int((m3 != mask).sum()) == 29


def test_dror_alpha_comes_from_the_sensor_profile():
    scan = crop(frame())
    default = DROR().predict_snow(scan)
    np.testing.assert_array_equal(default, DROR(azimuth_resolution_deg=WADS64.azimuth_resolution_deg).predict_snow(scan))
    other = scan.with_(profile=WADS64.with_(name="coarse", azimuth_resolution_deg=0.4))
    np.testing.assert_array_equal(DROR().predict_snow(other), DROR(azimuth_resolution_deg=0.4).predict_snow(scan))
    with pytest.raises(MissingInputError, match="profile"):
        DROR().predict_snow(scan.with_(profile=None))


def test_dror_radius_formulas():
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-40, 40, (500, 3)).astype(np.float32)
    rxy = np.hypot(xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64))
    a = math.radians(0.2)
    code = dror_search_radius(xyz, 3, 0.2, 0.0, "code").astype(np.float64)
    paper = dror_search_radius(xyz, 3, 0.2, 0.0, "paper").astype(np.float64)
    cubic = dror_search_radius(xyz, 3, 0.2, 0.0, "cubic_2021").astype(np.float64)
    np.testing.assert_allclose(code, 3 * 2 * rxy * math.sin(a), rtol=1e-6)
    np.testing.assert_allclose(paper, 3 * rxy * a, rtol=1e-6)
    np.testing.assert_allclose(cubic, 3 * a * (rxy / 5) ** 3, rtol=1e-5)
    # code radius = 2 sin(a)/a times the paper radius (about twice as large)
    np.testing.assert_allclose(code / paper, 2 * math.sin(a) / a, rtol=1e-6)
    floor = dror_search_radius(xyz, 3, 0.2, 0.5, "paper")
    assert floor.min() >= np.float32(0.5)
    # a smaller radius everywhere can only lose neighbours: paper's snow is a superset of code's
    scan = frame()
    m_code = DROR(radius_formula="code").predict_snow(scan)
    m_paper = DROR(radius_formula="paper").predict_snow(scan)
    assert m_paper.sum() > m_code.sum() and not (m_code & ~m_paper).any()


def test_dror_score_orders_like_the_mask():
    xyz = lidar_like_cloud(5)
    f = DROR(azimuth_resolution_deg=0.2)
    mask, score = f.predict_with_score(Scan(xyz=xyz))
    np.testing.assert_array_equal(mask, f.predict_snow(Scan(xyz=xyz)))
    np.testing.assert_array_equal(score, f.score_snow(Scan(xyz=xyz)))
    assert score.dtype == np.float32
    assert (score[mask] >= np.float32(1 - 1e-6)).all() and (score[~mask] < np.float32(1 + 1e-6)).all()


# ---- DSOR -----------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("k,s,r_m", [(5, 0.01, 0.05), (3, 0.5, 0.08), (8, -0.2, 0.25)])
def test_dsor_equals_bruteforce_on_random_clouds(seed, k, s, r_m):
    xyz = lidar_like_cloud(seed)
    got = DSOR(k=k, std_multiplier=s, range_multiplier=r_m).predict_snow(Scan(xyz=xyz))
    want = ref_dsor(xyz, k, s, r_m)
    assert 0 < want.sum() < len(xyz)
    np.testing.assert_array_equal(got, want)


def test_dsor_equals_bruteforce_on_real_subsample():
    scan = crop(frame())
    got = DSOR().predict_snow(scan)
    want = ref_dsor(scan.xyz)
    assert 0 < want.sum() < len(scan)
    np.testing.assert_array_equal(got, want)


def test_dsor_check_values_of_the_official_code():
    scan = frame()
    mask = DSOR().predict_snow(scan)
    assert int(mask.sum()) == 17_444
    c = confusion_counts(mask, scan.label)
    assert round(precision(c), 4) == 0.5066 and round(recall(c), 4) == 0.9945
    assert int(DSOR().predict_snow(frame(dedup=False)).sum()) == 24_845
    # horizontal range instead of 3-D flips the 106 points the official code's run reports
    assert int((DSOR(range_for_threshold="xy").predict_snow(scan) != mask).sum()) == 106


def test_dsor_strict_inequality_at_equal_distances():
    # Evenly spaced points on a ray: every d_i is 0.5, so sigma = 0 and T_i = 0.5 r_m r_i is
    # exact; with r_m = 1 the point at r = 1 has d_i == T_i and the strict rule must flag it.
    xyz = np.array([[1.0, 0, 0], [1.5, 0, 0], [2.0, 0, 0], [2.5, 0, 0]], dtype=np.float32)
    f = DSOR(k=2, std_multiplier=0.0)
    d, t = f._terms(Scan(xyz=xyz))
    # all nearest-neighbour distances are 0.5, so mu = 0.5, sigma = 0 and T_i = 0.5 r_m r_i
    np.testing.assert_array_equal(d, np.float32(0.5))
    mask = DSOR(k=2, std_multiplier=0.0, range_multiplier=1.0).predict_snow(Scan(xyz=xyz))
    np.testing.assert_array_equal(mask, [True, False, False, False])


def test_dsor_score_is_ratio_to_threshold():
    xyz = lidar_like_cloud(4)
    f = DSOR()
    mask, score = f.predict_with_score(Scan(xyz=xyz))
    assert (score[mask] >= np.float32(1 - 1e-6)).all() and (score[~mask] < np.float32(1 + 1e-6)).all()


# ---- edge cases and parameters -------------------------------------------------------------
@pytest.mark.parametrize("name", ["dror", "dsor"])
def test_edge_cases(name):
    f = filter_registry.create(name, **({"azimuth_resolution_deg": 0.2} if name == "dror" else {}))
    assert f.predict_snow(Scan(xyz=np.zeros((0, 3), np.float32))).shape == (0,)
    # fewer points than neighbours asked for: nobody has enough neighbours -> all snow
    assert f.predict_snow(Scan(xyz=np.array([[1, 2, 3], [1, 2, 3.5]], np.float32))).all()
    # a scan of nothing but duplicates is handled (no crash, defined outcome)
    dup = Scan(xyz=np.tile(np.array([[3.0, 1.0, 0.0]], np.float32), (10, 1)))
    m = f.predict_snow(dup)
    if name == "dror":
        assert not m.any()  # 10 points at distance 0 >= k_min = 3
    else:
        assert m.all()  # d_i = 0 = T_i and 0 < 0 is false, as in dsor.hpp


@pytest.mark.parametrize("name,params", [
    ("dror", {"radius_multiplier": 0}), ("dror", {"min_neighbors": 0}), ("dror", {"min_neighbors": 2.5}),
    ("dror", {"radius_formula": "cubic"}), ("dror", {"azimuth_resolution_deg": -0.2}),
    ("dror", {"min_search_radius_m": float("nan")}), ("dror", {"range_for_radius": "2d"}),
    ("dsor", {"k": 1}), ("dsor", {"range_multiplier": 0.0}), ("dsor", {"std_multiplier": "0.01"}),
    ("ror", {"nb_points": 0}), ("ror", {"radius_m": -1.0}), ("sor", {"nb_neighbors": 1}), ("sor", {"std_ratio": 0}),
])
def test_bad_parameters_raise_one_clear_error(name, params):
    f = filter_registry.create(name, **params)
    with pytest.raises(FilterParamError, match=f"^{name}: " + list(params)[0]):
        f.predict_snow(Scan(xyz=lidar_like_cloud(0, 50), profile=WADS64))


# ---- Open3D references -----------------------------------------------------------------------
@pytest.mark.open3d
@pytest.mark.parametrize("seed", [0, 1])
def test_open3d_ror_sor_match_their_documented_rules(seed):
    pytest.importorskip("open3d")
    xyz = lidar_like_cloud(seed, 800)
    xyz[:20] = boundary_cloud()[:20]  # neighbours exactly at 0.25 m
    scan = Scan(xyz=xyz)
    for nb, r in [(1, 0.25), (2, 0.5), (3, 0.3)]:
        np.testing.assert_array_equal(filter_registry.create("ror", nb_points=nb, radius_m=r).predict_snow(scan),
                                      ref_open3d_ror(xyz, nb, r))
    for k, sr in [(5, 1.0), (10, 0.3), (51, 0.3)]:
        np.testing.assert_array_equal(filter_registry.create("sor", nb_neighbors=k, std_ratio=sr).predict_snow(scan),
                                      ref_open3d_sor(xyz, k, sr))


@pytest.mark.open3d
@pytest.mark.slow
def test_open3d_masks_are_the_complement_of_open3d_indices_on_a_real_frame():
    o3d = pytest.importorskip("open3d")
    scan = frame()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.xyz.astype(np.float64)))
    _, keep_ror = pcd.remove_radius_outlier(nb_points=3, radius=0.08)
    _, keep_sor = pcd.remove_statistical_outlier(nb_neighbors=51, std_ratio=0.3)
    for name, keep in (("ror", keep_ror), ("sor", keep_sor)):
        mask = filter_registry.create(name).predict_snow(scan)
        assert mask.shape == (len(scan),)
        np.testing.assert_array_equal(np.flatnonzero(~mask), np.sort(np.asarray(keep)))
    # ROR with nb_points others = DROR with a constant radius and k_min = nb_points + 1
    const = DROR(radius_multiplier=1e-9, min_search_radius_m=0.25, min_neighbors=4, azimuth_resolution_deg=0.2)
    sub = crop(scan)
    np.testing.assert_array_equal(const.predict_snow(sub), ror_mask(sub, 3, 0.25))


def ror_mask(scan, nb, r):
    return filter_registry.create("ror", nb_points=nb, radius_m=r).predict_snow(scan)


def test_open3d_is_not_imported_by_snowbench():
    import subprocess
    import sys

    code = "import sys, snowbench, snowbench.filters.open3d_ref, snowbench.filters.dror; print('open3d' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


# ---- shared neighbour helpers ---------------------------------------------------------------
def test_knn_and_count_within_match_brute_force():
    from snowbench.filters._neighbors import build_tree, count_within, knn

    xyz = lidar_like_cloud(11, 600)
    d_all = np.sqrt(pairwise_sq_f32(xyz).astype(np.float64))  # (N, N)
    srt = np.sort(d_all, axis=1)
    d, idx = knn(build_tree(xyz), 6, return_index=True)
    assert d.dtype == np.float32 and d.shape == (600, 6)
    np.testing.assert_allclose(d, srt[:, :6], rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(idx[:, 0], np.arange(600))  # the point itself first
    np.testing.assert_allclose(np.linalg.norm(xyz[idx] - xyz[:, None, :], axis=2), d, rtol=1e-5, atol=1e-6)
    # a bound leaves inf beyond it; more neighbours than points -> inf and index -1
    db = knn(xyz, 6, distance_upper_bound=0.1)
    true6 = srt[:, :6]
    inside, outside = true6 < 0.1 - 1e-6, true6 > 0.1 + 1e-6  # away from float ties at the bound
    assert inside.any() and outside.any()
    np.testing.assert_allclose(db[inside], true6[inside], rtol=1e-6, atol=1e-7)
    assert np.isinf(db[outside]).all()
    small, sidx = knn(xyz[:3], 5, return_index=True)
    assert np.isinf(small[:, 3:]).all() and (sidx[:, 3:] == -1).all()
    # exact ball counts, self included, scalar and per-point radii (closed ball, float64)
    d64 = np.sqrt(((xyz[:, None, :].astype(np.float64) - xyz[None, :, :]) ** 2).sum(-1))
    np.testing.assert_array_equal(count_within(xyz, 0.3), (d64 <= 0.3).sum(1))
    radii = np.random.default_rng(0).uniform(0.05, 0.6, len(xyz))
    np.testing.assert_array_equal(count_within(xyz, radii), (d64 <= radii[:, None]).sum(1))
    assert count_within(np.zeros((0, 3), np.float32), 1.0).shape == (0,)
