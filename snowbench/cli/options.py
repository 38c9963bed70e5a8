"""Option groups shared by the commands (run and sweep share most of theirs) and the argument
types behind them; the executor flags and their mapping from :mod:`snowbench.executors`."""

from __future__ import annotations

import argparse

from snowbench.cli.guard import CLIError

RUN_EPILOG = """exit status:
  0    every scan of every work unit succeeded
  1    the environment failed (unwritable or full disk, closed output pipe)
  2    bad input found before any work (usage, names, parameters, data files, checkpoints,
       a run directory that is in use or cannot be resumed)
  3    the run completed but some scans or units failed (named on stderr; --allow-errors: 0)
  70   internal error: a bug in snowbench or a plugin (-v prints the traceback)
  75   the executor's cluster failed mid-run (Dask scheduler lost, no worker left): finished
       units are kept, none in flight is recorded as failed, the resume command is printed
  130  interrupted (Ctrl-C or SIGTERM): finished units are kept, and the resume command is printed
"""


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v
    return parse


def _positive_seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds >= 0 (0: no limit), got {text}")
    return v


def _progress(quiet: bool):
    """Per-scan progress (snowbench.progress.RunProgress): a bar on a terminal, a line every
    few seconds otherwise; ``--quiet`` silences it."""
    from snowbench.progress import RunProgress

    return RunProgress(quiet=True if quiet else None)


# ---- options shared by run and sweep ---------------------------------------------------------
#: flag -> (argparse keywords, help by command). One definition per option; the help names
#: what the option means to each command (a run's datasets, a sweep's splits).
SHARED_OPTIONS: dict[str, tuple[dict, dict[str, str]]] = {
    "--dataset": ({}, {"run": "comma-separated dataset names (default: synthetic-default)",
                       "sweep": "dataset name (default: synthetic-default)"}),
    "--data-root": ({"action": "append", "metavar": "[NAME=]PATH"},
                    {"run": "dataset root folder (passed as root=...); with several datasets give each as NAME=PATH "
                            "(repeatable)",
                     "sweep": "dataset root folder (passed as root=...)"}),
    "--dataset-param": ({"action": "append", "metavar": "KEY=VALUE"}, {"*": "dataset parameter, repeatable"}),
    "--max-scans": ({"type": _int_at_least(1)}, {"run": "use only the first N scans of each dataset",
                                                 "sweep": "use only the first N scans of each split"}),
    "--warmup": ({"type": _int_at_least(0)}, {"*": "untimed calls per work unit before timing (default 1)"}),
    "--seed": ({"type": _int_at_least(0)}, {"run": "seed for seeded filters (recorded in the manifest)",
                                            "sweep": "seed of the random search or of optuna's sampler (recorded)"}),
    "--out": ({}, {"run": "directory of a new run (default: results/runs/<run-id>); must not hold a run",
                   "sweep": "directory of a new sweep (default: results/runs/sweep-FILTER-<time>)"}),
    "--resume": ({}, {"run": "continue an interrupted run as stored (no other flag needed)",
                      "sweep": "continue an interrupted sweep as stored"}),
    "--runs-dir": ({"default": "results/runs"}, {"run": "where new run directories go", "sweep": "where new sweep directories go"}),
    "--allow-errors": ({"action": "store_true"}, {"*": "exit 0 even if scans failed (default: exit 3)"}),
    "--quiet": ({"action": "store_true"}, {"*": "no progress bar"}),
}
_RESUME_METAVAR = {"run": "RUN_DIR", "sweep": "SWEEP_DIR"}


def add_shared_options(sp, command: str, *flags: str) -> None:
    """Add ``flags`` (keys of :data:`SHARED_OPTIONS`) to subparser ``sp`` of ``command``, in order."""
    for flag in flags:
        kw, helps = SHARED_OPTIONS[flag]
        kw = dict(kw, help=helps.get(command, helps.get("*")))
        if flag == "--resume":
            kw["metavar"] = _RESUME_METAVAR[command]
        sp.add_argument(flag, **kw)


def _flag(option: str) -> str:
    """The flag of an executor option of snowbench.executors.make_executor: ``x_y`` is ``--x-y``."""
    return "--" + option.replace("_", "-")


#: The CLI's words for the executor settings make_executor refuses, by (kind, code).
_EXECUTOR_MESSAGES = {
    ("serial", "jobs"): "the serial executor runs one unit at a time: use --jobs 1, or --executor process",
    ("dask", "jobs"): "--jobs is for the process executor; with --executor dask use --dask-workers N",
    ("dask", "scheduler_and_workers"): "give either --dask-scheduler (an existing cluster) or --dask-workers (a local one), "
                                       "not both",
    ("dask", "retries_with_scheduler"): "--dask-retries sets the retry limit of a local cluster; with --dask-scheduler the "
                                        "scheduler's distributed.scheduler.allowed-failures applies (set it where it starts)",
}


