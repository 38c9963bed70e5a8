"""The argument parser: one function per command, the shared option groups of
:mod:`snowbench.cli.options`, and the registry's delegated subcommands."""

from __future__ import annotations

import argparse
import sys

from snowbench.cli.commands import _describe, cmd_check, cmd_list, cmd_run, cmd_show, cmd_study, cmd_train
from snowbench.cli.options import (
    RUN_EPILOG,
    _int_at_least,
    _objective_help,
    add_executor_options,
    add_shared_options,
    add_table_options,
)
from snowbench.cli.sweep import cmd_sweep

EPILOG = """examples:
  snowbench list
  snowbench describe dror                        # parameters (default, unit, meaning) and card
  snowbench run                                  # every available filter on the synthetic default
  snowbench run --filters dror,dsor --dataset wads --data-root ../shared/data/wads-mini
  snowbench run --filters dror --set dror.radius_multiplier=2.5 --max-scans 4
  snowbench show results/runs/<run-id>
  snowbench show results/runs/<run-id> --format md --metrics p,r,f1,f2,ms --sort f1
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


def build_parser() -> argparse.ArgumentParser:
    shadowing = _shadowing_commands()
    epilog = EPILOG + ("\nplugin commands that cannot run:\n" + "\n".join(shadowing) + "\n" if shadowing else "")
    p = argparse.ArgumentParser(prog="snowbench", description="Benchmark LiDAR snow-removal filters.",
                                epilog=epilog, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    p.add_argument("--version", action="version", version=_version_text())
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for add in (_add_list, _add_describe, _add_run, _add_sweep, _add_show, _add_check, _add_methods, _add_history):
        add(sub)
    for name in _delegated_commands():
        sp = sub.add_parser(name, help=_command_help(name), add_help=False)
        sp.set_defaults(delegate=name)
    return p


def _add_list(sub) -> None:
    sp = sub.add_parser("list", help="filters and datasets with availability")
    sp.add_argument("what", nargs="?", choices=["filters", "datasets", "all"], default="all")
    sp.add_argument("--pattern", default="*", help="fnmatch pattern on names, e.g. '*lior*'")
    sp.set_defaults(func=cmd_list)


def _add_describe(sub) -> None:
    sp = sub.add_parser("describe", help="a filter's or dataset's parameters (default, unit, meaning) and card",
                        description="Every parameter with its default, type, unit and one-line meaning (from the "
                                    "class docstring), and the card: citation, official code, inputs, training "
                                    "data and the scans that chose its defaults (seen data).")
    sp.add_argument("name", help="registry name of a filter or dataset (see `snowbench list`)")
    sp.set_defaults(func=_describe)


def _add_run(sub) -> None:
    sp = sub.add_parser("run", help="run filters on datasets and print the table",
                        description="Run filters × datasets; write results/runs/<run-id>/ and print the table.",
                        epilog=RUN_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sp.add_argument("--filters", help="comma-separated filter names (default: every available built-in filter; "
                                      "'all-installed' adds third-party plugins)")
    add_shared_options(sp, "run", "--dataset", "--data-root", "--dataset-param")
    sp.add_argument("--split", help="named split (dataset parameter split=), e.g. wads: train, val")
    sp.add_argument("--set", action="append", metavar="FILTER.PARAM=VALUE", help="filter parameter override, repeatable")
    add_shared_options(sp, "run", "--max-scans")
    sp.add_argument("--no-dedup", action="store_true", help="protocol: keep exact duplicate points (default: de-duplicate)")
    sp.add_argument("--no-cache", action="store_true", help="read every scan from its source files (no on-disk scan cache)")
    add_shared_options(sp, "run", "--out", "--resume", "--runs-dir")
    sp.add_argument("--retry-failed", action="store_true",
                    help="with --resume: rerun the units with a failed scan (also of a complete_with_errors run), keep the rest")
    add_executor_options(sp)
    add_shared_options(sp, "run", "--warmup")
    sp.add_argument("--keep-arrays", type=_int_at_least(0), help="store masks/scores of the first K scans (default 1)")
    sp.add_argument("--no-scores", action="store_true", help="do not compute per-point scores")
    add_shared_options(sp, "run", "--seed", "--allow-errors", "--quiet")
    add_table_options(sp)
    add_history_options(sp)
    sp.set_defaults(func=cmd_run)


def _add_sweep(sub) -> None:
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
    add_shared_options(sp, "sweep", "--dataset", "--data-root", "--dataset-param", "--max-scans", "--warmup", "--seed",
                       "--out", "--resume", "--runs-dir")
    add_executor_options(sp)
    add_shared_options(sp, "sweep", "--allow-errors", "--quiet")
    add_history_options(sp)
    sp.set_defaults(func=cmd_sweep)


def _add_show(sub) -> None:
    sp = sub.add_parser("show", help="print a stored run's table",
                        description="Print a stored run's tables (derived from its records.csv; nothing reruns).")
    sp.add_argument("run", help="run directory or run id")
    sp.add_argument("--runs-dir", default="results/runs")
    add_table_options(sp, rows=True)
    sp.set_defaults(func=cmd_show)


def _add_check(sub) -> None:
    sp = sub.add_parser("check", help="run the conformance kit on a filter")
    sp.add_argument("filter")
    sp.add_argument("--param", action="append", metavar="KEY=VALUE")
    sp.set_defaults(func=cmd_check)


def _add_methods(sub) -> None:
    """``train`` and ``study``: each METHOD parses its own options (registry groups)."""
    from snowbench.registry import studies, trainers

    sp = sub.add_parser("train", help=f"train a learned filter ({', '.join(trainers.names()) or 'none installed'}); "
                                      "see `snowbench train METHOD --help`", add_help=False)
    sp.add_argument("method", nargs="?", default=None)
    sp.set_defaults(func=cmd_train, passthrough=True)

    sp = sub.add_parser("study", help=f"method studies ({', '.join(studies.names()) or 'none installed'}); "
                                      "see `snowbench study METHOD --help`", add_help=False)
    sp.add_argument("method", nargs="?", default=None)
    sp.set_defaults(func=cmd_study, passthrough=True)


def _version_text() -> str:
    from snowbench import __version__

    return f"snowbench {__version__} (Python {sys.version.split()[0]})"


def _add_history(sub) -> None:
    """``snowbench history``: its parser lives with the history (snowbench/history/cli.py)."""
    from snowbench.history.cli import add_history_parser

    add_history_parser(sub)


def add_history_options(sp) -> None:
    """--history PATH / --no-history of run and sweep (snowbench/history/cli.py)."""
    from snowbench.history.cli import add_history_options as add

    add(sp)
