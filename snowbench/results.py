"""The results store: run directories, atomic writes, provenance, and derived tables.

Layout of ``results/runs/<run-id>/`` (raw per-scan outcomes are stored; every table is
derived from them, as in ann-benchmarks)::

    manifest.json        provenance: git, versions, machine, threads, filters, datasets, seed
    records.parquet      one row per (filter config, dataset, scan): confusion counts, latency
    records.csv          the same table as CSV (runs of older versions: this file only)
    range_bins.*         the same counts split by 3-D range bin (Parquet and CSV)
    summary.csv          pooled and per-frame metrics, ms and Hz (derived from the records)
    arrays/...           xyz/label of the first K scans and each filter's mask/score on them
    scores/...           a bottom-k sample of per-point scores and labels per thresholdable filter
                         and dataset, as Parquet (PR curves; snowbench.columnar)
    parts/...            per-work-unit results written as units finish (resume; snowbench.store)

Every file is written atomically (temporary file in the same folder, then ``os.replace``), so
an interrupted run never leaves a half-written file, and finished work units are kept.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from snowbench import metrics as M
from snowbench.errors import InputError, SnowbenchError

__all__ = [
    "RANGE_BINS",
    "RECORD_COLUMNS",
    "RunResult",
    "atomic_write_text",
    "atomic_write_bytes",
    "atomic_save_npz",
    "atomic_path",
    "check_writable",
    "RunLock",
    "RunLockedError",
    "RunLockLostError",
    "load_run",
    "summarize",
    "summarize_parquet",
    "summarize_parquet_once",
    "in_sample_columns",
    "DEFAULT_RUNS_DIR",
]

DEFAULT_RUNS_DIR = Path("results/runs")

# 3-D range bins (metres) used by per-range tables and plots.
RANGE_BINS = ((0.0, 5.0, "0-5"), (5.0, 10.0, "5-10"), (10.0, 20.0, "10-20"), (20.0, 40.0, "20-40"),
              (40.0, math.inf, "40+"))

RECORD_COLUMNS = [
    "run_id", "filter_key", "filter", "params_hash", "dataset_key", "dataset", "scan_index", "scan_id",
    "sequence", "n_points", "n_pred_snow", "n_label_snow", "tp", "fp", "fn", "tn", "ignored",
    "latency_ms", "device", "status", "error",
    # where the scan ran: per-scan latency is comparable only between rows of one machine_id
    "host", "machine_id", "worker",
]
COUNT_COLUMNS = ["tp", "fp", "fn", "tn", "ignored"]
# Whole-number columns of records.csv: written as integers (empty where a scan failed).
INT_RECORD_COLUMNS = ["scan_index", "n_points", "n_pred_snow", "n_label_snow", *COUNT_COLUMNS]


#: Columns of records.csv read as strings (``RunResult.records``); text columns of the Parquet file.
STR_READ_COLUMNS = ("scan_id", "sequence", "error")
STR_RECORD_COLUMNS = ["run_id", "filter_key", "filter", "params_hash", "dataset_key", "dataset", "scan_id", "sequence",
                      "device", "status", "error", "host", "machine_id", "worker"]


def records_csv_text(df, header: bool = True) -> str:
    """``records.csv`` of the records ``df``: the columns of ``INT_RECORD_COLUMNS`` as whole
    numbers (``6128``, not pandas' ``6128.0`` for a column with an empty cell of a failed scan).
    A whole-number column is written the same whether the table comes whole or in batches
    (``header=False`` for every batch after the first), which is how the store writes it."""
    import pandas as pd

    out = df.copy()
    for c in INT_RECORD_COLUMNS:
        if c not in out:
            continue
        col = pd.to_numeric(out[c], errors="coerce")
        vals = col.dropna()
        # only a column of whole numbers (and empty cells); anything else is written as it is
        if len(vals) == out[c].notna().sum() and (vals == vals.round()).all():
            out[c] = col.astype("Int64")
    return out.to_csv(index=False, header=header)


# ---- atomic writes ------------------------------------------------------------------------
def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, durable: bool = True):
    """Yield a temporary path next to ``path``; on success it is fsynced and renamed onto
    ``path``, so readers see the old file or the whole new one (never a half-written file,
    also on a full disk). On any error the temporary file is removed and ``path`` is untouched.
    ``durable=False`` skips the fsync (the rename is still atomic for other processes; after an
    operating-system crash the file may be empty): for files that a later step checks or syncs,
    such as a run's parts (:mod:`snowbench.store`).

    For writers that want a file name (``savefig``, ``torch.save``, ``ndarray.tofile``)::

        with atomic_path(out) as tmp:
            fig.savefig(tmp, format="png")
    """
    path = Path(path)
    _make_parent(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; use the user's umask
        if durable:
            fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def fsync_file(path: str | os.PathLike) -> None:
    """Flush ``path``'s data to the disk."""
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _make_parent(path: Path) -> None:
    """Create ``path``'s folder; a regular file on the way is NotADirectoryError naming it
    (clearer than mkdir's "File exists")."""
    for parent in (path.parent, *path.parent.parents):
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, "Not a directory", str(parent))
            break
    path.parent.mkdir(parents=True, exist_ok=True)