def _executor_options(args) -> dict:
    """The options of every registered executor kind that this parser has flags for."""
    from snowbench.executors import EXECUTORS

    return {o: getattr(args, o) for e in EXECUTORS.values() for o in e.options if hasattr(args, o)}


def _executor(args):
    """make_executor from --executor, --jobs, --timeout-s and the executors' own options; its
    refusals are said in flags."""
    from snowbench.executors import EXECUTORS, ExecutorConfigError, make_executor

    options = _executor_options(args)
    try:
        return make_executor(args.jobs, kind=args.executor, timeout_s=args.timeout_s or None, **options)
    except ExecutorConfigError as exc:
        if exc.code == "foreign_options":
            given = [o for o, v in options.items() if v is not None]
            owner = next((e for e in EXECUTORS.values() if set(given) <= set(e.options)), None)
            if owner is not None:
                flags = [_flag(o) for o in owner.options]
                listed = ", ".join(flags[:-1]) + " and " + flags[-1] if len(flags) > 1 else flags[0]
                raise CLIError(f"{listed} need{'s' if len(flags) == 1 else ''} --executor {owner.name}") from None
        raise CLIError(_EXECUTOR_MESSAGES.get((exc.kind, exc.code), str(exc))) from None


def add_executor_options(sp) -> None:
    """--executor (the kinds of snowbench.executors.EXECUTORS), --jobs, --timeout-s and the Dask
    options (shared by run and sweep)."""
    from snowbench.executors import EXECUTORS

    kinds = list(EXECUTORS)
    sp.add_argument("--executor", choices=kinds, default=kinds[0],
                    help="; ".join(f"{e.name}{' (default)' if e.name == kinds[0] else ''}: {e.help}"
                                   for e in EXECUTORS.values()))
    sp.add_argument("--jobs", type=_int_at_least(1), default=1, help="worker processes (timings you publish: use 1)")
    sp.add_argument("--timeout-s", type=_positive_seconds, default=600.0,
                    help="process and dask executors: stop a unit that makes no progress on one scan for this long "
                         "(default 600; 0 = no limit)")
    sp.add_argument("--dask-scheduler", metavar="tcp://HOST:PORT", help="dask: use this running scheduler")
    sp.add_argument("--dask-workers", type=_int_at_least(1), metavar="N",
                    help="dask: start a local cluster of N worker processes, 1 thread each (default 2)")
    sp.add_argument("--dask-retries", type=_int_at_least(0), metavar="R",
                    help="dask, local cluster: rerun a unit whose worker died up to R times, then record it as "
                         "failed (default 2)")


def _metrics_help() -> str:
    """--metrics help from the metric table (snowbench.metrics.METRICS), short aliases shown."""
    from snowbench.metrics import METRICS
    from snowbench.tables import default_columns

    def short(name: str) -> str:
        m = METRICS.get(name)
        return min((a for a in m.aliases if len(a) < len(name)), key=len, default=name) if m else name

    names = [f"{m.name} ({', '.join(a for a in m.aliases if len(a) < len(m.name))})"
             if any(len(a) < len(m.name) for a in m.aliases) else m.name for m in METRICS.values() if not m.is_f]
    return (f"columns, e.g. p,r,f1,iou,ms: {', '.join(names)}, f<beta> (f2, f0.5), mean_f<beta> (mean of per-frame F), "
            f"ms, hz, removed (default: {','.join(short(c) for c in default_columns())})")


def add_table_options(sp, rows: bool = False) -> None:
    """--format, --metrics, --beta, --sort (and, for show, --filters) of the printed tables."""
    from snowbench.tables import FORMATS

    sp.add_argument("--format", choices=FORMATS, default="table",
                    help="table (default, plain text), md (Markdown), csv (numbers, one row per method and view), "
                         "json (one object per row with every summary.csv field, plus label and dataset_title), latex")
    sp.add_argument("--metrics", metavar="M,M,...", help=_metrics_help())
    sp.add_argument("--beta", type=float, metavar="B", help="add an F-beta column for this beta (e.g. 2)")
    sp.add_argument("--sort", metavar="M", help="order rows by this column, best first (e.g. f1, ms)")
    if rows:
        sp.add_argument("--filters", dest="rows", metavar="NAME,...",
                        help="only these rows (filter names or filter keys)")


def _objective_help() -> str:
    """--objective help from the metric table: the metrics shown in "objective"."""
    from snowbench.metrics import metrics_in

    return ", ".join(f"{m} (default)" if m == "f1" else m for m in metrics_in("objective")) + " or f<beta> (e.g. f2, f0.5)"
