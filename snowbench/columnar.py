"""Columnar pieces of the run store: the bottom-k score sample, and Parquet files written and
read by DuckDB (no pyarrow needed).

**Score sample.** Every scored point of a thresholdable filter gets a random key, uniform in
[0, 1), from a generator seeded by ``(SCORE_SAMPLE_SEED, crc32(filter_key/scan_id))``; the
sample of a (filter config, dataset) is the :data:`SCORE_SAMPLE_TOTAL` points with the smallest
keys. Keeping the k smallest of i.i.d. uniform keys is a uniform random sample without
replacement of size k (a bottom-k sample: Cohen and Kaplan, "Summarizing data using bottom-k
sketches", PODC 2007). The k smallest of a union are the k smallest of the k smallest of each
part, so a unit holds at most 2k candidates between scans (:func:`bottom_k` whenever it holds
more; :mod:`snowbench.evaluate`), and the store merges the units' samples, in any order, into
the same set of points (:func:`merge_bottom_k`; the store merges in plan order, so the rows come
in the same order too): memory is bounded by k, not by the number of scans, and the sample
depends only on the seed and the scans, not on the executor. Each kept point stands for
``n_scored / n_kept`` points (``weight``), so weighted counts above a threshold estimate the
counts on all scored points.

DuckDB is imported here only inside the functions that need it, so ``import snowbench`` does
not load it.
"""

from __future__ import annotations

import os
import zlib

import numpy as np

__all__ = ["SCORE_SAMPLE_TOTAL", "SCORE_SAMPLE_SEED", "SAMPLE_COLUMNS", "point_keys", "bottom_k", "merge_bottom_k",
           "write_parquet", "read_parquet", "sample_manifest_entry"]

#: Points kept per (filter config, dataset) for PR curves (all of them when fewer are scored).
SCORE_SAMPLE_TOTAL = 200_000
#: Seed of the sample's keys (recorded in the run manifest's ``score_sample`` entry).
SCORE_SAMPLE_SEED = 0

#: Columns of a score sample, with their dtypes.
SAMPLE_COLUMNS = {"score": np.float32, "label": np.int8, "scan_index": np.int32, "key": np.float64}


def sample_manifest_entry() -> dict:
    """What the manifest records about the score sample of a run (``manifest["score_sample"]``)."""
    return {"method": "bottom-k", "total_per_filter_dataset": SCORE_SAMPLE_TOTAL, "seed": SCORE_SAMPLE_SEED,
            "key": "uniform [0, 1) per scored point from numpy default_rng([seed, crc32('<filter_key>/<scan_id>')])"}


def point_keys(filter_key: str, scan_id: str, n: int, seed: int = SCORE_SAMPLE_SEED) -> np.ndarray:
    """(n,) float64 keys of the scored points of one scan, in point order; the same for the
    same (seed, filter key, scan id), whichever process or unit computes them."""
    g = np.random.default_rng([int(seed), zlib.crc32(f"{filter_key}/{scan_id}".encode())])
    return g.random(int(n))


def _empty() -> dict:
    return {k: np.empty(0, dt) for k, dt in SAMPLE_COLUMNS.items()}


def bottom_k(chunks: list[dict], k: int = SCORE_SAMPLE_TOTAL) -> dict:
    """The rows of the concatenated ``chunks`` (dicts of SAMPLE_COLUMNS arrays) with the ``k``
    smallest keys, in the order they come in. Keys are float64 draws, distinct in practice; were
    two equal at the k-th place, which one is kept depends only on the incoming order."""
    chunks = [c for c in chunks if len(c["key"])]
    if not chunks:
        return _empty()
    cat = {name: np.concatenate([np.asarray(c[name], dt) for c in chunks]) for name, dt in SAMPLE_COLUMNS.items()}
    n = len(cat["key"])
    if n <= k:
        return cat
    # the k smallest keys, in the incoming order: every key up to the k-th smallest value ...
    keep = np.flatnonzero(cat["key"] <= np.partition(cat["key"], k - 1)[k - 1])
    if keep.size > k:  # ... unless keys tie at the k-th value: then exactly k of them
        keep = np.sort(np.argpartition(cat["key"], k - 1)[:k])
    return {name: a.take(keep) for name, a in cat.items()}


def merge_bottom_k(samples, k: int = SCORE_SAMPLE_TOTAL) -> dict:
    """Merge an iterable of bottom-k samples one at a time (memory: two samples at most)."""
    out = _empty()
    for s in samples:
        out = bottom_k([out, s], k)
    return out


# ---- Parquet through DuckDB ---------------------------------------------------------------
def _connect():
    import duckdb

    con = duckdb.connect(":memory:")
    con.execute("SET threads TO 1")  # small files; a run's workers use the cores
    return con


def write_parquet(path: str | os.PathLike, frame) -> None:
    """Write the pandas DataFrame ``frame`` to ``path`` as Parquet (callers that need the file
    to appear atomically pass a temporary path: :func:`snowbench.results.atomic_path`)."""
    con = _connect()
    try:
        con.register("frame", frame)
        con.execute(f"COPY frame TO '{_sql_path(path)}' (FORMAT parquet)")
    finally:
        con.close()


def read_parquet(path: str | os.PathLike, query: str = "SELECT * FROM t"):
    """A pandas DataFrame of ``query`` over the Parquet file(s) ``path`` (a glob is fine),
    which the query names ``t``."""
    con = _connect()
    try:
        con.execute(f"CREATE VIEW t AS SELECT * FROM read_parquet('{_sql_path(path)}')")
        return con.execute(query).df()
    finally:
        con.close()


def _sql_path(path) -> str:
    return str(path).replace("'", "''")