def check_writable(path: str | os.PathLike, what: str = "output") -> None:
    """Raise OSError naming ``path`` unless a file can be written there (its folder is made if
    needed). For commands that compute for a long time before they write, so that an
    unwritable ``--out`` fails at once rather than after the work."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, f"{what} is a directory, not a file path", str(path))
    _make_parent(path)
    with tempfile.TemporaryFile(dir=path.parent):  # can a file be created there?
        pass


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, durable: bool = True) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one
    (``durable``: see :func:`atomic_path`)."""
    with atomic_path(path, durable=durable) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


class RunLockedError(SnowbenchError, RuntimeError):
    """Another process writes this run directory."""


class RunLockLostError(RunLockedError):
    """The run directory this process locked was removed or replaced while it ran."""


class RunLock:
    """An OS-level exclusive lock on a run directory, held for the life of a run.

    POSIX: ``fcntl.flock`` on an open file descriptor of the run directory itself, so deleting
    any file inside the run (``.lock`` included) cannot let a second writer in. ``<run>/.lock``
    is flocked as well, as earlier versions did, so that they and this one exclude each other.
    :meth:`check` (called before every write of the run store) refuses to go on once the path
    names another directory than the one locked (removed, or replaced by a new one). Windows:
    ``msvcrt.locking`` on ``<run>/.lock``. The kernel drops the locks when the holder exits,
    also on ``kill -9``, so a stale lock never blocks a resume. ``<run>/.lock`` holds the
    holder's pid and start time, for the error message.
    """

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.dir = Path(run_dir)
        self.path = self.dir / ".lock"
        self._fh = None
        self._fd: int | None = None
        self._ident: tuple[int, int] | None = None

    def _refused(self) -> RunLockedError:
        try:
            holder = self.path.read_text().strip() or "unknown pid"
        except OSError:
            holder = "unknown pid"
        return RunLockedError(
            f"run directory {self.dir} is being written by another snowbench process "
            f"({holder}); wait for it to finish, or choose another --out")

    def acquire(self) -> RunLock:
        self.dir.mkdir(parents=True, exist_ok=True)
        if os.name == "nt":  # pragma: no cover - exercised on Windows only
            import msvcrt

            fh = open(self.path, "a+")
            try:
                fh.seek(0)
                msvcrt.locking(fh.fileno(), msvcrt.LK_NBLCK, 1)
            except OSError:
                fh.close()
                raise self._refused() from None
            self._fh = fh
        else:
            import fcntl

            fd = os.open(self.dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise self._refused() from None
            self._fd = fd
            st = os.fstat(fd)
            self._ident = (st.st_dev, st.st_ino)
            # <run>/.lock too, the only lock of earlier snowbench versions: a writer of such a
            # version still at work in this directory is refused (and refuses this one).
            fh = open(self.path, "a+")
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                self.release()
                raise self._refused() from None
            self._fh = fh
        self.check()
        self._fh.seek(0)
        self._fh.truncate()
        self._fh.write(f"pid {os.getpid()} since {time.strftime('%Y-%m-%dT%H:%M:%S%z')}\n")
        self._fh.flush()
        return self

    def check(self) -> None:
        """RunLockLostError unless the run's path still names the directory this lock holds."""
        if self._ident is None:
            return
        try:
            st = os.stat(self.dir)
            same = (st.st_dev, st.st_ino) == self._ident
        except OSError:
            same = False
        if not same:
            raise RunLockLostError(
                f"run directory {self.dir} was removed or replaced while this run was writing it; "
                "this run stopped without writing its final state there")

    def release(self) -> None:
        if self._fh is not None:
            self._fh.close()  # closing drops the lock
            self._fh = None
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        self._ident = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def atomic_write_text(path: str | os.PathLike, text: str, *, durable: bool = True) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), durable=durable)


