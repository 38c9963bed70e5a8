"""The executor registry: :data:`EXECUTORS` by kind, :func:`register_executor`,
:func:`make_executor` (what the CLI's ``--executor`` reads)."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

from snowbench.errors import ConfigError
from snowbench.executors.base import DEFAULT_TIMEOUT_S, Executor, ExecutorConfigError
from snowbench.executors.local import ProcessExecutor, SerialExecutor

__all__ = ["ExecutorKind", "EXECUTORS", "register_executor", "unregister_executor", "make_executor"]


@dataclass(frozen=True)
class ExecutorKind:
    """One entry of :data:`EXECUTORS`: how to build an executor of this kind.

    ``factory(jobs, timeout_s, **options)`` returns the :class:`Executor`; it receives only the
    ``options`` this kind declares, each as given (``None`` when not given), and raises
    :class:`ExecutorConfigError` for settings it cannot honour. ``help`` is one phrase for
    listings (``snowbench run --help``)."""

    name: str
    factory: Callable[..., Executor]
    help: str
    options: tuple[str, ...] = ()


def _serial(jobs: int, timeout_s: float | None) -> Executor:
    if int(jobs) != 1:
        raise ExecutorConfigError("the serial executor runs one unit at a time: use jobs=1, or kind='process'",
                                  "jobs", "serial")
    return SerialExecutor()


def _process(jobs: int, timeout_s: float | None) -> Executor:
    return ProcessExecutor(jobs, timeout_s)


def _dask(jobs: int, timeout_s: float | None, dask_scheduler=None, dask_workers=None, dask_retries=None) -> Executor:
    if dask_scheduler and dask_workers:
        raise ExecutorConfigError("give either dask_scheduler (an existing cluster) or dask_workers (a local one), not both",
                                  "scheduler_and_workers", "dask")
    if dask_scheduler and dask_retries is not None:
        raise ExecutorConfigError("dask_retries sets the retry limit of a local cluster; with dask_scheduler the "
                                  "scheduler's distributed.scheduler.allowed-failures applies (set it where it starts)",
                                  "retries_with_scheduler", "dask")
    if int(jobs) != 1:
        raise ExecutorConfigError("jobs is for the process executor; the dask executor's processes are dask_workers",
                                  "jobs", "dask")
    from snowbench.executors.dask_exec import DEFAULT_DASK_RETRIES, DaskExecutor  # asyncio and the rest: only for Dask

    return DaskExecutor(dask_scheduler, dask_workers or 2, timeout_s=timeout_s,
                        retries=DEFAULT_DASK_RETRIES if dask_retries is None else dask_retries)


#: The executors by kind, in the order listings show them; the first is the CLI's default.
#: Add one with :func:`register_executor`.
EXECUTORS: dict[str, ExecutorKind] = {e.name: e for e in (
    ExecutorKind("process", _process, "supervised worker processes, a crash or hang fails one unit only"),
    ExecutorKind("serial", _serial, "in this process, no isolation or timeout"),
    ExecutorKind("dask", _dask, "one task per unit on a Dask cluster (pip install 'snowbench[dask]')",
                 ("dask_scheduler", "dask_workers", "dask_retries")),
)}


def register_executor(name: str, factory: Callable[..., Executor], help: str, options: tuple[str, ...] = ()) -> ExecutorKind:
    """Add an executor kind: :func:`make_executor` builds it and ``snowbench run/sweep
    --executor NAME`` offers it (parsers built after this call). See :class:`ExecutorKind` for
    ``factory``, ``help`` and ``options``; ValueError when ``name`` is taken."""
    if name in EXECUTORS:
        raise ConfigError(f"executor {name!r} is already registered")
    if not re.fullmatch(r"[a-z][a-z0-9_-]*", name):
        raise ConfigError(f"executor name {name!r}: use lower-case letters, digits, '-' and '_'")
    entry = ExecutorKind(name, factory, str(help), tuple(options))
    EXECUTORS[name] = entry
    return entry


def unregister_executor(name: str) -> ExecutorKind:
    """Remove an executor kind added by :func:`register_executor` (KeyError when unknown)."""
    return EXECUTORS.pop(name)


def make_executor(jobs: int = 1, *, kind: str = "process", timeout_s: float | None = DEFAULT_TIMEOUT_S,
                  **options) -> Executor:
    """An executor of ``kind`` (a key of :data:`EXECUTORS`: ``"serial"`` in-process,
    ``"process"`` supervised workers, ``"dask"`` a ``LocalCluster`` of ``dask_workers``
    processes or the scheduler at ``dask_scheduler``, with ``dask_retries``). Options left
    ``None`` count as not given; one that ``kind`` does not take raises
    :class:`ExecutorConfigError` (code ``"foreign_options"``), as does an unknown ``kind``
    (code ``"unknown"``)."""
    entry = EXECUTORS.get(kind)
    if entry is None:
        raise ExecutorConfigError(f"unknown executor {kind!r}; choose {', '.join(EXECUTORS)}", "unknown", kind)
    given = {k: v for k, v in options.items() if v is not None}
    foreign = [k for k in given if k not in entry.options]
    if foreign:
        owners = [e.name for e in EXECUTORS.values() if set(foreign) <= set(e.options)]
        raise ExecutorConfigError(f"executor {kind!r} takes no option {', '.join(foreign)}"
                                  + (f" (options of kind={owners[0]!r})" if owners else ""), "foreign_options", kind)
    return entry.factory(jobs, timeout_s, **{k: options.get(k) for k in entry.options})

