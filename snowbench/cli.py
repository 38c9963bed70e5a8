"""Command-line interface: a thin layer over the Python API.

Every command exits non-zero with a one-line reason on bad input (``snowbench: error: ...``).
"""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import sys
from pathlib import Path

from snowbench.errors import SnowbenchError

__all__ = ["main"]

EPILOG = """examples:
  snowbench list
  snowbench describe dror                        # parameters (default, unit, meaning) and card
  snowbench run                                  # every available filter on the synthetic default
  snowbench run --filters dror,dsor --dataset wads --data-root ../shared/data/wads-mini
  snowbench run --filters dror --set dror.radius_multiplier=2.5 --max-scans 4
  snowbench show results/runs/<run-id>
  snowbench show results/runs/<run-id> --format md --metrics p,r,f1,f2,ms --sort f1
"""

RUN_EPILOG = """exit status:
  0    every scan of every work unit succeeded
  1    the environment failed (unwritable or full disk, closed output pipe)
  2    bad input found before any work (usage, names, parameters, data files, checkpoints,
       a run directory that is in use or cannot be resumed)
  3    the run completed but some scans or units failed (named on stderr; --allow-errors: 0)
  70   internal error: a bug in snowbench or a plugin (-v prints the traceback)
  130  interrupted: finished units are kept, and the resume command is printed
"""

# Subcommands that parse their own arguments (and their own --help) come from the command
# registry (snowbench.registry.commands: the core's synth/report/compare, plus entry points of
# the group "snowbench.commands"); `train METHOD` and `study METHOD` dispatch through the
# "snowbench.trainers" and "snowbench.studies" groups. All load lazily, so `snowbench list`
# never imports torch. The core names no learned method: they declare themselves.
CORE_COMMANDS = ("list", "run", "sweep", "show", "check", "train", "study", "history")
COMMAND_HELP = {  # the core's own delegated commands (plugins: their function's docstring)
    "synth": "write synthetic snowfall scans (SemanticKITTI layout)",
    "report": "Markdown/HTML/CSV/LaTeX report of stored runs",
    "compare": "metric-drift check of a run against a baseline",
}


class CLIError(SnowbenchError):
    """Bad command-line input; printed as one line."""


def _plugin(reg, name: str, what: str):
    """The function registered as ``name`` in ``reg``; a one-line error when missing/broken."""
    if name not in reg:
        known = ", ".join(reg.names()) or "(none installed)"
        raise CLIError(f"unknown {reg.kind} {name!r} {what}; choose from {known}")
    try:
        return reg.get(name)
    except Exception as exc:  # noqa: BLE001 - a broken plugin is reported, not raised
        raise CLIError(f"{reg.kind} {name!r} is unavailable: {exc}") from None


def _describe(args) -> int:
    from snowbench.describe import describe_main

    return describe_main(args)


def _delegated_commands() -> list[str]:
    """Names of the registry's subcommands that do not shadow a core command."""
    from snowbench.registry import commands

    return [n for n in commands.names() if n not in CORE_COMMANDS]


def _shadowing_commands() -> list[str]:
    """One line per registry subcommand named like a core command: it can never run, so
    ``snowbench --help`` says so instead of dropping it silently."""
    from snowbench.registry import commands

    return [f"  {n:<12} UNAVAILABLE: named like the core command {n!r} (from {commands.entry(n).origin}); "
            "rename it" for n in commands.names() if n in CORE_COMMANDS]


def _command_help(name: str) -> str:
    """One-line help of a registry subcommand (the first docstring line of a plugin's function)."""
    if name in COMMAND_HELP:
        return COMMAND_HELP[name]
    from snowbench.registry import commands

    try:
        fn = commands.get(name)
    except Exception as exc:  # noqa: BLE001 - shown in the listing instead
        return f"UNAVAILABLE: {str(exc).splitlines()[0]}"
    entry = commands.entry(name)
    line = ((fn.__doc__ or "").strip().splitlines() or [""])[0]
    line = (line.split("``: ", 1)[-1] if line.startswith("``") else line).rstrip(".")
    dist = f" [{entry.distribution}]" if entry.distribution and not commands.is_builtin(name) else ""
    return (line or "(no description)") + dist


def parse_overrides(items: list[str]) -> dict[str, dict]:
    """``["dror.radius_multiplier=2.5", ...]`` → ``{"dror": {"radius_multiplier": 2.5}}``."""
    from snowbench.params import parse_overrides as _parse

    try:
        return _parse(items, option="--set")
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def parse_kv(items: list[str], what: str) -> dict:
    from snowbench.params import parse_key_values

    try:
        return parse_key_values(items, option=what)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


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


