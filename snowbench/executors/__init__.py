"""Executors: where work units run.

One interface, :meth:`Executor.map_unordered`, behind which

- :class:`SerialExecutor` runs units one after another in the coordinating process: no
  isolation and no timeout, nothing between the filter and the clock but the timing call;
- :class:`ProcessExecutor` runs them in supervised worker processes (``spawn``): a unit whose
  worker hangs past the per-scan timeout, calls ``os._exit``, segfaults or is killed for
  memory is reported as that unit's failure (filter, scan, signal or exit code named), the
  worker is replaced, and every other unit still runs. This is the default of ``snowbench run``;
- :class:`DaskExecutor` runs each unit as one task on a Dask cluster (a ``LocalCluster`` it
  starts, or an existing scheduler): results stream back with ``as_completed``, a unit whose
  worker died is rerun by the scheduler up to a stated number of times, and workers refuse to
  run when their snowbench code or their view of the data differs from the coordinator's.
  Needs the extra ``snowbench[dask]``; ``distributed`` is imported only when it is used.

Workers never write files: they *return* :class:`UnitResult` objects and the
coordinator alone writes the run directory. A unit function takes ``(unit, on_scan=None)`` and
calls ``on_scan(scan_index)`` before each scan, which is how the supervisor knows what a worker
is doing when it has to be stopped. The runner's pre-flight calls :meth:`Executor.check_specs`
once per run and :meth:`Executor.start` while it checks the datasets.

The package: :mod:`~snowbench.executors.base` (the interface, :class:`UnitResult`,
:func:`failed_result`), :mod:`~snowbench.executors.local` (serial and process executors),
:mod:`~snowbench.executors.dask_exec` (Dask) and :mod:`~snowbench.executors.registry`
(:data:`EXECUTORS`, :func:`make_executor`); every public name is importable from here. The
Dask names are imported from :mod:`~snowbench.executors.dask_exec` when first asked for (it
imports ``asyncio``, about 60 ms that a run on this machine does not need).
"""

from snowbench.executors.base import (
    DEFAULT_TIMEOUT_S,
    WORKERS_ENV,
    Executor,
    ExecutorConfigError,
    ExecutorLostError,
    UnitResult,
    describe_exit,
    failed_result,
)
from snowbench.executors.local import ProcessExecutor, SerialExecutor
from snowbench.executors.registry import (
    EXECUTORS,
    ExecutorKind,
    make_executor,
    register_executor,
    unregister_executor,
)

__all__ = ["UnitResult", "Executor", "SerialExecutor", "ProcessExecutor", "DaskExecutor", "make_executor", "WORKERS_ENV",
           "EXECUTORS", "ExecutorKind", "ExecutorConfigError", "register_executor", "unregister_executor",
           "DEFAULT_TIMEOUT_S", "DEFAULT_DASK_RETRIES", "describe_exit", "code_identity", "WorkerMismatchError",
           "DaskClusterError", "ExecutorLostError", "DaskSchedulerUnreachable", "NoWorkersError", "PROGRESS_TOPIC", "failed_result",
           "_worker_mismatch", "_run_watched", "_dask_task", "_PATH_PARAM"]

#: Names of :mod:`snowbench.executors.dask_exec` re-exported here, imported on first use.
_DASK_NAMES = frozenset({"_PATH_PARAM", "DEFAULT_DASK_RETRIES", "PROGRESS_TOPIC", "DaskClusterError", "DaskExecutor",
                         "DaskSchedulerUnreachable", "NoWorkersError", "WorkerMismatchError", "_dask_task", "_run_watched",
                         "_worker_mismatch", "code_identity"})


def __getattr__(name: str):
    if name in _DASK_NAMES:
        from snowbench.executors import dask_exec

        return getattr(dask_exec, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
