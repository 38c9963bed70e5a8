"""The history file: an embedded DuckDB database of finished runs, one writer at a time.

The store reads a run directory only through :func:`snowbench.results.load_run` (its
``manifest``, ``records`` and ``summary()``), so it depends on the stored format, not on how
the run path wrote it. Tables (schema version :data:`SCHEMA_VERSION`):

``snowbench_history``  key/value facts of the file itself (``schema_version``)
``runs``               one row per run: run id, times, git commit/branch/dirty, commit time,
                       machine id, host, CPU, snowbench and library versions, seed, command,
                       status, where the run directory was, the whole manifest (JSON text),
                       ``seq`` (1, 2, ... in the order runs were recorded)
``configs``            one row per filter configuration x dataset in a run: filter key, name,
                       params (JSON) and params hash, dataset key, name, params, fingerprint,
                       protocol (JSON), scans, failed scans
``records``            the run's records (RunResult.records: one row per filter x dataset x scan)
``summary``            the run's summary in long form: (run, filter, dataset, column, value)

Concurrency: every connection first takes an OS lock on ``<file>.lock`` (``fcntl.flock``:
exclusive to write, shared to read); a second writer waits, saying once on stderr who holds
it, and gives up after ``timeout_s`` with :class:`HistoryBusyError`. A run is recorded in one
transaction, so readers see all of it or none of it.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from snowbench.errors import SnowbenchError

__all__ = [
    "SCHEMA_VERSION", "HISTORY_ENV", "DEFAULT_FILENAME", "HistoryError", "HistoryBusyError", "HistoryFileError",
    "History", "default_history_path", "open_history", "record_run",
]

SCHEMA_VERSION = 1
HISTORY_ENV = "SNOWBENCH_HISTORY"
DEFAULT_FILENAME = "history.duckdb"
DEFAULT_TIMEOUT_S = 120.0

_RECORD_COLS = ["filter_key", "filter", "params_hash", "dataset_key", "dataset", "scan_index", "scan_id", "sequence",
                "n_points", "n_pred_snow", "n_label_snow", "tp", "fp", "fn", "tn", "ignored", "latency_ms", "device",
                "status", "error", "host", "machine_id", "worker"]
_TEXT_COLS = {"filter_key", "filter", "params_hash", "dataset_key", "dataset", "scan_id", "sequence", "device", "status",
              "error", "host", "machine_id", "worker"}
_SCHEMA = [
    "CREATE TABLE snowbench_history (key VARCHAR PRIMARY KEY, value VARCHAR)",
    """CREATE TABLE runs (run_id VARCHAR PRIMARY KEY, started_at VARCHAR, finished_at VARCHAR, recorded_at VARCHAR,
        status VARCHAR, git_commit VARCHAR, git_branch VARCHAR, git_dirty BOOLEAN, commit_time BIGINT,
        machine_id VARCHAR, host VARCHAR, cpu_model VARCHAR, snowbench_version VARCHAR, versions VARCHAR,
        seed BIGINT, command VARCHAR, path VARCHAR, manifest VARCHAR, seq BIGINT)""",
    """CREATE TABLE configs (run_id VARCHAR, filter_key VARCHAR, filter VARCHAR, params_hash VARCHAR, params VARCHAR,
        dataset_key VARCHAR, dataset VARCHAR, dataset_params VARCHAR, dataset_fingerprint VARCHAR, protocol VARCHAR,
        n_scans INTEGER, n_failed INTEGER, PRIMARY KEY (run_id, filter_key, dataset_key))""",
    "CREATE TABLE records (run_id VARCHAR, " + ", ".join(
        f"{c} {'VARCHAR' if c in _TEXT_COLS else ('DOUBLE' if c == 'latency_ms' else 'BIGINT')}" for c in _RECORD_COLS) + ")",
    "CREATE TABLE summary (run_id VARCHAR, filter_key VARCHAR, dataset_key VARCHAR, name VARCHAR, value DOUBLE)",
]


class HistoryError(SnowbenchError, RuntimeError):
    """The history file cannot be used (corrupt, newer schema, locked too long, missing)."""


class HistoryBusyError(HistoryError):
    """Another process held the history file's lock for longer than the timeout."""


