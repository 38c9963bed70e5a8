"""``snowbench history`` (list, trend, check, import) and the history options of ``snowbench run``.

The main CLI calls three functions of this module: :func:`add_history_options` (``--history``
and ``--no-history`` of ``run`` and ``sweep``), :func:`record_after_run` (once, at the end of a
finished run) and :func:`add_history_parser` (the ``history`` command).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from snowbench.errors import ConfigError

__all__ = ["add_history_options", "record_after_run", "add_history_parser", "cmd_history"]

_CHECK_OK, _CHECK_DRIFT = 0, 1


def add_history_options(sp) -> None:
    """``--history PATH`` and ``--no-history`` on a parser that writes runs."""
    sp.add_argument("--history", metavar="PATH",
                    help="history file to record the finished run in (default: $SNOWBENCH_HISTORY, else "
                         "RUNS_DIR/history.duckdb)")
    sp.add_argument("--no-history", action="store_true", help="do not record this run in the history")


def record_after_run(args, run_dir) -> None:
    """Record the finished run at ``run_dir`` (a path or a loaded
    :class:`~snowbench.results.RunResult`) unless ``--no-history``. Never fails the run: a
    history that cannot be written is one warning line on stderr."""
    if getattr(args, "no_history", False):
        return
    from snowbench.history.store import default_history_path, record_run

    path = default_history_path(getattr(args, "runs_dir", "results/runs"), getattr(args, "history", None))
    try:
        record_run(run_dir, path)
    except Exception as exc:  # noqa: BLE001 - the run is done and stored; the history is extra
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"snowbench: warning: the run was not recorded in the history: {first}", file=sys.stderr)


def _history_path(args) -> Path:
    from snowbench.history.store import default_history_path

    return default_history_path(args.runs_dir, args.history)


def _selection(args) -> dict:
    from snowbench.history.query import commits_in_range, parse_params

    return {"filter": getattr(args, "filter", None), "dataset": args.dataset, "machine": args.machine,
            "params": parse_params(args.param), "commits": commits_in_range(args.commits) if args.commits else None}


def _cmd_list(args) -> int:
    from snowbench.history.query import runs_table
    from snowbench.history.store import open_history

    with open_history(_history_path(args)) as h:
        df = runs_table(h, **_selection(args))
    if args.limit:
        df = df.tail(args.limit)
    if not len(df):
        print("no recorded runs match", file=sys.stderr)
        return 0
    print(df.to_string(index=False))
    return 0


def _cmd_import(args) -> int:
    from snowbench.history.store import open_history

    added = 0
    with open_history(_history_path(args), write=True) as h:
        for d in args.run_dirs:
            rid, new = h.add_run(d)
            added += new
            print(f"{'added' if new else 'already recorded'}: {rid} ({d})")
    print(f"{added} run(s) added to {_history_path(args)}", file=sys.stderr)
    return 0


def _fmt(v) -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.6g}"


def _cmd_trend(args) -> int:
    from snowbench.history.query import trend
    from snowbench.history.store import open_history

    with open_history(_history_path(args)) as h:
        df = trend(h, args.metric, reference=args.reference, **_selection(args))
    if not len(df):
        raise ConfigError(f"no recorded runs of filter {args.filter!r} match"
                          + (f" on dataset {args.dataset!r}" if args.dataset else ""))
    for (fk, dk), g in df.groupby(["filter_key", "dataset_key"], sort=True):
        print(f"{fk} on {dk}: {g['metric'].iloc[0]}" + (f", then latency / {args.reference} (same run)" if args.reference else ""))
        print(f"  {'commit':<16} {'run id':<28} {'machine':<14} {g['metric'].iloc[0]}" + ("  latency ratio" if args.reference else ""))
        for _, r in g.iterrows():
            ratio = f"  {_fmt(r['latency_ratio'])}" if args.reference else ""
            print(f"  {r['commit_short']:<16} {r['run_id']:<28} {r['machine_id'] or '?':<14} {_fmt(r['value'])}{ratio}")
    if not args.no_plot:
        out = Path(args.plot) if args.plot else _history_path(args).parent / f"history-{args.filter}-{args.metric}.png"
        from snowbench.history.plot import plot_trend

        plot_trend(df, out, args.reference)
        print(f"plot: {out}", file=sys.stderr)
    return 0


def _cmd_check(args) -> int:
    from snowbench.history.query import check
    from snowbench.history.store import open_history

    with open_history(_history_path(args)) as h:
        drifts = check(h, metrics=args.metric or ("f1",), count_tol=args.count_tol, metric_tol=args.metric_tol,
                       reference=args.reference, window=args.window, latency_tol=args.latency_tol, min_ms=args.min_ms,
                       **_selection(args))
    if not drifts:  # a misspelt --filter in CI must not pass as "nothing drifted"
        raise ConfigError("history check: no recorded configuration matches the selection (see `snowbench history list`)")
    n = sum(len(d.lines) for d in drifts)
    for d in drifts:
        for line in d.lines:
            print(f"drift: {line}")
        for line in d.notes if args.verbose_notes else ():
            print(f"note: {line}", file=sys.stderr)
    print(f"history check: {len(drifts)} configuration(s), {n} drift(s)", file=sys.stderr)
    return _CHECK_DRIFT if n else _CHECK_OK


def _selection_options(sp, filter_option: bool = True, sub: bool = False) -> None:
    """The selection options; on a subcommand (``sub``) without defaults of their own, so that one
    given before the subcommand (``history --filter dror check``) is kept."""
    d = {"default": argparse.SUPPRESS} if sub else {}
    if filter_option:
        sp.add_argument("--filter", help="filter name or key (e.g. dror, dror-b57caddd)", **d)
    sp.add_argument("--dataset", help="dataset name or key", **d)
    sp.add_argument("--param", action="append", metavar="KEY=VALUE", help="only configurations with this stored parameter value", **d)
    sp.add_argument("--commits", metavar="A..B", help="only runs whose commit is in `git rev-list A..B` (run in the repository)", **d)
    sp.add_argument("--machine", help="only runs on this machine id", **d)


def _common(sp, sub: bool = False) -> None:
    d = {"default": argparse.SUPPRESS} if sub else {}
    sp.add_argument("--history", metavar="PATH", help="history file (default: $SNOWBENCH_HISTORY, else RUNS_DIR/history.duckdb)", **d)
    sp.add_argument("--runs-dir", help="where the default history file is (default results/runs)", **d)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def _nonnegative_int(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return int(text)


def add_history_parser(sub) -> None:
    """The ``history`` command and its subcommands on the main parser's subparsers."""
    hp = sub.add_parser("history", help="the run history: list, trend, check (metric drift), import",
                        description="Every finished `snowbench run` is recorded in a DuckDB history file "
                                    "(docs/history.md). Without a subcommand: list.")
    _common(hp)
    _selection_options(hp)
    hp.set_defaults(runs_dir="results/runs")
    hp.add_argument("--limit", type=_nonnegative_int, help="list: only the newest N runs")
    hp.set_defaults(func=cmd_history, history_command="list")
    hs = hp.add_subparsers(dest="history_command", metavar="SUBCOMMAND")

    sp = hs.add_parser("list", help="recorded runs in commit order")
    _common(sp, sub=True)
    _selection_options(sp, sub=True)
    sp.add_argument("--limit", type=_nonnegative_int, help="only the newest N runs", default=argparse.SUPPRESS)

    sp = hs.add_parser("import", help="add existing run directories (idempotent by run id)")
    _common(sp, sub=True)
    sp.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")

    sp = hs.add_parser("trend", help="a metric per run in commit order, printed and plotted (PNG)")
    _common(sp, sub=True)
    sp.add_argument("--metric", default="f1", help="summary column or metric (f1 means f1_pooled) or a count (tp, fp, ...)")
    _selection_options(sp, filter_option=False, sub=True)
    sp.add_argument("--filter", help="filter name or key (required)", default=argparse.SUPPRESS)
    sp.add_argument("--reference", metavar="FILTER", help="also print latency as a ratio to this filter in the same run")
    sp.add_argument("--plot", metavar="PNG", help="where the plot goes (default: history-FILTER-METRIC.png beside the history)")
    sp.add_argument("--no-plot", action="store_true", help="print only")

    sp = hs.add_parser("check", help="newest run of each configuration vs its baseline; exit 1 on drift")
    _common(sp, sub=True)
    _selection_options(sp, sub=True)
    sp.add_argument("--metric", action="append", help="summary metric also compared to the previous run (repeatable; default f1)")
    sp.add_argument("--count-tol", type=_nonnegative_int, default=0, help="allowed change of each count per scan (default 0)")
    sp.add_argument("--metric-tol", type=_positive_float, default=0.0, help="allowed absolute change of --metric (default 0)")
    sp.add_argument("--reference", metavar="FILTER",
                    help="check latency as a ratio to this filter in the same run, against the median of earlier runs on the same machine")
    sp.add_argument("--window", type=_nonnegative_int, default=5, help="earlier runs in the latency median (default 5)")
    sp.add_argument("--latency-tol", type=_positive_float, default=0.25, help="allowed relative change of the latency ratio (default 0.25)")
    sp.add_argument("--min-ms", type=_positive_float, default=1.0,
                    help="latency: skip configurations whose median is under this many ms (default 1)")
    sp.add_argument("--verbose-notes", action="store_true", help="also say what could not be checked (stderr)")


def cmd_history(args) -> int:
    """Run a history subcommand; a DuckDB error while reading a history that opened (a damaged or
    foreign table layout) is a HistoryFileError naming the file."""
    from snowbench.history.store import HistoryFileError, _duckdb

    cmd = args.history_command or "list"
    if cmd == "trend" and not args.filter:
        raise ConfigError("history trend needs --filter NAME (a filter name or key; see `snowbench history list`)")
    duckdb = _duckdb()
    try:
        return {"list": _cmd_list, "import": _cmd_import, "trend": _cmd_trend, "check": _cmd_check}[cmd](args)
    except duckdb.Error as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise HistoryFileError(f"history {_history_path(args)}: {first}") from None
