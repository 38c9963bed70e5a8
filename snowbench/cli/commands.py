"""The core commands: list, describe, run, show, check, train, study (sweep: :mod:`snowbench.cli.sweep`)."""

from __future__ import annotations

import sys

from snowbench.cli.guard import EXIT_OK, EXIT_SCAN_ERRORS, CLIError, interrupted
from snowbench.cli.options import _executor, _progress
from snowbench.cli.specs import _missing_dependency, _resolved_invocation, parse_kv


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


def cmd_run(args) -> int:
    from snowbench.results import load_run
    from snowbench.runner import RunInterrupted, run_benchmark, run_unit

    if args.resume and args.out:
        raise CLIError("give either --out (a new run) or --resume RUN_DIR (continue one), not both")
    if getattr(args, "retry_failed", False) and not args.resume:
        raise CLIError("--retry-failed needs --resume RUN_DIR (the run whose failed units to rerun)")
    _table_options(args)  # a bad --metrics is named before any work
    executor = _executor(args)
    try:
        with executor:
            if executor.kind == "process":  # its worker starts now; the filters' modules follow
                executor.start(run_unit, preload=None)
            inv = _resolved_invocation(args)
            _start_workers(executor, inv["filters"], run_unit)
            path = run_benchmark(
                inv["filters"], inv["datasets"], runs_dir=args.runs_dir, run_dir=args.resume or args.out,
                resume=bool(args.resume), executor=executor, max_scans=inv["max_scans"],
                keep_arrays=inv["keep_arrays"], warmup=inv["warmup"], scores=inv["scores"], seed=inv["seed"],
                progress=_progress(args.quiet), cache=not args.no_cache, retry_failed=getattr(args, "retry_failed", False),
            )
    except RunInterrupted as exc:
        return interrupted(exc, "run", exc.run_dir)
    run = load_run(path)
    record_history(args, run)  # the run history (snowbench/history/cli.py)
    print(_summary_text(run, args))
    errs = int(run.manifest.get("n_errors", 0))
    if errs:
        print(_error_summary(run, path), file=sys.stderr)
    print(f"\nrun directory: {path}  ({run.manifest.get('status')})", file=sys.stderr if args.format in ("csv", "json") else sys.stdout)
    return EXIT_SCAN_ERRORS if errs and not args.allow_errors else EXIT_OK


def _start_workers(executor, filter_specs, unit_fn) -> None:
    """Send the process executor's workers (started before the run was resolved) the filters'
    modules to preload (and numba's start-up when a filter uses numba:
    :func:`snowbench.plan.worker_preload`), so that their start-up overlaps the rest of the
    coordinator's set-up; pre-flight's own ``start`` call then finds them started. An unknown
    or broken filter is left to pre-flight (whose ``start`` call sends the list then)."""
    if executor.kind != "process":
        return
    from snowbench.plan import worker_preload
    from snowbench.registry import filters

    try:
        classes = [filters.get(spec.name) for spec in filter_specs]
    except Exception:  # noqa: BLE001 - pre-flight names it
        return
    executor.start(unit_fn, preload=worker_preload(classes))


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


def _table_options(args):
    """Columns of --metrics/--beta, checked before any work (a one-line error otherwise)."""
    from snowbench.tables import parse_columns

    beta = getattr(args, "beta", None)
    if beta is not None and not beta >= 0:
        raise CLIError(f"--beta must be >= 0, got {beta}")
    cols = parse_columns(getattr(args, "metrics", None), beta, option="--metrics")
    if getattr(args, "sort", None):
        parse_columns(args.sort, option="--sort")
    return cols


def _summary_text(run, args) -> str:
    """The run's tables in --format, with --metrics/--beta columns, --sort and (show) --filters."""
    from snowbench.tables import dataset_titles, format_summary, row_labels, select_rows, summary_metrics

    cols = _table_options(args)
    summary = run.summary(metrics=summary_metrics(cols))
    rows = getattr(args, "rows", None)
    if rows and summary is not None and len(summary):  # a --filters name that matches no row, in flags
        select_rows(summary, rows, row_labels(summary, run.manifest.get("filters")), option="--filters")
    return format_summary(summary, dataset_titles(run.manifest.get("datasets")), run.manifest.get("filters"),
                          fmt=getattr(args, "format", None) or "table", columns=cols, sort=getattr(args, "sort", None),
                          select=rows)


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


def record_history(args, run_dir) -> None:
    """Record a finished run (a path or a loaded RunResult) in the history unless --no-history
    (a failure is a warning only)."""
    from snowbench.history.cli import record_after_run

    record_after_run(args, run_dir)
