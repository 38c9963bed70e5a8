"""``snowbench sweep``: the flags of a sweep to :func:`snowbench.sweep.run_sweep`."""

from __future__ import annotations

import sys
from pathlib import Path

from snowbench.cli.commands import record_history
from snowbench.cli.guard import EXIT_NO_CANDIDATE, EXIT_OK, EXIT_SCAN_ERRORS, CLIError, interrupted
from snowbench.cli.options import _executor, _progress
from snowbench.cli.specs import _dataset_specs

#: The CLI's words for the search spaces snowbench.sweep.search_space refuses, by code.
_SEARCH_MESSAGES = {
    "ranges_need_trials": "--range needs --trials N (random or optuna search); a grid takes --grid START:STOP:STEP",
    "empty": "give the search space: --grid FILTER.PARAM=START:STOP:STEP or =A,B,C (repeatable), "
             "or --range FILTER.PARAM=LO:HI with --trials N",
}


def cmd_sweep(args) -> int:
    """Tune one filter on --tune-split, evaluate the choice on --eval-split (snowbench.sweep)."""
    from snowbench.runner import RunInterrupted
    from snowbench.sweep import run_sweep

    if args.resume and args.out:
        raise CLIError("give either --out (a new sweep) or --resume SWEEP_DIR (continue one), not both")
    if args.resume and (args.filter or args.grid or args.range or args.trials or args.tune_split or args.eval_split):
        raise CLIError("--resume continues a sweep as stored; give no filter, search space or splits with it")
    kw = {} if args.resume else _new_sweep(args)
    executor = _executor(args)
    try:
        if kw:
            executor.check_specs([], [kw["dataset"]])
        with executor:
            res = run_sweep(resume=args.resume, executor=executor, progress=_progress(args.quiet), **kw)
    except RunInterrupted as exc:
        return interrupted(exc, "sweep", args.resume or kw.get("out"))
    return _print_sweep(res, args)


def _new_sweep(args) -> dict:
    """run_sweep's keywords of a new sweep: filter, dataset, splits, search space, objective."""
    from snowbench.registry import filters as reg
    from snowbench.sweep import SearchSpaceError, parse_objective, search_space

    if not args.filter:
        raise CLIError("name the filter to tune, e.g. `snowbench sweep dror --grid dror.radius_multiplier=2:4:0.5 ...`")
    if not (args.tune_split and args.eval_split):
        raise CLIError("a sweep needs --tune-split and --eval-split (named splits of the dataset, e.g. train and val)")
    reg.entry(args.filter)
    reg.get(args.filter)
    try:
        configs, search = search_space(args.filter, grid=args.grid, ranges=args.range, trials=args.trials,
                                       seed=args.seed or 0, options=("--grid", "--range"), search=args.search,
                                       sampler=args.sampler, batch_size=args.batch_size)
    except SearchSpaceError as exc:
        raise CLIError(_SEARCH_MESSAGES.get(exc.code, str(exc))) from None
    if args.min_recall is not None and not 0.0 <= args.min_recall <= 1.0:
        raise CLIError(f"--min-recall must be between 0 and 1, got {args.min_recall}")
    objective = parse_objective(args.objective, average=args.average, min_recall=args.min_recall)
    if args.dataset and "," in args.dataset:
        raise CLIError("a sweep tunes on one dataset; --dataset takes one name")
    if args.dataset_param and any(p.split("=", 1)[0].strip() == "split" for p in args.dataset_param):
        raise CLIError("give the splits with --tune-split and --eval-split, not --dataset-param split=")
    args.split = None
    args.no_dedup = getattr(args, "no_dedup", False)
    dataset = _dataset_specs(args)[0]
    return dict(filter_name=args.filter, dataset=dataset, tune_split=args.tune_split, eval_split=args.eval_split,
                configs=configs, search=search, objective=objective, out=args.out or _default_sweep_dir(args),
                max_scans=args.max_scans, warmup=1 if args.warmup is None else args.warmup, seed=args.seed or 0)


def _print_sweep(res, args) -> int:
    """The frontier, the choice and its held-out table; the exit status of the sweep."""
    from snowbench.results import load_run
    from snowbench.tables import dataset_titles, format_summary

    print((res.path / "frontier.txt").read_text())
    if res.chosen is None:
        return _nothing_chosen(res)
    c = res.spec["chosen"]
    print(*(f"snowbench: warning: {w}\n" for w in res.spec.get("edge_warnings", [])), sep="", end="", file=sys.stderr)
    print(f"chosen: {res.spec['filter']} {c['params'] or '(defaults)'} ({c['filter_key']}), "
          f"objective {c['objective_on_tune']:.3f} on split {res.spec['tune_split']!r}")
    dkey = res.spec["filter_keys"][res.spec["default_index"]]
    who = f"{c['filter_key']} = chosen" + (f", {dkey} = defaults" if dkey != c["filter_key"] else " (= defaults)")
    print(f"\nheld-out evaluation on split {res.spec['eval_split']!r} ({who}):")
    record_history(args, res.eval_run)  # the held-out evaluation run goes into the history
    run = load_run(res.eval_run)
    print(format_summary(run.summary(), dataset_titles(run.manifest.get("datasets")), run.manifest.get("filters")))
    print(f"\nsweep directory: {res.path}  (plots in {res.path / 'plots'})")
    if res.n_errors and not args.allow_errors:
        print(f"error: {res.n_errors} scan result(s) failed (see the records.csv of {res.path / 'tune'} and "
              f"{res.path / 'eval'})", file=sys.stderr)
        return EXIT_SCAN_ERRORS
    return EXIT_OK


def _nothing_chosen(res) -> int:
    """No configuration qualified: exit 5 when some configuration ran without failed scans and
    only ``--min-recall`` ruled it out, else exit 3 (failed scans)."""
    min_recall = res.spec["objective"].get("min_recall")
    df = res.frontier
    clean = df[(df["n_errors"] == 0) & (df["n_scans"] > 0) & df["objective"].notna()] if len(df) else df
    if min_recall is not None and len(clean):
        print(f"snowbench: error: no configuration reached recall >= {min_recall:g} on the tuning split "
              f"(the highest was {clean['recall'].max():.3f}; no scan failed); nothing to evaluate "
              f"(see {res.path / 'frontier.csv'})", file=sys.stderr)
        return EXIT_NO_CANDIDATE
    why = f" with recall >= {min_recall:g}" if min_recall is not None else ""
    print(f"snowbench: error: no configuration without failed scans{why} on the tuning split; nothing to "
          f"evaluate (see {res.path / 'frontier.csv'})", file=sys.stderr)
    return EXIT_SCAN_ERRORS


def _default_sweep_dir(args) -> str:
    import datetime as dt

    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return str(Path(args.runs_dir) / f"sweep-{args.filter}-{stamp}")
