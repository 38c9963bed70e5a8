"""The shared file helpers of the dataset layer."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from snowbench.datasets import _io
from snowbench.datasets._io import apply_label_map, dedup_points, parse_frames, select_frames


def _np_unique(pts):
    u, idx, inv = np.unique(pts, axis=0, return_index=True, return_inverse=True)
    return u, idx, inv.reshape(-1)


def _assert_same_as_np_unique(pts):
    got = dedup_points(pts)
    want = _np_unique(pts)
    for name, g, w in zip(("unique", "raw_index", "raw_inverse"), got, want, strict=True):
        assert g.shape == w.shape and np.array_equal(g, w), name
    # Same bits too: which copy of -0.0 / 0.0 is kept is part of "identical".
    assert np.array_equal(np.signbit(got[0]), np.signbit(want[0]))
    # The index maps are int32 (snowbench.scan.index_dtype) where np.unique gives int64.
    assert got[1].dtype == np.int32 and got[2].dtype == np.int32
    return got


def _float32_values(*values):
    """Elements as exact float32 scalars. A Python float such as 1e-7 is not a float32 value, and
    hypothesis (>= 6.175) refuses an element that changes when stored into the array."""
    return st.sampled_from([np.float32(v) for v in values])


@settings(max_examples=80, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 60), st.integers(1, 5)),
              elements=_float32_values(0.0, -0.0, 1.0, -1.5, 2.25, 255.0, 1e-7)))
def test_dedup_equals_np_unique(pts):
    u, idx, inv = dedup_points(pts)
    ru, ridx, rinv = np.unique(pts, axis=0, return_index=True, return_inverse=True)
    assert np.array_equal(u, ru) and np.array_equal(idx, ridx) and np.array_equal(inv, rinv.reshape(-1))
    assert np.array_equal(u[inv], pts)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 300), st.integers(1, 4)),
              elements=_float32_values(0.0, -0.0, 1.0, -1.0, 3.5, -2.5e-38, 1e-45, -1e-45, 3e38, -3e38,
                                       float("inf"), float("-inf"))))
def test_dedup_rank_key_path_equals_np_unique(pts):
    # float32 with <= 4 columns takes the 64-bit rank-key path: extremes, subnormals (the
    # smallest float32, 1.4e-45), +-inf, +-0.
    _assert_same_as_np_unique(pts)


def test_negative_zero_is_a_duplicate_of_zero_and_first_copy_kept():
    # np.unique compares numbers: -0.0 == 0.0, so these rows are one point; the kept row is the
    # first raw copy, sign bit included. Checked against np.unique, then stated literally.
    a = np.array([[0.0, 1, 2, 3], [-0.0, 1, 2, 3], [5, -0.0, 0, 1], [5, 0.0, -0.0, 1]], np.float32)
    u, idx, inv = _assert_same_as_np_unique(a)
    assert idx.tolist() == [0, 2] and inv.tolist() == [0, 0, 1, 1]
    assert not np.signbit(u[0, 0]) and np.signbit(u[1, 1])
    b = a[[1, 0, 3, 2]]
    u, idx, _ = _assert_same_as_np_unique(b)
    assert np.signbit(u[0, 0]) and not np.signbit(u[1, 1])


def test_dedup_ties_all_duplicates_and_empty():
    rng = np.random.default_rng(3)
    # Many rows share x and y (so the first word ties) and differ only in z or intensity.
    ties = np.column_stack([np.repeat(rng.integers(0, 3, 50), 40), np.zeros(2000), rng.integers(0, 4, 2000),
                            rng.integers(0, 3, 2000)]).astype(np.float32)
    _assert_same_as_np_unique(ties)
    same = np.tile(np.array([[1.5, -2.0, 0.25, 7.0]], np.float32), (1000, 1))
    u, idx, inv = _assert_same_as_np_unique(same)
    assert u.shape == (1, 4) and idx.tolist() == [0] and not inv.any()
    u, idx, inv = dedup_points(np.zeros((0, 4), np.float32))
    assert u.shape == (0, 4) and idx.shape == (0,) and inv.shape == (0,) and idx.dtype == inv.dtype == np.int32


def test_dedup_fallback_dtypes_and_widths_equal_np_unique():
    rng = np.random.default_rng(4)
    base = rng.integers(-3, 3, (500, 5)).astype(np.float64)
    base[::7] = base[1::7][: len(base[::7])]  # duplicates
    base[::11, 0] = -0.0
    _assert_same_as_np_unique(base)                      # float64: lexsort path
    _assert_same_as_np_unique(base.astype(np.float32))   # 5 columns: lexsort path
    _assert_same_as_np_unique(base[:, :4].astype(np.int32))


def test_dedup_rank_keys_falls_back_when_the_key_would_overflow(monkeypatch):
    pts = np.random.default_rng(5).random((3000, 4)).astype(np.float32)
    calls = []
    real = _io._dedup_lexsort
    monkeypatch.setattr(_io, "_dedup_lexsort", lambda p: calls.append(1) or real(p))
    order = _io._dedup_rank_keys(pts)  # 3000^2 ranks << 12 bits fits: no fallback
    assert not calls and np.array_equal(order, real(pts))
    monkeypatch.setattr(_io, "_dense_rank", lambda w: (np.zeros(len(w), np.uint64), 1 << 40))
    _io._dedup_rank_keys(pts)
    assert calls


def test_dedup_word_sort_resorts_first_word_ties_and_gives_up_beyond_its_limit():
    rng = np.random.default_rng(6)
    pts = rng.random((4000, 4)).astype(np.float32)
    pts[1000:1100] = pts[:100]                      # exact duplicates
    pts[2000:2040, :2] = pts[3000:3040, :2]         # equal x, y; z and intensity differ
    pts[2040:2050, :3] = pts[3040:3050, :3]         # equal x, y, z; intensity differs
    pts[3500:3520] = pts[3520:3540] * np.float32(-0.0) + pts[3520:3540]  # -0.0 + x == x: duplicates
    found = _io._dedup_word_sort(pts)
    assert found is not None  # 50 ties on the first word: re-sorted, not handed on
    order, new = found
    ridx = np.unique(pts, axis=0, return_index=True)[1]
    assert np.array_equal(order, np.lexsort(pts.T[::-1])) and np.array_equal(order[new], ridx)
    _assert_same_as_np_unique(pts)
    many = pts.copy()
    many[:, 1] = 0.0
    many[:, 0] = np.round(many[:, 0] * 20)          # 21 values of x: thousands of ties on word 0
    assert _io._dedup_word_sort(many) is None
    _assert_same_as_np_unique(many)                 # the rank keys take over
    for width in (1, 2, 3):                         # one word (1-2 columns) or a half second word
        _assert_same_as_np_unique(np.ascontiguousarray(pts[:, :width]))
        _assert_same_as_np_unique(np.ascontiguousarray(many[:, :width]))


def test_sortable_words_order_equals_the_numbers_order():
    vals = np.array([-np.inf, -3e38, -1.5, -1e-45, -0.0, 0.0, 1e-45, 2.0, 3e38, np.inf], np.float32)
    pts = np.stack(np.meshgrid(vals, vals[::-1], indexing="ij"), axis=-1).reshape(-1, 2)
    (w,) = _io._sortable_words(pts)
    rank = np.searchsorted(vals, pts, side="left")  # -0.0 and 0.0 both at the index of -0.0
    want = rank[:, 0] * len(vals) + rank[:, 1]
    assert np.array_equal(np.argsort(w, kind="stable"), np.argsort(want, kind="stable"))
    assert w[4 * len(vals)] == w[5 * len(vals)]  # -0.0 and 0.0 in column 0: equal keys


def test_dedup_rejects_nan():
    with pytest.raises(ValueError, match="NaN"):
        dedup_points(np.array([[0, 1, np.nan, 2]], np.float32))


def test_index_dtype_is_int32_while_every_index_fits():
    from snowbench.scan import index_dtype

    top = int(np.iinfo(np.int32).max)  # the largest index an int32 holds; n points have indices 0..n-1
    assert index_dtype(0) == index_dtype(1) == index_dtype(top + 1) == np.int32
    assert index_dtype(top + 2) == np.int64


@pytest.mark.slow
def test_dedup_equals_np_unique_on_real_frames(wads_root, cadc_root):
    from snowbench.datasets._io import read_bin

    files = sorted(wads_root.glob("sequences/*/velodyne/*.bin")) + sorted(cadc_root.rglob("*.bin"))
    assert len(files) == 19
    n_dup = 0
    for f in files:
        raw = read_bin(f)
        u, _, _ = _assert_same_as_np_unique(raw)
        n_dup += raw.shape[0] - u.shape[0]
    assert n_dup > 0  # the WADS frames hold dual-return copies


def test_label_map_default_and_mask():
    sem = np.array([0, 110, 111, 40, 110, 9999], np.uint32)
    cfg = {"learning_map": {110: 1, 111: 0, 0: -1}, "learning_map_default": 0}
    assert apply_label_map(sem, cfg).tolist() == [-1, 1, 0, 0, 1, 0]


def _label_map_by_dict(sem, cfg):
    lm = {int(k): int(v) for k, v in cfg["learning_map"].items()}
    return np.array([lm.get(int(i), cfg.get("learning_map_default", 0)) for i in sem], np.int8)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.uint32, np.int64])
def test_label_map_lookup_table_equals_a_dict_lookup(dtype):
    rng = np.random.default_rng(7)
    top = 255 if dtype == np.uint8 else 70000 if dtype != np.uint16 else 65535
    sem = rng.integers(0, top, 5000).astype(dtype)
    sem[:50] = 110
    cfg = {"learning_map": {110: 1, 111: 0, 0: -1, 200: -1, 65535: 1, 70000: 1, -3: 1}, "learning_map_default": 0}
    got = apply_label_map(sem, cfg)
    assert got.dtype == np.int8 and np.array_equal(got, _label_map_by_dict(sem, cfg))
    assert apply_label_map(sem[:0], cfg).shape == (0,) and apply_label_map(sem[:0], cfg).dtype == np.int8


def test_frame_parsing():
    items = [("36", "042223"), ("36", "042224"), ("37", "042223"), ("37", "x1")]
    assert parse_frames(None) is None
    assert select_frames(items, "042223", "r") == [("36", "042223"), ("37", "042223")]
    assert select_frames(items, "37/42223", "r") == [("37", "042223")]
    assert select_frames(items, ["042224", "x1"], "r") == [("36", "042224"), ("37", "x1")]
    assert select_frames(items, "42223:42224", "r") == items[:3]