# ---- commands ------------------------------------------------------------------------------
def cmd_list(args) -> int:
    from snowbench.registry import datasets, filters

    kinds = [args.what] if args.what != "all" else ["filters", "datasets"]
    for kind in kinds:
        reg = filters if kind == "filters" else datasets
        print(f"{kind}:")
        for e in reg.list(args.pattern):
            missing = _missing_dependency(e) if kind == "filters" else None
            if e.available and missing:
                print(f"  {e.name:<18} UNAVAILABLE  {missing}")
            elif e.available:
                card = getattr(e.target, "card", None)
                title = getattr(card, "title", "")
                extra = []
                if kind == "filters" and card is not None:
                    if card.inputs:
                        extra.append("needs " + ",".join(card.inputs))
                    extra.append(card.family)
                    if card.requires_training:
                        extra.append("learned weights")
                elif card is not None:
                    extra.append("labelled" if card.has_labels else "unlabelled")
                print(f"  {e.name:<18} available    {title}" + (f"  [{'; '.join(extra)}]" if extra else ""))
            else:
                print(f"  {e.name:<18} UNAVAILABLE  {e.conflict or e.error}  (from {e.origin})")
    return 0


def _missing_dependency(entry) -> str | None:
    """The install hint of a loaded filter whose runtime dependency is missing, else None."""
    check = getattr(entry.target, "check_available", None)
    if check is None:
        return None
    try:
        check()
    except ImportError as exc:
        return str(exc)
    return None


def _filter_specs(args, stored_names: list[str] | None = None):
    from snowbench.registry import filters as reg
    from snowbench.runner import FilterSpec

    overrides = parse_overrides(args.set or [])
    if args.filters:
        names = [n.strip() for n in args.filters.split(",") if n.strip()]
        if names == ["all-installed"]:
            names = [e.name for e in reg.list() if e.available]
        seen: list[str] = []
        for n in names:
            if n in seen:
                print(f"warning: filter {n!r} is named twice in --filters; running it once", file=sys.stderr)
                continue
            seen.append(n)
            reg.entry(n)  # unknown name → suggestion
            reg.get(n)    # unavailable → its import error (missing optional libraries: pre-flight)
        names = seen
    elif stored_names is not None:
        names = list(stored_names)
    else:
        # The default set is the project's own filters: a third-party plugin runs only when
        # named (or with --filters all-installed), so a broken plugin never blocks a plain run.
        names = []
        for e in reg.list():
            if not reg.is_builtin(e.name):
                continue
            why = (e.conflict or e.error) if not e.available else _missing_dependency(e)
            if why:
                print(f"note: skipping unavailable filter {e.name}: {why}", file=sys.stderr)
            else:
                names.append(e.name)
    unknown = set(overrides) - set(names)
    if unknown:
        raise CLIError(f"--set names filter(s) not in this run: {', '.join(sorted(unknown))} (run has: {', '.join(names)})")
    specs = []
    for n in names:
        reg.get(n)  # unavailable: its import error, before any work
        specs.append(FilterSpec.of(n, **overrides.get(n, {})))  # run_benchmark(seed=) seeds them
    return specs


def _dataset_specs(args):
    from snowbench.registry import datasets as reg
    from snowbench.runner import DatasetSpec

    names = [n.strip() for n in (args.dataset or "").split(",") if n.strip()]
    if not names:
        names = ["synthetic-default" if "synthetic-default" in reg else "toy"]
    if len(set(names)) != len(names):
        raise CLIError(f"--dataset names a dataset twice: {args.dataset}")
    params = parse_kv(args.dataset_param or [], "dataset parameter")
    roots = _data_roots(args.data_root, names, reg)
    if args.no_dedup:
        params["dedup"] = False
    if args.split:
        params["split"] = args.split
    specs = []
    for n in names:
        reg.entry(n)
        cls = reg.get(n)
        accepted = set(cls._param_names())
        own = dict(params, root=roots[n]) if n in roots else params
        bad = set(own) - accepted
        if bad:
            raise CLIError(f"dataset {n!r} takes no parameter(s) {', '.join(sorted(bad))}; "
                           f"it takes: {', '.join(sorted(accepted)) or '(none)'}")
        specs.append(DatasetSpec.of(n, **own))
    return specs


