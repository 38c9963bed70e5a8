"""The ``snowbench`` command's entry point: for a plain ``snowbench run``, start the process
executor's worker first, then import the CLI.

A worker process takes about 1.3 s to start on a 2-core machine (interpreter, imports, numba's
start-up); the CLI's own imports (numpy, pandas later, the registries) take 0.3-0.4 s more in
the coordinator. Started from here, before the CLI's imports (``import snowbench`` imports
nothing heavy), the worker starts on the other core meanwhile instead of after them. The CLI
then builds its executor as always; :meth:`snowbench.executors.local.ProcessExecutor.start`
takes this worker (:func:`take_worker`) instead of spawning one, when the run is what was
guessed here from the arguments: the process executor with one job, the unit function
:func:`snowbench.runner.run_unit`. Anything else (another command, ``--executor``, ``--jobs``
other than 1, an abbreviated option that might be either, ``--help``, an address-space limit,
``SNOWBENCH_EARLY_WORKER=0``) starts nothing here; a worker no executor took (the CLI refused
the run) is a daemon process, which multiprocessing terminates when the command exits. Only
this module and the standard library run before the worker is spawned.
"""

from __future__ import annotations

import os
import sys

_EARLY: list = []  # the (process, connection) started here, until the executor takes it


def console_main() -> int:
    """The ``snowbench`` command: :func:`snowbench.cli.console_main`, a worker started first when
    :func:`wants_worker` says the arguments ask for one."""
    if wants_worker(sys.argv[1:]):
        _start_worker()
    from snowbench.cli import console_main as cli_main

    return cli_main()


def wants_worker(argv: list[str]) -> bool:
    """True for ``snowbench [-v] run ...`` with the default process executor and one job, no
    ``--help``, no address-space limit and ``SNOWBENCH_EARLY_WORKER`` not ``0``. Options that
    argparse would take as abbreviations of ``--executor`` or ``--jobs`` count as not."""
    if os.environ.get("SNOWBENCH_EARLY_WORKER", "").strip() == "0" or _address_space_limited():
        return False
    args = list(argv)
    if args[:1] in (["-v"], ["--verbose"]):
        args = args[1:]
    if args[:1] != ["run"]:
        return False
    executor, jobs, rest = "process", "1", args[1:]
    for i, a in enumerate(rest):
        name, eq, value = a.partition("=")
        if name in ("-h", "--help"):
            return False
        if name in ("--executor", "--jobs"):
            value = value if eq else (rest[i + 1] if i + 1 < len(rest) else "")
            executor, jobs = (value, jobs) if name == "--executor" else (executor, value)
        elif name.startswith(("--ex", "--jo")):  # an abbreviation argparse may expand: do not guess
            return False
    return executor == "process" and jobs.strip() == "1"


def _address_space_limited() -> bool:
    """An address-space limit (``ulimit -v``): the executor spawns those workers with their own
    environment (``executors.local._spawn_env``), so none is started here."""
    try:
        import resource

        return resource.getrlimit(resource.RLIMIT_AS)[0] != resource.RLIM_INFINITY
    except (ImportError, OSError, ValueError):
        return True


def _start_worker() -> None:
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    conn, child = ctx.Pipe(duplex=True)
    proc = ctx.Process(target=_worker, args=(child, os.getpid()), daemon=True)
    proc.start()
    child.close()  # so that a dead worker reads as EOF here
    _EARLY[:] = [(proc, conn)]


def _worker(conn, parent_pid: int) -> None:
    """The worker process: the process executor's worker loop for ``run_unit``, one job, waiting
    for the list of modules to preload (``executors.local._worker_main`` with ``preload=None``)."""
    from snowbench.executors.local import _worker_main
    from snowbench.runner import run_unit

    _worker_main(conn, run_unit, 1, None, parent_pid)


def take_worker(fn):
    """The (process, connection) started here, once, for ``fn`` =
    :func:`snowbench.runner.run_unit` while it is alive; else None."""
    if not _EARLY or getattr(fn, "__module__", None) != "snowbench.runner" or getattr(fn, "__name__", None) != "run_unit":
        return None
    proc, conn = _EARLY.pop()
    return (proc, conn) if proc.is_alive() else None
