"""Exit statuses, the command-line error type, and the one place that turns an exception into
an exit status (:func:`_guard`) or an interrupted run into its resume command (:func:`interrupted`)."""

from __future__ import annotations

import os
import shlex
import sys

from snowbench.errors import SnowbenchError


class CLIError(SnowbenchError):
    """Bad command-line input; printed as one line."""


EXIT_OK, EXIT_ENV, EXIT_USAGE, EXIT_SCAN_ERRORS, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_INTERNAL = 70  # a bug in snowbench or a plugin (sysexits' EX_SOFTWARE)
EXIT_NO_CANDIDATE = 5  # sweep: nothing failed, but no configuration met --min-recall on the tuning split
EXIT_LOST = 75  # the executor's cluster failed mid-run; resume later (sysexits' EX_TEMPFAIL)


def _guard(fn, verbose: bool = False) -> int:
    """Run a command; an expected failure becomes one line on stderr and an exit status: the
    harness's own errors (:class:`snowbench.errors.SnowbenchError` and its subclasses: bad
    input, a missing optional library, a state the harness refuses) exit 2, the environment
    (OSError, MemoryError) 1 (a missing file 2), a module that is not installed
    (ModuleNotFoundError) 2. Anything else -- a builtin ``ValueError``, ``TypeError`` or
    ``ImportError`` included -- is a bug: an internal error, exit 70; ``-v`` prints the
    traceback of every error."""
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
    except SnowbenchError as exc:
        err, msg = exc, str(exc) or type(exc).__name__
    except ModuleNotFoundError as exc:
        # An optional library that is not installed (a plugin's torch): the environment, not a bug.
        err, msg = exc, f"{exc} (a library this command needs is not installed)"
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


def interrupted(exc, command: str, path) -> int:
    """What every interrupted command says (``exc``: a :class:`snowbench.runner.RunInterrupted`):
    how many work units are kept and the command that continues ``path``; exit 130 (Ctrl-C), or
    75 when the executor's cluster failed (``exc.lost``: its reason, printed first)."""
    lost = getattr(exc, "lost", None)
    if lost:
        print(f"snowbench: error: {lost}", file=sys.stderr)
    print(f"snowbench: interrupted; {exc.n_done} of {exc.n_units} work units are kept. Continue with:\n"
          f"  snowbench {command} --resume {shlex.quote(str(path))}", file=sys.stderr)
    return EXIT_LOST if lost else EXIT_INTERRUPTED


def _traceback(exc: BaseException, verbose: bool) -> None:
    """The traceback of ``exc``, under -v."""
    if verbose:
        import traceback

        traceback.print_exception(type(exc), exc, exc.__traceback__)