def _data_roots(given, names: list[str], reg) -> dict[str, str]:
    """``--data-root`` values → ``{dataset: root}``. ``NAME=PATH`` names the dataset (repeatable);
    a plain ``PATH`` is the root of the run's only dataset."""
    if given is None:
        return {}
    items = [given] if isinstance(given, str) else list(given)
    roots: dict[str, str] = {}
    for item in items:
        name, sep, path = item.partition("=")
        if sep and (name in names or name in reg):
            if name not in names:
                raise CLIError(f"--data-root {item}: dataset {name!r} is not in this run (--dataset {','.join(names)})")
        else:
            if len(names) > 1:
                raise CLIError(f"--data-root {item}: this run has several datasets ({', '.join(names)}); "
                               f"give each its root as NAME=PATH, e.g. --data-root {names[0]}=PATH")
            name, path = names[0], item
        if name in roots:
            raise CLIError(f"--data-root gives dataset {name!r} two roots ({roots[name]}, {path})")
        root = Path(path)
        if not root.exists():
            raise CLIError(f"dataset path {root} does not exist")
        roots[name] = str(root)
    return roots


# Flags that define what a run computes (stored in its manifest); with --resume they may be
# left out, and any that is given must agree with the stored run.
_INVOCATION_FLAGS = {"filters": "--filters", "set": "--set", "dataset": "--dataset", "data_root": "--data-root",
                     "dataset_param": "--dataset-param", "split": "--split", "no_dedup": "--no-dedup", "max_scans": "--max-scans",
                     "keep_arrays": "--keep-arrays", "warmup": "--warmup", "no_scores": "--no-scores",
                     "seed": "--seed"}
# seed None: filters keep their own seeds (run_benchmark records 0)
RUN_DEFAULTS = {"max_scans": None, "keep_arrays": 1, "warmup": 1, "seed": None}
EXIT_OK, EXIT_ENV, EXIT_USAGE, EXIT_SCAN_ERRORS, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_INTERNAL = 70  # a bug in snowbench or a plugin (sysexits' EX_SOFTWARE)


def _resolved_invocation(args) -> dict:
    """Specs and settings of the run to start, or of the run to resume (stored values for every
    flag left out)."""
    given = {k for k in _INVOCATION_FLAGS if getattr(args, k, None) not in (None, False, [])}
    if not args.resume:
        inv = {k: (getattr(args, k) if getattr(args, k) is not None else d) for k, d in RUN_DEFAULTS.items()}
        inv["scores"] = not args.no_scores
        inv["filters"], inv["datasets"] = _filter_specs(args), _dataset_specs(args)
        return inv
    from snowbench.runner import read_invocation

    inv = read_invocation(args.resume)
    for k in RUN_DEFAULTS:
        if k in given:
            inv[k] = getattr(args, k)
    if "no_scores" in given:
        inv["scores"] = False
    if given & {"filters", "set"} or ("seed" in given):
        inv["filters"] = _filter_specs(args, stored_names=[f.name for f in inv["filters"]])
    if given & {"dataset", "data_root", "dataset_param", "split", "no_dedup"}:
        inv["datasets"] = _dataset_specs(args)
    return inv


def cmd_run(args) -> int:
    from snowbench.results import load_run
    from snowbench.runner import RunInterrupted, run_benchmark

    if args.resume and args.out:
        raise CLIError("give either --out (a new run) or --resume RUN_DIR (continue one), not both")
    _table_options(args)  # a bad --metrics is named before any work
    inv = _resolved_invocation(args)
    executor = _executor(args)
    try:
        executor.check_specs(inv["filters"], inv["datasets"])  # before anything is written or started
        with executor:
            path = run_benchmark(
                inv["filters"], inv["datasets"], runs_dir=args.runs_dir, run_dir=args.resume or args.out,
                resume=bool(args.resume), executor=executor, max_scans=inv["max_scans"],
                keep_arrays=inv["keep_arrays"], warmup=inv["warmup"], scores=inv["scores"], seed=inv["seed"],
                progress=_progress(args.quiet), cache=not args.no_cache,
            )
    except RunInterrupted as exc:
        print(f"snowbench: interrupted; {exc.n_done} of {exc.n_units} work units are kept. Continue with:\n"
              f"  snowbench run --resume {shlex.quote(str(exc.run_dir))}", file=sys.stderr)
        return EXIT_INTERRUPTED
    _record_history(args, path)  # issue 23: the run history (snowbench/history/cli.py)
    run = load_run(path)
    print(_summary_text(run, args))
    errs = int(run.manifest.get("n_errors", 0))
    if errs:
        print(_error_summary(run, path), file=sys.stderr)
    print(f"\nrun directory: {path}  ({run.manifest.get('status')})", file=sys.stderr if args.format in ("csv", "json") else sys.stdout)
    return EXIT_SCAN_ERRORS if errs and not args.allow_errors else EXIT_OK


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


