"""Command-line interface: a thin layer over the Python API.

Every command exits non-zero with a one-line reason on bad input (``snowbench: error: ...``).
The package: :mod:`~snowbench.cli.parser` (the parser, one function per command),
:mod:`~snowbench.cli.options` (option groups shared by commands), :mod:`~snowbench.cli.specs`
(flags to filter and dataset specs), :mod:`~snowbench.cli.commands` and
:mod:`~snowbench.cli.sweep` (the commands), :mod:`~snowbench.cli.guard` (exit statuses, the
error handler and the interrupted-run handler).
"""

from __future__ import annotations

import argparse
import logging
import sys

from snowbench.cli.commands import _plugin, cmd_check, cmd_list, cmd_run, cmd_show, cmd_study, cmd_train  # noqa: F401
from snowbench.cli.guard import (  # noqa: F401 - re-exported: the CLI's public and tested names
    EXIT_ENV,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_SCAN_ERRORS,
    EXIT_USAGE,
    CLIError,
    _guard,
)
from snowbench.cli.options import RUN_EPILOG, add_executor_options, add_shared_options, add_table_options  # noqa: F401
from snowbench.cli.parser import CORE_COMMANDS, EPILOG, _delegated_commands, build_parser  # noqa: F401
from snowbench.cli.specs import (  # noqa: F401 - re-exported: the names of the former cli.py
    RUN_DEFAULTS,
    _dataset_specs,
    _filter_specs,
    parse_kv,
    parse_overrides,
)
from snowbench.cli.sweep import cmd_sweep  # noqa: F401

__all__ = ["main", "build_parser", "CLIError"]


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


def console_main() -> int:
    """The ``snowbench`` command (and ``python -m snowbench.cli``): :func:`main`, then
    ``gc.freeze()``, so that the interpreter's exit does not walk every object of pandas, DuckDB
    and the rest with the cyclic collector once more (0.3-0.4 s of a ``snowbench run`` on the
    loaded 2-core development machine; the process ends right after, so nothing is kept)."""
    import gc

    code = main()
    gc.freeze()
    return code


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
