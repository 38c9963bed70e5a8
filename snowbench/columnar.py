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

import contextlib
import functools
import os
import threading
import zlib

import numpy as np

__all__ = ["SCORE_SAMPLE_TOTAL", "SCORE_SAMPLE_SEED", "SAMPLE_COLUMNS", "point_keys", "bottom_k", "merge_bottom_k",
           "write_parquet", "read_parquet", "sample_manifest_entry", "typed_frame", "copy_parquet", "parquet_schema",
           "iter_chunks", "pandas_like_csv"]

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


def point_keys(filter_key: str, scan_id: str, n: int, seed: int = SCORE_SAMPLE_SEED,
               out: np.ndarray | None = None) -> np.ndarray:
    """(n,) float64 keys of the scored points of one scan, in point order; the same for the
    same (seed, filter key, scan id), whichever process or unit computes them. ``out``: a
    float64 array of at least n elements to write them into (its first n are returned)."""
    g = np.random.default_rng([int(seed), zlib.crc32(f"{filter_key}/{scan_id}".encode())])
    if out is None:
        return g.random(int(n))
    return g.random(out=out[:int(n)])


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
_DB: tuple | None = None  # (pid, in-memory DuckDB database) of this process
_DB_LOCK = threading.Lock()


def _connect():
    """A new cursor (its own connection: temp views and registered frames are its own) on this
    process's in-memory DuckDB database. Opening a database costs ~30 ms on the 2-core
    development machine, a cursor ~5 ms, and the coordinator writes two Parquet files per unit."""
    global _DB
    with _DB_LOCK:
        if _DB is None or _DB[0] != os.getpid():
            with duckdb_memory(loading=True):
                _fewer_malloc_arenas_under_a_limit()
                import duckdb

                db = duckdb.connect(":memory:", config={"threads": 1})  # small files; a run's workers use the cores
            _DB = (os.getpid(), db)
        return _DB[1].cursor()


def _fewer_malloc_arenas_under_a_limit() -> None:
    """Under an address-space limit (``ulimit -v``), one glibc malloc arena for the threads
    started from here on. DuckDB starts its own threads when a database opens, and each new
    thread's arena reserves 64 MB of address space: 873 MB of virtual size after opening one,
    against 350 MB with one arena (numpy and pandas loaded; measured on Linux x86-64)."""
    from snowbench.executors.local import address_space_limit

    if address_space_limit() is None:
        return
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(-8, 1)  # M_ARENA_MAX = -8 in glibc's malloc.h
    except (OSError, AttributeError):  # not glibc: nothing to do
        pass


@contextlib.contextmanager
def duckdb_memory(loading: bool = False):
    """DuckDB's own out-of-memory error, and (``loading``: around the import and the opening of
    a database) its library failing to load under an address-space limit, as
    :class:`MemoryError` (the CLI says "out of memory" and exits 1): the environment, not a bug."""
    try:
        yield
    except (ImportError, OSError) as exc:
        from snowbench.executors.local import address_space_limit

        limit = address_space_limit()
        if not loading or limit is None:
            raise
        raise MemoryError(f"DuckDB could not be loaded under the address-space limit of {limit // 1024} KiB "
                          f"(ulimit -v): {exc}") from exc
    except Exception as exc:
        if type(exc).__name__ != "OutOfMemoryException":  # duckdb.OutOfMemoryException
            raise
        raise MemoryError(f"DuckDB: {str(exc).splitlines()[0]}") from exc