def atomic_save_npz(path: str | os.PathLike, *, durable: bool = True, **arrays) -> int:
    """An ``.npz`` of ``arrays``, written atomically and uncompressed: compressing masks and
    scores cost a run about as much as some filters (issue 16), and ``np.load`` reads either.
    Returns the file's size in bytes."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    atomic_write_bytes(path, data, durable=durable)
    return len(data)


def write_json(path, obj, *, durable: bool = True) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n", durable=durable)


def _json_default(o):
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return repr(o)


# ---- derived tables -----------------------------------------------------------------------
def _counts_rows(df) -> list[M.Counts]:
    return [M.Counts(*(int(v) for v in row)) for row in df[COUNT_COLUMNS].to_numpy()]


def _is_f(m: str) -> bool:
    return m.startswith("f") and m[1:].replace(".", "", 1).isdigit()


def _mean_col(m: str) -> str:
    """Column of the per-frame mean of metric ``m``: ``mean_f1`` for F-scores (kept apart from
    ``f1_of_means``), ``precision_mean`` etc. otherwise."""
    return f"mean_{m}" if _is_f(m) else f"{m}_mean"


def summarize(records, metrics=None, zero_division="nan", in_sample: dict | None = None):
    """Summary table (one row per filter config × dataset) derived from per-scan records.

    Per metric m: ``m_pooled`` (one confusion matrix), the per-frame mean (``precision_mean``,
    ``recall_mean``, ``iou_mean``...; for F-scores ``mean_f1``, the mean of per-frame F1),
    ``m_std`` and ``m_n_defined``; for F-scores also ``f1_of_means`` (F from the mean P and
    mean R, the seed paper's per-frame table; :func:`snowbench.metrics.f_of_means`).
    Label metrics are NaN ("unavailable") for unlabelled datasets, never 0. ``ms_median`` and
    ``hz`` come from the per-scan latencies (Hz = 1000 / median ms). With ``in_sample`` (a run
    manifest's entry) the rows get ``in_sample_marker``, ``in_sample_scans``,
    ``in_sample_kind`` and ``in_sample_detail`` (:mod:`snowbench.seen`). ``metrics`` defaults
    to every metric of the table (:func:`snowbench.metrics.default_metrics`).
    """
    import pandas as pd

    metrics = M.default_metrics() if metrics is None else tuple(metrics)
    ok = records[records["status"] == "ok"] if "status" in records else records
    rows = [_summary_row(fkey, dkey, g, metrics, zero_division, in_sample)
            for (fkey, dkey), g in ok.groupby(["filter_key", "dataset_key"], sort=False)]
    return pd.DataFrame(rows)


def summarize_parquet(path, metrics=None, zero_division="nan", in_sample: dict | None = None):
    """:func:`summarize` of the records in the Parquet file ``path`` (a run's
    ``records.parquet``), streamed: DuckDB returns the ``ok`` rows ordered by (filter config,
    dataset), in batches (:func:`snowbench.columnar.iter_chunks`), and each group's row is
    computed as soon as its last record has come, by the same code as :func:`summarize` on the
    same values, in the same order. Memory holds one batch and one group (a filter config's
    scans of one dataset), not the run. Groups come in the order of their first ``ok`` record in
    the file, and a group's records in file order, as in :func:`summarize`."""
    import pandas as pd

    from snowbench.columnar import iter_chunks

    metrics = M.default_metrics() if metrics is None else tuple(metrics)
    query = ("SELECT * EXCLUDE (file_row_number, first_) FROM (SELECT *, min(file_row_number) OVER "
             "(PARTITION BY filter_key, dataset_key) AS first_ FROM t_rows WHERE status = 'ok') ORDER BY first_, file_row_number")
    rows, pending = [], None
    for chunk in iter_chunks(path, query):
        if pending is not None:
            chunk = pd.concat([pending, chunk], ignore_index=True)
        key = chunk["filter_key"].astype(str) + "\0" + chunk["dataset_key"].astype(str)
        last = key.iloc[-1]
        done, pending = chunk[key != last], chunk[key == last]
        for (fkey, dkey), g in done.groupby(["filter_key", "dataset_key"], sort=False):
            rows.append(_summary_row(fkey, dkey, g, metrics, zero_division, in_sample))
    if pending is not None and len(pending):
        fkey, dkey = pending["filter_key"].iloc[0], pending["dataset_key"].iloc[0]
        rows.append(_summary_row(fkey, dkey, pending, metrics, zero_division, in_sample))
    return pd.DataFrame(rows)


_SUMMARY_MEMO: dict = {}  # (file identity, arguments) -> summary DataFrame (summarize_parquet_once)
_SUMMARY_MEMO_SIZE = 8


def summarize_parquet_once(path, metrics=None, zero_division="nan", in_sample: dict | None = None):
    """:func:`summarize_parquet`, computed once per process for the same file and arguments:
    a finished run's summary is written by ``RunStore.finalize`` and then read again by the
    history and by the CLI's tables. The file is identified by its resolved path, inode,
    modification time and size (every write of ``records.parquet`` replaces the file), so a
    rewritten file is summarised again. Returns a copy (callers may change it)."""
    metrics = M.default_metrics() if metrics is None else tuple(metrics)
    st = os.stat(path)
    key = (str(Path(path).resolve()), st.st_ino, st.st_mtime_ns, st.st_size, metrics, str(zero_division),
           json.dumps(in_sample, sort_keys=True, default=str))
    summary = _SUMMARY_MEMO.get(key)
    if summary is None:
        summary = summarize_parquet(path, metrics, zero_division, in_sample=in_sample)
        while len(_SUMMARY_MEMO) >= _SUMMARY_MEMO_SIZE:
            _SUMMARY_MEMO.pop(next(iter(_SUMMARY_MEMO)))
        _SUMMARY_MEMO[key] = summary
    return summary.copy()


def _label_columns(row: dict, g, metrics, zero_division) -> None:
    if row["labelled"]:
        counts = _counts_rows(g)
        pool = M.pooled(counts, metrics, zero_division)
        frame = M.per_frame(counts, metrics, zero_division)
        for m in metrics:
            row[f"{m}_pooled"] = pool[m]
            row[_mean_col(m)] = frame[m]["mean"]
            row[f"{m}_std"] = frame[m]["std"]
            row[f"{m}_n_defined"] = frame[m]["n_defined"]
        for m in metrics:
            if _is_f(m):
                row[f"{m}_of_means"] = M.f_of_means(frame["precision"]["mean"], frame["recall"]["mean"], float(m[1:])) \
                    if "precision" in frame and "recall" in frame else math.nan
    else:
        for m in metrics:
            row[f"{m}_pooled"] = row[_mean_col(m)] = row[f"{m}_std"] = math.nan
            row[f"{m}_n_defined"] = 0
            if _is_f(m):
                row[f"{m}_of_means"] = math.nan


def _summary_row(fkey, dkey, g, metrics, zero_division, in_sample) -> dict:
    """The summary row of the ok records ``g`` of one (filter config, dataset)."""
    row = {
        "filter_key": fkey, "filter": g["filter"].iloc[0], "dataset_key": dkey, "dataset": g["dataset"].iloc[0],
        "n_scans": int(len(g)), "labelled": bool(g["tp"].notna().all()) and len(g) > 0,
        "n_points": int(g["n_points"].sum()),
        "removed_fraction": M.removed_fraction(g["n_pred_snow"].sum(), g["n_points"].sum()),
    }
    _label_columns(row, g, metrics, zero_division)
    lat = g["latency_ms"].to_numpy(dtype=float)
    lat = lat[np.isfinite(lat)]
    row["ms_median"] = float(np.median(lat)) if lat.size else math.nan
    row["ms_p95"] = float(np.percentile(lat, 95)) if lat.size else math.nan
    row["hz"] = 1000.0 / row["ms_median"] if lat.size and row["ms_median"] > 0 else math.nan
    # where the timed scans ran (records of runs before these columns existed: unknown)
    ids = sorted(g["machine_id"].dropna().astype(str).unique()) if "machine_id" in g else []
    row["machine_ids"] = ",".join(ids)
    row["n_machines"] = len(ids)
    if in_sample is not None:
        row.update(in_sample_columns(in_sample, fkey, dkey))
    return row


def in_sample_columns(in_sample: dict, filter_key: str, dataset_key: str) -> dict:
    """CSV columns of a manifest's ``in_sample[filter_key][dataset_key]`` (empty when absent)."""
    e = ((in_sample or {}).get(filter_key) or {}).get(dataset_key) or {}
    return {"in_sample_marker": e.get("marker", "") or "", "in_sample_scans": int(e.get("n_overlap", 0) or 0),
            "in_sample_kind": "; ".join(e.get("kinds", []) or []), "in_sample_detail": e.get("detail", "") or ""}


# ---- reading runs --------------------------------------------------------------------------
@dataclass
class RunResult:
    """A stored run, read back from its directory."""

    path: Path
    manifest: dict = field(default_factory=dict)

    @property
    def run_id(self) -> str:
        return self.manifest.get("run_id", self.path.name)

    @property
    def records(self):
        """One row per (filter config, dataset, scan): ``records.parquet`` when the run has it,
        else ``records.csv`` (runs of older versions). The same DataFrame either way: the
        Parquet table gets the column types ``pandas.read_csv`` gives the CSV
        (:func:`snowbench.columnar.pandas_like_csv`)."""
        import pandas as pd

        pq = self.path / "records.parquet"
        if pq.exists():
            return self._parquet_like_csv(pq, STR_READ_COLUMNS)
        p = self.path / "records.csv"
        if not p.exists():
            raise FileNotFoundError(f"run {self.path}: records.csv is missing (run incomplete? try `snowbench run --resume {self.path}`)")
        return pd.read_csv(p, dtype=dict.fromkeys(STR_READ_COLUMNS, str), keep_default_na=True)

    @property
    def range_bins(self):
        """The range-bin table: ``range_bins.parquet``, else ``range_bins.csv``, else empty."""
        import pandas as pd

        pq = self.path / "range_bins.parquet"
        if pq.exists():
            return self._parquet_like_csv(pq, ())
        p = self.path / "range_bins.csv"
        return pd.read_csv(p) if p.exists() else pd.DataFrame()

    @staticmethod
    def _parquet_like_csv(path: Path, str_columns):
        import pandas as pd

        from snowbench.columnar import iter_chunks, pandas_like_csv

        chunks = list(iter_chunks(path))
        df = pd.concat(chunks, ignore_index=True) if len(chunks) > 1 else (chunks[0] if chunks else None)
        if df is None:
            from snowbench.columnar import parquet_schema

            df = pd.DataFrame(columns=list(parquet_schema(path)))
        return pandas_like_csv(df, str_columns)

    def summary(self, metrics=None, zero_division="nan"):
        """:func:`summarize` of the records, with the manifest's in-sample columns; streamed from
        ``records.parquet`` when the run has it (:func:`summarize_parquet`, once per process
        for the same file: :func:`summarize_parquet_once`)."""
        in_sample = self.manifest.get("in_sample", {})
        pq = self.path / "records.parquet"
        if pq.exists():
            return summarize_parquet_once(pq, metrics, zero_division, in_sample=in_sample)
        return summarize(self.records, metrics, zero_division, in_sample=in_sample)

    def arrays(self, dataset_key: str, scan_index: int) -> dict:
        p = self.path / "arrays" / dataset_key / f"{int(scan_index)}.npz"
        with np.load(p) as z:
            return {k: z[k] for k in z.files}

    def mask(self, dataset_key: str, filter_key: str, scan_index: int) -> tuple[np.ndarray, np.ndarray | None]:
        """(mask (N,) bool, score (N,) float32 or None) stored for that scan."""
        p = self.path / "arrays" / dataset_key / filter_key / f"{int(scan_index)}.npz"
        with np.load(p) as z:
            mask = np.unpackbits(z["mask_packed"], count=int(z["n"])).astype(bool)
            score = z["score"] if "score" in z.files else None
        return mask, score

    def score_sample(self, dataset_key: str, filter_key: str) -> dict | None:
        """Scores of a uniform random sample of the scored points of a thresholdable filter, for
        PR curves: ``score`` (M,) float32, ``label`` (M,) int8, ``scan_index`` (M,) int32 and
        ``weight`` (M,) float32 (points each sample stands for), so weighted counts above a
        threshold estimate the counts on all scored points without bias. Runs of this version
        store a bottom-k sample of at most :data:`~snowbench.columnar.SCORE_SAMPLE_TOTAL`
        points per (filter, dataset) as ``scores/<dataset>/<filter>.parquet``; runs of older
        versions, up to 20,000 points per scan as ``.npz``, which is read the same way.
        None for filters without scores or unlabelled datasets."""
        base = self.path / "scores" / dataset_key / filter_key
        if base.with_suffix(".parquet").exists():
            from snowbench.columnar import read_parquet

            df = read_parquet(base.with_suffix(".parquet"))
            return {c: df[c].to_numpy() for c in df.columns}
        p = base.with_suffix(".npz")
        if not p.exists():
            return None
        with np.load(p) as z:
            return {k: z[k] for k in z.files}


def load_run(path_or_id: str | os.PathLike, runs_dir: str | os.PathLike = DEFAULT_RUNS_DIR) -> RunResult:
    """Open a run by directory path or by run id (looked up under ``runs_dir``)."""
    p = Path(path_or_id)
    if not (p / "manifest.json").exists():
        alt = Path(runs_dir) / str(path_or_id)
        if (alt / "manifest.json").exists():
            p = alt
        else:
            raise FileNotFoundError(f"no run at {path_or_id!r}: expected a run directory with manifest.json (or a run id under {runs_dir})")
    try:
        manifest = json.loads((p / "manifest.json").read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"run {p}: manifest.json is not valid JSON ({exc})") from None
    return RunResult(path=p, manifest=manifest)
