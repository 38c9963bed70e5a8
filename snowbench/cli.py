"""Command-line interface: a thin layer over the Python API.

Every command exits non-zero with a one-line reason on bad input (``snowbench: error: ...``).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from pathlib import Path

__all__ = ["main"]

EPILOG = """examples:
  snowbench list
  snowbench run                                  # every available filter on the synthetic default
  snowbench run --filters dror,dsor --dataset wads --data-root ../shared/data/wads-mini
  snowbench run --filters dror --set dror.radius_multiplier=2.5 --max-scans 4
  snowbench show results/runs/<run-id>
"""

# Subcommands implemented next to their feature; dispatched lazily so that `snowbench list`
# never imports torch. name -> ("module:function", help)
DELEGATED = {
    "synth": ("snowbench.datasets.synthetic:synth_main", "write synthetic snowfall scans (SemanticKITTI layout)"),
    "report": ("snowbench.report.cli:report_main", "Markdown/HTML/CSV/LaTeX report of stored runs"),
    "compare": ("snowbench.report.cli:compare_main", "metric-drift check of a run against a baseline"),
    "pseudolabels": ("liornet.cli:pseudolabels_main", "LIORNet pseudo-label cascade of one scan"),
}
TRAINERS = {
    "lisnownet": "snowbench.filters.lisnownet_train:train_main",
    "liornet": "liornet.train:train_main",
}
STUDIES = {"liornet": "liornet.cli:study_main"}


class CLIError(Exception):
    """Bad command-line input; printed as one line."""


def _load(target: str):
    mod, _, fn = target.partition(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as exc:
        raise CLIError(f"this command is unavailable: {mod}.{fn} could not be loaded ({exc})") from None


def _parse_value(text: str):
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def parse_overrides(items: list[str]) -> dict[str, dict]:
    """``["dror.radius_multiplier=2.5", ...]`` → ``{"dror": {"radius_multiplier": 2.5}}``."""
    out: dict[str, dict] = {}
    for item in items:
        key, eq, value = item.partition("=")
        name, dot, param = key.partition(".")
        if not eq or not dot or not name or not param or not value.strip():
            raise CLIError(f"malformed parameter {item!r}: expected FILTER.PARAM=VALUE, e.g. dror.radius_multiplier=2.5")
        out.setdefault(name, {})[param] = _parse_value(value)
    return out


def parse_kv(items: list[str], what: str) -> dict:
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise CLIError(f"malformed {what} {item!r}: expected KEY=VALUE")
        out[key] = _parse_value(value)
    return out


def _progress(quiet: bool):
    """The shared progress helper; ``--quiet`` silences it, CI and non-TTY output too."""
    import functools

    from snowbench.progress import progress

    return functools.partial(progress, quiet=True if quiet else None)


# ---- commands ------------------------------------------------------------------------------
def cmd_list(args) -> int:
    from snowbench.registry import datasets, filters

    kinds = [args.what] if args.what != "all" else ["filters", "datasets"]
    for kind in kinds:
        reg = filters if kind == "filters" else datasets
        print(f"{kind}:")
        for e in reg.list(args.pattern):
            if e.available:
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


def _filter_specs(args):
    from snowbench.registry import filters as reg
    from snowbench.runner import FilterSpec

    overrides = parse_overrides(args.set or [])
    if args.filters:
        names = [n.strip() for n in args.filters.split(",") if n.strip()]
        for n in names:
            reg.entry(n)  # unknown name → suggestion
            reg.get(n)    # unavailable → its import error
    else:
        names = [e.name for e in reg.list() if e.available]
        skipped = [e for e in reg.list() if not e.available]
        for e in skipped:
            print(f"note: skipping unavailable filter {e.name}: {e.error}", file=sys.stderr)
    unknown = set(overrides) - set(names)
    if unknown:
        raise CLIError(f"--set names filter(s) not in this run: {', '.join(sorted(unknown))} (run has: {', '.join(names)})")
    specs = []
    for n in names:
        params = dict(overrides.get(n, {}))
        cls = reg.get(n)
        if args.seed is not None and "seed" in cls._param_names() and "seed" not in params:
            params["seed"] = args.seed
        specs.append(FilterSpec.of(n, **params))
    return specs


def _dataset_specs(args):
    from snowbench.registry import datasets as reg
    from snowbench.runner import DatasetSpec

    names = [n.strip() for n in (args.dataset or "").split(",") if n.strip()]
    if not names:
        names = ["synthetic-default" if "synthetic-default" in reg else "toy"]
    params = parse_kv(args.dataset_param or [], "dataset parameter")
    if args.data_root is not None:
        root = Path(args.data_root)
        if not root.exists():
            raise CLIError(f"dataset path {root} does not exist")
        params["root"] = str(root)
    if args.no_dedup:
        params["dedup"] = False
    specs = []
    for n in names:
        reg.entry(n)
        cls = reg.get(n)
        accepted = set(cls._param_names())
        bad = set(params) - accepted
        if bad:
            raise CLIError(f"dataset {n!r} takes no parameter(s) {', '.join(sorted(bad))}; it takes: {', '.join(sorted(accepted)) or '(none)'}")
        specs.append(DatasetSpec.of(n, **params))
    return specs


def cmd_run(args) -> int:
    from snowbench.results import load_run
    from snowbench.runner import make_executor, run_benchmark
    from snowbench.tables import format_summary

    run_dir = args.resume or args.out
    if args.no_cache:
        os.environ["SNOWBENCH_NO_CACHE"] = "1"  # read by snowbench.cache, inherited by worker processes
    fspecs = _filter_specs(args)
    dspecs = _dataset_specs(args)
    try:
        path = run_benchmark(
            fspecs, dspecs, runs_dir=args.runs_dir, run_dir=run_dir, executor=make_executor(args.jobs),
            max_scans=args.max_scans, keep_arrays=args.keep_arrays, warmup=args.warmup,
            scores=not args.no_scores, seed=args.seed or 0, progress=_progress(args.quiet),
        )
    except KeyboardInterrupt:
        print("snowbench: interrupted; finished work units are kept — rerun with --resume RUN_DIR", file=sys.stderr)
        return 130
    run = load_run(path)
    print(format_summary(run.summary()))
    errs = run.manifest.get("n_errors", 0)
    if errs:
        print(f"\nwarning: {errs} scan(s) failed; see the 'error' column of {path / 'records.csv'}", file=sys.stderr)
        for unit, msg in list(run.manifest.get("failed_units", {}).items())[:5]:
            print(f"  {unit}: {msg}", file=sys.stderr)
    print(f"\nrun directory: {path}")
    return 1 if errs and args.strict else 0


def cmd_show(args) -> int:
    from snowbench.results import load_run
    from snowbench.tables import format_summary

    run = load_run(args.run, runs_dir=args.runs_dir)
    m = run.manifest
    print(f"run {run.run_id} ({m.get('status')}), started {m.get('started_at')}, git {str((m.get('git') or {}).get('commit'))[:10]}"
          f"{' (dirty)' if (m.get('git') or {}).get('dirty') else ''}")
    print(format_summary(run.summary()))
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
    if args.method not in TRAINERS:
        raise CLIError(f"unknown method {args.method!r} to train; choose from {', '.join(TRAINERS)}")
    return int(_load(TRAINERS[args.method])(rest) or 0)


def cmd_study(args, rest) -> int:
    if args.method not in STUDIES:
        raise CLIError(f"no studies for {args.method!r}; choose from {', '.join(STUDIES)}")
    return int(_load(STUDIES[args.method])(rest) or 0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="snowbench", description="Benchmark LiDAR snow-removal filters.",
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    sp = sub.add_parser("list", help="filters and datasets with availability")
    sp.add_argument("what", nargs="?", choices=["filters", "datasets", "all"], default="all")
    sp.add_argument("--pattern", default="*", help="fnmatch pattern on names, e.g. '*lior*'")
    sp.set_defaults(func=cmd_list)

    sp = sub.add_parser("run", help="run filters on datasets and print the table",
                        description="Run filters × datasets; write results/runs/<run-id>/ and print the table.")
    sp.add_argument("--filters", help="comma-separated filter names (default: every available filter)")
    sp.add_argument("--dataset", help="comma-separated dataset names (default: synthetic-default)")
    sp.add_argument("--data-root", help="dataset root folder (passed as root=...)")
    sp.add_argument("--dataset-param", action="append", metavar="KEY=VALUE", help="dataset parameter, repeatable")
    sp.add_argument("--set", action="append", metavar="FILTER.PARAM=VALUE", help="filter parameter override, repeatable")
    sp.add_argument("--max-scans", type=int, help="use only the first N scans of each dataset")
    sp.add_argument("--no-dedup", action="store_true", help="protocol: keep exact duplicate points (default: de-duplicate)")
    sp.add_argument("--no-cache", action="store_true", help="read every scan from its source files (no on-disk scan cache)")
    sp.add_argument("--out", help="run directory (default: results/runs/<run-id>)")
    sp.add_argument("--resume", metavar="RUN_DIR", help="resume an interrupted run (same filters and datasets)")
    sp.add_argument("--runs-dir", default="results/runs", help="where new run directories go")
    sp.add_argument("--jobs", type=int, default=1, help="worker processes (timings: use 1)")
    sp.add_argument("--warmup", type=int, default=1, help="untimed calls per work unit before timing")
    sp.add_argument("--keep-arrays", type=int, default=1, help="store masks/scores of the first K scans")
    sp.add_argument("--no-scores", action="store_true", help="do not compute per-point scores")
    sp.add_argument("--seed", type=int, help="seed for seeded filters (recorded in the manifest)")
    sp.add_argument("--strict", action="store_true", help="exit 1 if any scan failed")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    sp.set_defaults(func=cmd_run)

    sp = sub.add_parser("show", help="print a stored run's table")
    sp.add_argument("run", help="run directory or run id")
    sp.add_argument("--runs-dir", default="results/runs")
    sp.set_defaults(func=cmd_show)

    sp = sub.add_parser("check", help="run the conformance kit on a filter")
    sp.add_argument("filter")
    sp.add_argument("--param", action="append", metavar="KEY=VALUE")
    sp.set_defaults(func=cmd_check)

    sp = sub.add_parser("train", help="train a learned filter (lisnownet, liornet); see `snowbench train METHOD --help`",
                        add_help=False)
    sp.add_argument("method", nargs="?", default=None)
    sp.set_defaults(func=cmd_train, passthrough=True)

    sp = sub.add_parser("study", help="paper studies (liornet config|ablation); see `snowbench study liornet --help`",
                        add_help=False)
    sp.add_argument("method", nargs="?", default=None)
    sp.set_defaults(func=cmd_study, passthrough=True)

    for name, (_, help_) in DELEGATED.items():
        sp = sub.add_parser(name, help=help_, add_help=False)
        sp.set_defaults(delegate=name)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # Delegated commands parse their own arguments (and their own --help).
    if argv and argv[0] in DELEGATED:
        return _guard(lambda: int(_load(DELEGATED[argv[0]][0])(argv[1:]) or 0))
    if argv and argv[0] in ("train", "study"):
        if len(argv) < 2 or argv[1] in ("-h", "--help"):
            table = TRAINERS if argv[0] == "train" else STUDIES
            print(f"usage: snowbench {argv[0]} METHOD [options]  (METHOD: {', '.join(table)}; "
                  f"`snowbench {argv[0]} METHOD --help` for options)")
            return 0 if len(argv) >= 2 else 2
        ns = argparse.Namespace(method=argv[1])
        fn = cmd_train if argv[0] == "train" else cmd_study
        return _guard(lambda: fn(ns, argv[2:]))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return _guard(lambda: args.func(args))


def _guard(fn) -> int:
    from snowbench.base import FilterParamError, MissingInputError
    from snowbench.registry import DuplicateNameError, UnknownNameError

    try:
        return fn()
    except CLIError as exc:
        msg = str(exc)
    except (UnknownNameError, DuplicateNameError, FilterParamError, MissingInputError) as exc:
        msg = str(exc)
    except (ValueError, TypeError, KeyError, ImportError, FileNotFoundError, NotADirectoryError, PermissionError, RuntimeError) as exc:
        msg = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    print(f"snowbench: error: {msg.splitlines()[0] if msg else 'failed'}", file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