def _error_summary(run, path, limit: int = 8) -> str:
    """Which filter failed on which scan, and why (the first ``limit`` rows)."""
    rec = run.records
    bad = rec[rec["status"] == "error"]
    lines = [f"\nerror: {len(bad)} of {len(rec)} scan result(s) failed "
             f"(the 'error' column of {path / 'records.csv'}):"]
    for _, r in bad.head(limit).iterrows():
        scan = r["scan_id"] if isinstance(r["scan_id"], str) and r["scan_id"] else None
        if scan is None:  # failed before the scan was read: name it by the dataset's scan id
            ids = run.manifest.get("datasets", {}).get(r["dataset_key"], {}).get("scan_ids", [])
            idx = int(r["scan_index"])
            scan = ids[idx] if idx < len(ids) else f"scan index {idx}"
        lines.append(f"  {r['filter']} on {scan}: {str(r['error']).splitlines()[0] if r['error'] else '?'}")
    if len(bad) > limit:
        lines.append(f"  ... and {len(bad) - limit} more")
    return "\n".join(lines)


def cmd_sweep(args) -> int:
    """Tune one filter on --tune-split, evaluate the choice on --eval-split (snowbench.sweep)."""
    from snowbench.registry import filters as reg
    from snowbench.results import load_run
    from snowbench.runner import RunInterrupted
    from snowbench.sweep import (
        grid_configs,
        parse_axes,
        parse_objective,
        parse_ranges,
        random_configs,
        run_sweep,
    )
    from snowbench.tables import dataset_titles, format_summary

    if args.resume and args.out:
        raise CLIError("give either --out (a new sweep) or --resume SWEEP_DIR (continue one), not both")
    kw = {}
    if not args.resume:
        if not args.filter:
            raise CLIError("name the filter to tune, e.g. `snowbench sweep dror --grid dror.radius_multiplier=2:4:0.5 ...`")
        if not (args.tune_split and args.eval_split):
            raise CLIError("a sweep needs --tune-split and --eval-split (named splits of the dataset, e.g. train and val)")
        reg.entry(args.filter)
        cls = reg.get(args.filter)
        names = cls._param_names()
        try:
            axes = parse_axes(args.grid, args.filter, names)
            ranges = parse_ranges(args.range, args.filter, names, defaults=reg.create(args.filter).get_params())
            objective = parse_objective(args.objective, average=args.average, min_recall=args.min_recall)
        except ValueError as exc:
            raise CLIError(str(exc)) from None
        from snowbench.search_optuna import optuna_search, search_kind

        if search_kind(args.search, args.trials) == "optuna":  # trials asked in batches as the sweep goes
            configs, search = [], optuna_search(ranges, axes, args.trials, sampler=args.sampler,
                                                batch_size=args.batch_size, seed=args.seed or 0)
        elif args.trials is not None:
            configs = random_configs(ranges, axes, args.trials, args.seed or 0)
            search = {"kind": "random", "trials": args.trials, "seed": args.seed or 0,
                      "ranges": {k: list(v) for k, v in ranges.items()}, "choices": {k: list(v) for k, v in axes.items()}}
        else:
            if ranges:
                raise CLIError("--range needs --trials N (random search); a grid takes --grid START:STOP:STEP")
            if not axes:
                raise CLIError("give the search space: --grid FILTER.PARAM=START:STOP:STEP or =A,B,C (repeatable), "
                               "or --range FILTER.PARAM=LO:HI with --trials N")
            configs = grid_configs(axes)
            search = {"kind": "grid", "axes": {k: list(v) for k, v in axes.items()}}
        if args.dataset and "," in args.dataset:
            raise CLIError("a sweep tunes on one dataset; --dataset takes one name")
        if args.dataset_param and any(p.split("=", 1)[0].strip() == "split" for p in args.dataset_param):
            raise CLIError("give the splits with --tune-split and --eval-split, not --dataset-param split=")
        args.split = None
        args.no_dedup = getattr(args, "no_dedup", False)
        dataset = _dataset_specs(args)[0]
        kw = dict(filter_name=args.filter, dataset=dataset, tune_split=args.tune_split, eval_split=args.eval_split,
                  configs=configs, search=search, objective=objective, out=args.out or _default_sweep_dir(args),
                  max_scans=args.max_scans, warmup=1 if args.warmup is None else args.warmup, seed=args.seed or 0)
    elif args.filter or args.grid or args.range or args.trials or args.tune_split or args.eval_split:
        raise CLIError("--resume continues a sweep as stored; give no filter, search space or splits with it")
    executor = _executor(args)
    try:
        if kw:
            executor.check_specs([], [kw["dataset"]])
        with executor:
            res = run_sweep(resume=args.resume, executor=executor, progress=_progress(args.quiet), **kw)
    except RunInterrupted as exc:
        sweep_dir = args.resume or kw.get("out")
        print(f"snowbench: interrupted; {exc.n_done} of {exc.n_units} work units are kept. Continue with:\n"
              f"  snowbench sweep --resume {shlex.quote(str(sweep_dir))}", file=sys.stderr)
        return EXIT_INTERRUPTED
    print((res.path / "frontier.txt").read_text())
    if res.chosen is None:
        why = f" with recall >= {res.spec['objective']['min_recall']:g}" if res.spec["objective"].get("min_recall") is not None else ""
        print(f"snowbench: error: no configuration without failed scans{why} on the tuning split; nothing to "
              f"evaluate (see {res.path / 'frontier.csv'})", file=sys.stderr)
        return EXIT_SCAN_ERRORS
    c = res.spec["chosen"]
    print(*(f"snowbench: warning: {w}\n" for w in res.spec.get("edge_warnings", [])), sep="", end="", file=sys.stderr)
    print(f"chosen: {res.spec['filter']} {c['params'] or '(defaults)'} ({c['filter_key']}), "
          f"objective {c['objective_on_tune']:.3f} on split {res.spec['tune_split']!r}")
    dkey = res.spec["filter_keys"][res.spec["default_index"]]
    who = f"{c['filter_key']} = chosen" + (f", {dkey} = defaults" if dkey != c["filter_key"] else " (= defaults)")
    print(f"\nheld-out evaluation on split {res.spec['eval_split']!r} ({who}):")
    _record_history(args, res.eval_run)  # issue 23: the held-out evaluation run goes into the history
    run = load_run(res.eval_run)
    print(format_summary(run.summary(), dataset_titles(run.manifest.get("datasets")), run.manifest.get("filters")))
    print(f"\nsweep directory: {res.path}  (plots in {res.path / 'plots'})")
    if res.n_errors and not args.allow_errors:
        print(f"error: {res.n_errors} scan result(s) failed (see the records.csv of {res.path / 'tune'} and "
              f"{res.path / 'eval'})", file=sys.stderr)
        return EXIT_SCAN_ERRORS
    return EXIT_OK


