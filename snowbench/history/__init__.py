"""The run history: every finished run recorded in an embedded DuckDB file, for drift checks.

``snowbench run`` records each finished run (manifest facts, per-scan records, summary) in
``results/runs/history.duckdb`` (``--history PATH`` or ``$SNOWBENCH_HISTORY`` to choose,
``--no-history`` to skip); ``snowbench history`` lists runs, prints and plots a metric per run in
commit order (``trend``) and compares each configuration's newest run with its baseline
(``check``, exit 1 on drift). See docs/history.md.

Importing this package does not import duckdb; opening a history does.
"""

from __future__ import annotations

from snowbench.history.store import (
    DEFAULT_FILENAME,
    HISTORY_ENV,
    SCHEMA_VERSION,
    History,
    HistoryBusyError,
    HistoryError,
    HistoryFileError,
    default_history_path,
    open_history,
    record_run,
)

__all__ = ["DEFAULT_FILENAME", "HISTORY_ENV", "SCHEMA_VERSION", "History", "HistoryBusyError", "HistoryError",
           "HistoryFileError", "default_history_path", "open_history", "record_run"]