def _memory_errors(fn):
    """:func:`duckdb_memory` around a whole helper."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with duckdb_memory():
            return fn(*args, **kwargs)
    return wrapper


@_memory_errors
def write_parquet(path: str | os.PathLike, frame) -> None:
    """Write the pandas DataFrame ``frame`` to ``path`` as Parquet (callers that need the file
    to appear atomically pass a temporary path: :func:`snowbench.results.atomic_path`)."""
    con = _connect()
    try:
        con.register("frame", frame)
        con.execute(f"COPY frame TO '{_sql_path(path)}' (FORMAT parquet)")
    finally:
        con.close()


@_memory_errors
def read_parquet(path: str | os.PathLike, query: str = "SELECT * FROM t"):
    """A pandas DataFrame of ``query`` over the Parquet file(s) ``path`` (a glob is fine),
    which the query names ``t``."""
    con = _connect()
    try:
        con.execute(f"CREATE TEMP VIEW t AS SELECT * FROM read_parquet('{_sql_path(path)}')")
        return con.execute(query).df()
    finally:
        con.close()


def _sql_path(path) -> str:
    return str(path).replace("'", "''")


# ---- records and range bins as Parquet -----------------------------------------------------
#: Rows fetched at a time when a Parquet table is streamed (CSV writing, summaries).
CHUNK_ROWS = 8192


def typed_frame(rows: list[dict], columns: list[str] | None, int_columns, str_columns, float_columns=()):
    """A pandas DataFrame of the row dicts ``rows`` with stable column types, whatever the rows
    hold: ``int_columns`` as nullable Int64 when their values are whole numbers (float64
    otherwise), ``str_columns`` as nullable strings (an all-empty column is still a string
    column), ``float_columns`` as float64 (empty: NaN), the rest as pandas infers them. ``columns``: the columns, in order (None: the
    rows' keys in order of first appearance)."""
    import pandas as pd

    df = pd.DataFrame(rows, columns=columns)
    for c in df.columns:
        if c in int_columns:
            col = pd.to_numeric(df[c], errors="coerce")
            vals = col.dropna()
            df[c] = col.astype("Int64") if (vals == vals.round()).all() else col.astype("float64")
        elif c in float_columns:
            df[c] = pd.to_numeric(df[c], errors="coerce").astype("float64")
        elif c in str_columns:
            df[c] = df[c].map(lambda v: None if v is None or (isinstance(v, float) and v != v) else str(v)).astype("string")
    return df


@_memory_errors
def copy_parquet(paths: list, out: str | os.PathLike, *, columns: list[str] | None = None, order_by: str | None = None) -> None:
    """Write the rows of the Parquet files ``paths`` to ``out`` with one DuckDB ``COPY`` (a
    streaming query: the rows are not gathered in Python). Columns matched by name (a column
    missing from a file is NULL there; types promoted, BIGINT and DOUBLE to DOUBLE), in order
    of first appearance unless ``columns`` names them. Rows in the order of ``paths``, then of
    the rows in each file, unless ``order_by`` (an SQL ORDER BY list) says otherwise; ties of
    ``order_by`` keep that order too."""
    con = _connect()
    try:
        files = ", ".join(f"'{_sql_path(p)}'" for p in paths)
        con.execute("CREATE TEMP TABLE file_order (filename VARCHAR, pos INTEGER)")
        con.executemany("INSERT INTO file_order VALUES (?, ?)", [(str(p), i) for i, p in enumerate(paths)])
        cols = ", ".join(f'"{c}"' for c in columns) if columns else "* EXCLUDE (filename, file_row_number, pos)"
        order = f"{order_by}, " if order_by else ""
        con.execute(f"COPY (SELECT {cols} FROM read_parquet([{files}], union_by_name = true, filename = true, "
                    f"file_row_number = true) JOIN file_order USING (filename) "
                    f"ORDER BY {order}pos, file_row_number) TO '{_sql_path(out)}' (FORMAT parquet)")
        n_in = con.execute(f"SELECT count(*) FROM read_parquet([{files}], union_by_name = true)").fetchone()[0]
        n_out = con.execute(f"SELECT count(*) FROM read_parquet('{_sql_path(out)}')").fetchone()[0]
        if n_in != n_out:  # a file name DuckDB spelled differently would drop its rows from the join
            raise RuntimeError(f"copying {len(paths)} Parquet files to {out} kept {n_out} of {n_in} rows")
    finally:
        con.close()


@_memory_errors
def parquet_schema(path: str | os.PathLike) -> dict:
    """{column: (DuckDB type, has NULLs)} of the Parquet file ``path`` (one streaming pass)."""
    con = _connect()
    try:
        rel = con.sql(f"SELECT * FROM read_parquet('{_sql_path(path)}')")
        names, types = rel.columns, [str(t) for t in rel.types]
        if not names:
            return {}
        nulls = con.execute("SELECT " + ", ".join(f'count(*) - count("{c}")' for c in names) +
                            f" FROM read_parquet('{_sql_path(path)}')").fetchone()
        return {c: (t, bool(n)) for c, t, n in zip(names, types, nulls, strict=True)}
    finally:
        con.close()


def iter_chunks(path: str | os.PathLike, query: str = "SELECT * FROM t", rows: int | None = None):
    """pandas DataFrames of about ``rows`` rows each (default :data:`CHUNK_ROWS`; DuckDB returns
    whole vectors of 2,048 rows), together the result of ``query`` over
    the Parquet file ``path`` (named ``t``; ``t_rows`` is the same with a ``file_row_number``
    column, the row's place in the file), fetched one batch at a time. Column types are those
    of the whole file (:func:`pandas_like_csv`), not of each batch, so every batch of a column
    is formatted alike."""
    with duckdb_memory():
        yield from _iter_chunks(path, query, rows)


def _iter_chunks(path, query: str, rows: int | None):
    schema = parquet_schema(path)
    con = _connect()
    try:
        con.execute(f"CREATE TEMP VIEW t AS SELECT * FROM read_parquet('{_sql_path(path)}')")
        con.execute(f"CREATE TEMP VIEW t_rows AS SELECT * FROM read_parquet('{_sql_path(path)}', file_row_number = true)")
        cur = con.execute(query)
        while True:
            chunk = cur.fetch_df_chunk(max(1, (rows or CHUNK_ROWS) // 2048))
            if not len(chunk):
                break
            yield _numeric_like_whole(chunk, schema)
    finally:
        con.close()


def _numeric_like_whole(df, schema: dict):
    """Integer columns as pandas reads them from a CSV of the whole file: int64 when the file's
    column has no NULL, float64 (NaN) otherwise; NULL strings as None."""
    for c in df.columns:
        typ, has_null = schema.get(c, ("", False))
        if typ in ("BIGINT", "INTEGER", "SMALLINT", "TINYINT", "HUGEINT", "UBIGINT", "UINTEGER"):
            df[c] = df[c].astype("float64") if has_null else df[c].astype("int64")
        elif df[c].dtype != object and typ == "VARCHAR":
            df[c] = df[c].astype(object)
    return df


def pandas_like_csv(df, str_columns=()):
    """``df`` (a Parquet table read by :func:`iter_chunks`) with the column types and values
    that ``pandas.read_csv`` gives for the CSV of the same table, read with
    ``dtype={c: str for c in str_columns}``: the ``str_columns`` as strings with NaN where
    empty; every other text column inferred as read_csv infers it (all digits: int64, and
    so on). Both by pandas' own CSV parser, on one CSV text of all the text columns (one per
    column took 3.5 times as long for a run's 60 records); the numeric columns are taken from
    the Parquet file as they are."""
    import io

    import pandas as pd

    text = [c for c in df.columns if df[c].dtype == object]
    if text:
        back = pd.read_csv(io.StringIO(df[text].to_csv(index=False)), dtype={c: str for c in text if c in str_columns})
        for c in text:
            df[c] = back[c].set_axis(df.index)
    return df