class HistoryFileError(HistoryError):
    """The history file is not a snowbench history this version can read (corrupt or newer)."""


def default_history_path(runs_dir: str | os.PathLike = "results/runs", given: str | os.PathLike | None = None) -> Path:
    """``given`` (``--history``), else ``$SNOWBENCH_HISTORY``, else ``<runs_dir>/history.duckdb``."""
    if given:
        return Path(given)
    env = os.environ.get(HISTORY_ENV)
    return Path(env) if env else Path(runs_dir) / DEFAULT_FILENAME


def _duckdb():
    try:
        import duckdb
    except ImportError as exc:  # a core dependency; only a broken install lacks it
        from snowbench.errors import MissingDependencyError

        raise MissingDependencyError(f"the run history needs duckdb ({exc}); pip install duckdb") from None
    return duckdb


class _FileLock:
    """``fcntl.flock`` on ``path`` (exclusive or shared), waiting up to ``timeout_s``."""

    def __init__(self, path: Path, exclusive: bool, timeout_s: float) -> None:
        self.path, self.exclusive, self.timeout_s = path, exclusive, timeout_s
        self._fh = None

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows: DuckDB's own file lock, retried by History._connect
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.path, "a+")
        mode = (fcntl.LOCK_EX if self.exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB
        deadline, told = time.monotonic() + self.timeout_s, False
        while True:
            try:
                fcntl.flock(fh.fileno(), mode)
                break
            except OSError:
                if time.monotonic() >= deadline:
                    holder = _holder(fh)
                    fh.close()
                    raise HistoryBusyError(f"history {self.path.with_suffix('')} stayed locked by another snowbench process "
                                           f"({holder}) for {self.timeout_s:g} s; try again when it has finished") from None
                if not told:
                    print(f"snowbench: history {self.path.with_suffix('')} is in use by another snowbench process "
                          f"({_holder(fh)}); waiting up to {self.timeout_s:g} s", file=sys.stderr)
                    told = True
                time.sleep(0.1)
        if self.exclusive:
            fh.seek(0)
            fh.truncate()
            fh.write(f"pid {os.getpid()}\n")
            fh.flush()
        self._fh = fh

    def release(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _holder(fh) -> str:
    fh.seek(0)
    return fh.read().strip() or "unknown pid"


class History:
    """An open history file. Use as a context manager: ``with open_history(path) as h: ...``."""

    def __init__(self, path: str | os.PathLike, write: bool = False, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
        self.path = Path(path)
        self.write = write
        self._lock = _FileLock(Path(str(self.path) + ".lock"), exclusive=write, timeout_s=timeout_s)
        self.con = None

    def __enter__(self) -> History:
        if not self.write and not self.path.exists():
            raise HistoryError(f"no history at {self.path}: record a run first (`snowbench run`) or "
                               f"`snowbench history import RUN_DIR`")
        if self.write:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock.acquire()
        try:
            self.con = self._connect()
            self._check_schema()
        except _duckdb().Error as exc:
            self.close()
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise HistoryFileError(f"history {self.path} cannot be read ({first}); move it away or choose another "
                                   f"with --history / ${HISTORY_ENV}") from None
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.con is not None:
            self.con.close()
            self.con = None
        self._lock.release()

    def _connect(self):
        """A DuckDB connection; while DuckDB's own file lock is held (a process that does not take
        ``<file>.lock``, or Windows) it retries until the timeout."""
        duckdb = _duckdb()
        deadline = time.monotonic() + self._lock.timeout_s
        while True:
            try:
                return duckdb.connect(str(self.path), read_only=not self.write)
            except duckdb.Error as exc:
                first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                if "lock" in first.lower() and time.monotonic() < deadline:
                    time.sleep(0.2)
                    continue
                if "lock" in first.lower():
                    raise HistoryBusyError(f"history {self.path} stayed locked by another process for "
                                           f"{self._lock.timeout_s:g} s ({first})") from None
                raise HistoryFileError(f"history {self.path} cannot be opened as a DuckDB database ({first}); "
                                       f"move it away or choose another with --history / ${HISTORY_ENV}") from None

    def _check_schema(self) -> None:
        tables = {r[0] for r in self.con.execute("SELECT table_name FROM information_schema.tables").fetchall()}
        if not tables and self.write:
            self.con.execute("BEGIN TRANSACTION")
            for stmt in _SCHEMA:
                self.con.execute(stmt)
            self.con.execute("INSERT INTO snowbench_history VALUES ('schema_version', ?)", [str(SCHEMA_VERSION)])
            self.con.execute("COMMIT")
            return
        if "snowbench_history" not in tables:
            raise HistoryFileError(f"history {self.path} is a DuckDB database but not a snowbench history "
                                   f"(no snowbench_history table); choose another with --history")
        row = self.con.execute("SELECT value FROM snowbench_history WHERE key = 'schema_version'").fetchone()
        version = int(row[0]) if row and str(row[0]).isdigit() else None
        if version is None or version > SCHEMA_VERSION:
            raise HistoryFileError(f"history {self.path} has schema version {row[0] if row else '?'}, newer than this "
                                   f"snowbench reads ({SCHEMA_VERSION}); upgrade snowbench or choose another --history")

    # ---- writing ---------------------------------------------------------------------------
    def has_run(self, run_id: str) -> bool:
        return self.con.execute("SELECT 1 FROM runs WHERE run_id = ?", [run_id]).fetchone() is not None

    def add_run(self, run_dir) -> tuple[str, bool]:
        """Record the run at ``run_dir`` (a path, or a :class:`~snowbench.results.RunResult`
        already loaded); (run id, False) when it was already recorded as it is. A run whose
        manifest changed since it was recorded (finished again by ``snowbench run --resume RUN
        --retry-failed``) replaces its earlier entry."""
        from snowbench.results import RunResult, load_run, summarize

        run = run_dir if isinstance(run_dir, RunResult) else load_run(run_dir)
        rid = str(run.run_id)
        row = self.con.execute("SELECT manifest FROM runs WHERE run_id = ?", [rid]).fetchone()
        if row is not None and row[0] == _js(run.manifest):
            return rid, False
        records = run.records
        if (run.path / "records.parquet").exists():  # the summary finalize computed (summarize_parquet_once)
            summary = run.summary()
        else:  # a run of an older snowbench: records read once
            summary = summarize(records, in_sample=run.manifest.get("in_sample", {}))
        self.con.execute("BEGIN TRANSACTION")
        try:
            if row is not None:
                for table in ("runs", "configs", "records", "summary"):
                    self.con.execute(f"DELETE FROM {table} WHERE run_id = ?", [rid])
            self._insert_run(run, rid)
            self._insert_configs(run, rid, records)
            self._insert_frame("records", rid, records, _RECORD_COLS)
            self._insert_summary(rid, summary)
            self.con.execute("COMMIT")
        except BaseException:
            self.con.execute("ROLLBACK")
            raise
        return rid, True

    def _insert_run(self, run, rid: str) -> None:
        m = run.manifest
        git, machine = m.get("git") or {}, m.get("machine") or {}
        self.con.execute(
            "INSERT INTO runs SELECT ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, coalesce(max(seq), 0) + 1 FROM runs",
            [rid, m.get("started_at"), m.get("finished_at"), datetime.now(timezone.utc).isoformat(timespec="seconds"),
             m.get("status"), git.get("commit"), git.get("branch"), git.get("dirty"), _commit_time(git.get("commit")),
             machine.get("machine_id"), machine.get("node"), machine.get("cpu_model"), m.get("snowbench_version"),
             _js(m.get("versions") or {}), m.get("seed"), m.get("command"), str(Path(run.path).resolve()), _js(m)])

    def _insert_configs(self, run, rid: str, records) -> None:
        filters, datasets = run.manifest.get("filters") or {}, run.manifest.get("datasets") or {}
        rows = []
        for (fk, dk), g in records.groupby(["filter_key", "dataset_key"], sort=False):
            f, d = filters.get(fk) or {}, datasets.get(dk) or {}
            rows.append([rid, fk, f.get("name") or str(g["filter"].iloc[0]), f.get("params_hash") or str(g["params_hash"].iloc[0]),
                         _js(f.get("params") or {}), dk, d.get("name") or str(g["dataset"].iloc[0]), _js(d.get("params") or {}),
                         d.get("fingerprint"), _js(d.get("protocol") or {}), int(len(g)), int((g["status"] != "ok").sum())])
        if rows:  # one statement for all the run's configurations
            self.con.execute("INSERT INTO configs VALUES " + ", ".join(["(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"] * len(rows)),
                             [v for row in rows for v in row])

    def _insert_frame(self, table: str, rid: str, df, cols: list[str]) -> None:
        import pandas as pd

        out = pd.DataFrame({"run_id": [rid] * len(df)})
        for c in cols:
            if c not in df:
                out[c] = None
            elif c in _TEXT_COLS:
                out[c] = [None if _missing(v) else str(v) for v in df[c]]
            else:
                out[c] = pd.to_numeric(df[c], errors="coerce").astype("float64")
        self.con.register("_sb_frame", out)
        try:
            self.con.execute(f"INSERT INTO {table} SELECT * FROM _sb_frame")
        finally:
            self.con.unregister("_sb_frame")

    def _insert_summary(self, rid: str, summary) -> None:
        """The summary's numeric (and boolean) columns in long form, one INSERT for all."""
        import numpy as np
        import pandas as pd

        if not len(summary):
            return
        names, values = [], []
        for c in summary.columns.drop(["filter_key", "dataset_key"]):
            col = summary[c]
            num = col if col.dtype.kind in "biuf" else pd.to_numeric(col, errors="coerce")
            v = num.to_numpy(dtype="float64", na_value=np.nan)
            if np.isnan(v).all() and not col.isna().all():
                continue  # a text column
            names.append(c)
            values.append(v)
        n = len(summary)  # long form, column by column (as DataFrame.melt orders it)
        long = pd.DataFrame({"run_id": rid, "filter_key": np.tile(summary["filter_key"].to_numpy(), len(names)),
                             "dataset_key": np.tile(summary["dataset_key"].to_numpy(), len(names)),
                             "name": np.repeat(np.array(names, dtype=object), n),
                             "value": np.concatenate(values) if values else np.zeros(0)})
        self.con.register("_sb_summary", long)
        try:
            self.con.execute("INSERT INTO summary SELECT * FROM _sb_summary")
        finally:
            self.con.unregister("_sb_summary")

    # ---- reading ---------------------------------------------------------------------------
    def frame(self, sql: str, params: list | None = None):
        """The result of ``sql`` as a pandas DataFrame."""
        return self.con.execute(sql, params or []).df()


def _missing(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def _js(obj) -> str:
    from snowbench.results import _json_default

    return json.dumps(obj, sort_keys=True, default=_json_default)


def _commit_time(commit: str | None) -> int | None:
    """Committer time (Unix seconds) of ``commit`` in the source tree snowbench runs from or
    the current directory's repository; None when neither knows it."""
    if not commit:
        return None
    for cwd in (Path(__file__).resolve().parents[2], Path.cwd()):
        try:
            out = subprocess.run(["git", "show", "-s", "--format=%ct", commit], cwd=cwd, capture_output=True,
                                 text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        if out.returncode == 0 and out.stdout.strip().isdigit():
            return int(out.stdout.strip())
    return None


def open_history(path: str | os.PathLike, write: bool = False, timeout_s: float = DEFAULT_TIMEOUT_S) -> History:
    """A :class:`History` on ``path`` (created on first write), to use in a ``with`` block."""
    return History(path, write=write, timeout_s=timeout_s)


def record_run(run_dir, path: str | os.PathLike, timeout_s: float = DEFAULT_TIMEOUT_S) -> tuple[str, bool]:
    """Record the finished run at ``run_dir`` (a path or a loaded
    :class:`~snowbench.results.RunResult`) in the history at ``path``: (run id, newly added)."""
    with open_history(path, write=True, timeout_s=timeout_s) as h:
        return h.add_run(run_dir)