def _default_sweep_dir(args) -> str:
    import datetime as dt

    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return str(Path(args.runs_dir) / f"sweep-{args.filter}-{stamp}")


def _table_options(args):
    """Columns of --metrics/--beta, checked before any work (a one-line error otherwise)."""
    from snowbench.tables import parse_columns

    try:
        cols = parse_columns(getattr(args, "metrics", None), getattr(args, "beta", None))
        if getattr(args, "sort", None):
            parse_columns(args.sort)
    except ValueError as exc:
        raise CLIError(str(exc).replace("--metrics", "--sort") if getattr(args, "sort", None) and str(args.sort) in str(exc)
                       else str(exc)) from None
    return cols


def _summary_text(run, args) -> str:
    """The run's tables in --format, with --metrics/--beta columns, --sort and (show) --filters."""
    from snowbench.tables import dataset_titles, format_summary, summary_metrics

    cols = _table_options(args)
    try:
        return format_summary(run.summary(metrics=summary_metrics(cols)), dataset_titles(run.manifest.get("datasets")),
                              run.manifest.get("filters"), fmt=getattr(args, "format", None) or "table", columns=cols,
                              sort=getattr(args, "sort", None), select=getattr(args, "rows", None))
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def cmd_show(args) -> int:
    from snowbench.results import load_run

    _table_options(args)
    run = load_run(args.run, runs_dir=args.runs_dir)
    m = run.manifest
    errs = int(m.get("n_errors", 0) or 0)
    data_only = args.format in ("csv", "json", "latex")
    text = _summary_text(run, args)
    if not data_only:
        print(f"run {run.run_id} ({m.get('status')}{f', {errs} failed scan result(s)' if errs else ''}), "
              f"started {m.get('started_at')}, git {str((m.get('git') or {}).get('commit'))[:10]}"
              f"{' (dirty)' if (m.get('git') or {}).get('dirty') else ''}")
    print(text)
    if errs:
        print(_error_summary(run, run.path), file=sys.stderr if data_only else sys.stdout)
    return 0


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


def cmd_check(args) -> int:
    from snowbench.registry import filters as reg
    from snowbench.testing import check_filter

    params = parse_kv(args.param or [], "filter parameter")
    f = reg.create(args.filter, **params)
    report = check_filter(f, raise_on_failure=False)
    print(report.format())
    return 0 if report.passed else 1


def cmd_train(args, rest) -> int:
    from snowbench.registry import trainers

    return int(_plugin(trainers, args.method, "to train")(rest) or 0)


def cmd_study(args, rest) -> int:
    from snowbench.registry import studies

    return int(_plugin(studies, args.method, "to study")(rest) or 0)


def _objective_help() -> str:
    """--objective help from the metric table: the metrics shown in "objective"."""
    from snowbench.metrics import metrics_in

    return ", ".join(f"{m} (default)" if m == "f1" else m for m in metrics_in("objective")) + " or f<beta> (e.g. f2, f0.5)"


def build_parser() -> argparse.ArgumentParser:
    shadowing = _shadowing_commands()
    epilog = EPILOG + ("\nplugin commands that cannot run:\n" + "\n".join(shadowing) + "\n" if shadowing else "")
    p = argparse.ArgumentParser(prog="snowbench", description="Benchmark LiDAR snow-removal filters.",
                                epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    p.add_argument("--version", action="version", version=_version_text())
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    sp = sub.add_parser("list", help="filters and datasets with availability")
    sp.add_argument("what", nargs="?", choices=["filters", "datasets", "all"], default="all")
    sp.add_argument("--pattern", default="*", help="fnmatch pattern on names, e.g. '*lior*'")
    sp.set_defaults(func=cmd_list)

    sp = sub.add_parser("describe", help="a filter's or dataset's parameters (default, unit, meaning) and card",
                        description="Every parameter with its default, type, unit and one-line meaning (from the "
                                    "class docstring), and the card: citation, official code, inputs, training "
                                    "data and the scans that chose its defaults (seen data).")
    sp.add_argument("name", help="registry name of a filter or dataset (see `snowbench list`)")
    sp.set_defaults(func=_describe)

    sp = sub.add_parser("run", help="run filters on datasets and print the table",
                        description="Run filters × datasets; write results/runs/<run-id>/ and print the table.",
                        epilog=RUN_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sp.add_argument("--filters", help="comma-separated filter names (default: every available built-in filter; "
                                      "'all-installed' adds third-party plugins)")
    sp.add_argument("--dataset", help="comma-separated dataset names (default: synthetic-default)")
    sp.add_argument("--data-root", action="append", metavar="[NAME=]PATH",
                    help="dataset root folder (passed as root=...); with several datasets give each as NAME=PATH "
                         "(repeatable)")
    sp.add_argument("--dataset-param", action="append", metavar="KEY=VALUE", help="dataset parameter, repeatable")
    sp.add_argument("--split", help="named split (dataset parameter split=), e.g. wads: train, val")
    sp.add_argument("--set", action="append", metavar="FILTER.PARAM=VALUE", help="filter parameter override, repeatable")
    sp.add_argument("--max-scans", type=_int_at_least(1), help="use only the first N scans of each dataset")
    sp.add_argument("--no-dedup", action="store_true", help="protocol: keep exact duplicate points (default: de-duplicate)")
    sp.add_argument("--no-cache", action="store_true", help="read every scan from its source files (no on-disk scan cache)")
    sp.add_argument("--out", help="directory of a new run (default: results/runs/<run-id>); must not hold a run")
    sp.add_argument("--resume", metavar="RUN_DIR", help="continue an interrupted run as stored (no other flag needed)")
    sp.add_argument("--runs-dir", default="results/runs", help="where new run directories go")
    add_executor_options(sp)
    sp.add_argument("--warmup", type=_int_at_least(0), help="untimed calls per work unit before timing (default 1)")
    sp.add_argument("--keep-arrays", type=_int_at_least(0), help="store masks/scores of the first K scans (default 1)")
    sp.add_argument("--no-scores", action="store_true", help="do not compute per-point scores")
    sp.add_argument("--seed", type=_int_at_least(0), help="seed for seeded filters (recorded in the manifest)")
    sp.add_argument("--allow-errors", action="store_true", help="exit 0 even if scans failed (default: exit 3)")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    add_table_options(sp)
    _add_history_options(sp)
    sp.set_defaults(func=cmd_run)

    sp = sub.add_parser("sweep", help="tune one filter's parameters on one split, evaluate the choice on another",
                        description="Grid, random or Optuna (--search optuna) search of one filter's parameters on --tune-split; the best "
                                    "configuration by --objective is then run on --eval-split (disjoint scans).",
                        epilog="example:\n  snowbench sweep dror --dataset wads --data-root ../shared/data/wads-mini "
                               "--tune-split train --eval-split val \\\n      --grid dror.radius_multiplier=2:4:0.5 "
                               "--grid dror.min_neighbors=2,3,4\n\n" + RUN_EPILOG,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    sp.add_argument("filter", nargs="?", help="registry name of the filter to tune")
    sp.add_argument("--grid", action="append", metavar="FILTER.PARAM=START:STOP:STEP|A,B,C",
                    help="grid axis (repeatable; STOP included when on the grid); with --trials: values to draw from")
    sp.add_argument("--range", action="append", metavar="FILTER.PARAM=LO:HI",
                    help="random or optuna search range (needs --trials; integers when LO and HI are integers)")
    sp.add_argument("--trials", type=_int_at_least(1), help="random search: draw N configurations (seeded by --seed); "
                    "optuna: N trials in all")
    sp.add_argument("--search", choices=["grid", "random", "optuna"], help="grid (default without --trials), random "
                    "(default with --trials) or optuna: trials asked in batches from an Optuna study (pip install 'snowbench[optuna]')")
    sp.add_argument("--sampler", default="tpe", choices=["tpe", "random", "qmc"], help="optuna's sampler (default tpe)")
    sp.add_argument("--batch-size", type=_int_at_least(1), default=4, help="optuna: trials asked and run together (default 4)")
    sp.add_argument("--tune-split", help="named split to choose the configuration on (e.g. wads: train)")
    sp.add_argument("--eval-split", help="named split to report the choice on (e.g. wads: val); disjoint from the tuning split")
    sp.add_argument("--objective", default="f1", help=_objective_help())
    sp.add_argument("--min-recall", type=float, help="only configurations with at least this recall on the tuning split")
    sp.add_argument("--average", choices=["pooled", "per-frame"], default="pooled",
                    help="objective over one confusion matrix of all points (default) or per frame")
    sp.add_argument("--dataset", help="dataset name (default: synthetic-default)")
    sp.add_argument("--data-root", action="append", metavar="[NAME=]PATH", help="dataset root folder (passed as root=...)")
    sp.add_argument("--dataset-param", action="append", metavar="KEY=VALUE", help="dataset parameter, repeatable")
    sp.add_argument("--max-scans", type=_int_at_least(1), help="use only the first N scans of each split")
    sp.add_argument("--warmup", type=_int_at_least(0), help="untimed calls per work unit before timing (default 1)")
    sp.add_argument("--seed", type=_int_at_least(0), help="seed of the random search or of optuna's sampler (recorded)")
    sp.add_argument("--out", help="directory of a new sweep (default: results/runs/sweep-FILTER-<time>)")
    sp.add_argument("--resume", metavar="SWEEP_DIR", help="continue an interrupted sweep as stored")
    sp.add_argument("--runs-dir", default="results/runs", help="where new sweep directories go")
    add_executor_options(sp)
    sp.add_argument("--allow-errors", action="store_true", help="exit 0 even if scans failed (default: exit 3)")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_history_options(sp)
    sp.set_defaults(func=cmd_sweep)

    sp = sub.add_parser("show", help="print a stored run's table",
                        description="Print a stored run's tables (derived from its records.csv; nothing reruns).")
    sp.add_argument("run", help="run directory or run id")
    sp.add_argument("--runs-dir", default="results/runs")
    add_table_options(sp, rows=True)
    sp.set_defaults(func=cmd_show)

    sp = sub.add_parser("check", help="run the conformance kit on a filter")
    sp.add_argument("filter")
    sp.add_argument("--param", action="append", metavar="KEY=VALUE")
    sp.set_defaults(func=cmd_check)

    from snowbench.registry import studies, trainers

    sp = sub.add_parser("train", help=f"train a learned filter ({', '.join(trainers.names()) or 'none installed'}); "
                                      "see `snowbench train METHOD --help`", add_help=False)
    sp.add_argument("method", nargs="?", default=None)
    sp.set_defaults(func=cmd_train, passthrough=True)

    sp = sub.add_parser("study", help=f"method studies ({', '.join(studies.names()) or 'none installed'}); "
                                      "see `snowbench study METHOD --help`", add_help=False)
    sp.add_argument("method", nargs="?", default=None)
    sp.set_defaults(func=cmd_study, passthrough=True)

    _add_history_parser(sub)

    for name in _delegated_commands():
        sp = sub.add_parser(name, help=_command_help(name), add_help=False)
        sp.set_defaults(delegate=name)
    return p


# ---- the run history (issue 23): its options, recording and command live in snowbench/history/cli.py
def _add_history_options(sp) -> None:
    from snowbench.history.cli import add_history_options

    add_history_options(sp)


def _add_history_parser(sub) -> None:
    from snowbench.history.cli import add_history_parser

    add_history_parser(sub)


def _record_history(args, run_dir) -> None:
    from snowbench.history.cli import record_after_run

    record_after_run(args, run_dir)


def _version_text() -> str:
    from snowbench import __version__

    return f"snowbench {__version__} (Python {sys.version.split()[0]})"


def _method_help(command: str, registry) -> str:
    """Help of ``snowbench train`` / ``study`` without a method: the methods and where their options are."""
    what = {"train": "train a learned filter's weights and write a checkpoint",
            "study": "run a paper study of a learned method"}[command]
    lines = [f"usage: snowbench {command} METHOD [options]", "", f"{what[0].upper()}{what[1:]}.", "",
             "methods:"]
    entries = registry.list(load=False)
    lines += [f"  {e.name:<12} ({e.distribution or e.origin})" for e in entries] or ["  (none installed)"]
    lines += ["", f"Each method parses its own options: `snowbench {command} METHOD --help`."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = bool(argv) and argv[0] in ("-v", "--verbose")
    cmd = argv[1:] if verbose else argv
    # Delegated commands parse their own arguments (and their own --help).
    if cmd and cmd[0] not in CORE_COMMANDS and not cmd[0].startswith("-") and cmd[0] in _delegated_commands():
        from snowbench.registry import commands

        return _guard(lambda: int(_plugin(commands, cmd[0], "command")(cmd[1:]) or 0), verbose)
    if cmd and cmd[0] in ("train", "study"):
        if len(cmd) < 2 or cmd[1] in ("-h", "--help"):
            from snowbench.registry import studies, trainers

            reg = trainers if cmd[0] == "train" else studies
            print(_method_help(cmd[0], reg), file=sys.stdout if len(cmd) >= 2 else sys.stderr)
            return 0 if len(cmd) >= 2 else 2
        ns = argparse.Namespace(method=cmd[1])
        fn = cmd_train if cmd[0] == "train" else cmd_study
        return _guard(lambda: fn(ns, cmd[2:]), verbose)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return _guard(lambda: args.func(args), args.verbose)


def _guard(fn, verbose: bool = False) -> int:
    """Run a command; an expected failure becomes one line on stderr and an exit status: the
    harness's own errors (snowbench.errors.SnowbenchError), ValueError and ImportError (bad
    input or a missing optional library, as plugins and readers report them) exit 2, the
    environment (OSError, MemoryError) 1 (a missing file 2). Anything else is a bug: an
    internal error, exit 70; ``-v`` prints the traceback of every error."""
    code = EXIT_USAGE
    try:
        return fn()
    except BrokenPipeError:
        # The reader of our output went away (`snowbench show RUN | head`): nothing to report
        # there; stop quietly and keep Python from complaining again at exit.
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return EXIT_ENV
    except (SnowbenchError, ValueError, ImportError) as exc:
        err, msg = exc, str(exc) or type(exc).__name__
    except OSError as exc:
        # Unwritable/full disk, not a directory, missing file: the environment, not the input.
        code = EXIT_USAGE if isinstance(exc, (FileNotFoundError, NotADirectoryError)) else EXIT_ENV
        where = f" ({exc.filename})" if getattr(exc, "filename", None) and str(exc.filename) not in str(exc) else ""
        err, msg = exc, f"{exc}{where}"
    except MemoryError as exc:
        err, code, msg = exc, EXIT_ENV, f"out of memory{f': {exc}' if str(exc) else ''}"
    except Exception as exc:  # noqa: BLE001 - a bug: said as one, not as bad input
        _traceback(exc, verbose)
        first = str(exc).splitlines()[0] if str(exc) else ""
        print(f"snowbench: internal error: {type(exc).__name__}{f': {first}' if first else ''} "
              f"(a bug; {'the traceback is above' if verbose else 'rerun with -v for the traceback'})", file=sys.stderr)
        return EXIT_INTERNAL
    _traceback(err, verbose)
    print(f"snowbench: error: {msg.splitlines()[0] if msg else 'failed'}", file=sys.stderr)
    return code


def _traceback(exc: BaseException, verbose: bool) -> None:
    """The traceback of ``exc``, under -v."""
    if verbose:
        import traceback

        traceback.print_exception(type(exc), exc, exc.__traceback__)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
