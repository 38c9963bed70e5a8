"""The executor interface: :class:`Executor`, the :class:`UnitResult` every unit returns, and
what all executors share (:func:`failed_result`, :func:`describe_exit`)."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

from snowbench.errors import SnowbenchError

__all__ = ["UnitResult", "Executor", "ExecutorConfigError", "ExecutorLostError", "WORKERS_ENV", "DEFAULT_TIMEOUT_S", "describe_exit",
           "failed_result"]

#: Environment variable that tells a unit how many units run at once on this machine (learned
#: filters size their thread pools by it). Set by every executor for the code it runs.
WORKERS_ENV = "SNOWBENCH_WORKERS"
#: The preload module whose import in a process executor's worker loads numba's one-time
#: start-up (:func:`snowbench.executors.local._preload`; :func:`snowbench.plan.worker_preload`
#: adds it when a filter of the run says :attr:`~snowbench.SnowFilter.uses_numba`).
NUMBA_WARM_MODULE = "snowbench._numba_warm"
DEFAULT_TIMEOUT_S = 600.0


def describe_exit(exitcode: int | None) -> str:
    """``-11`` → ``"killed by signal SIGSEGV"``, ``3`` → ``"exited with code 3"``."""
    if exitcode is None:
        return "is still running"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = " (out of memory?)" if -exitcode == signal.SIGKILL else ""
        return f"was killed by {name}{hint}"
    return f"exited with code {exitcode}"



# What one work unit returns to the coordinator (the runner writes it; workers write nothing).
@dataclass
class UnitResult:
    unit_id: str
    records: list[dict] = field(default_factory=list)
    range_bins: list[dict] = field(default_factory=list)
    arrays: dict[int, dict] = field(default_factory=dict)     # scan_index -> {mask_packed, n, score?}
    scene: dict[int, dict] = field(default_factory=dict)      # scan_index -> {xyz, label?, range}
    score_sample: dict | None = None                          # {score, label, scan_index, weight}
    error: str | None = None                                  # the unit failed as a whole



def failed_result(unit, why: str) -> UnitResult:
    """The result of a unit that could not finish (its worker died, hung or refused): no records;
    the store makes one error record per scan of it (:func:`snowbench.store.failed_unit_records`)."""
    return UnitResult(unit.unit_id, error=why)


class Executor:
    """Runs work units and yields their results as they finish (any order).

    ``map_unordered`` must yield exactly one result per unit; a unit that could not finish is
    yielded as a result whose ``error`` says why (the failure is data, never a crash of the run).
    """

    kind = "abstract"
    jobs = 1
    isolated = False
    timeout_s: float | None = None

    def map_unordered(self, fn: Callable, units: Iterable, on_scan: Callable[[str, int], None] | None = None) -> Iterator:
        """Results of ``fn(unit)`` for every unit, as they finish. ``on_scan(unit_id,
        scan_index)``, when given, is told when a unit starts a scan (serial and process
        executors in the coordinator's thread, Dask from its event loop thread)."""
        raise NotImplementedError

    def start(self, fn: Callable, preload: Iterable[str] = ()) -> None:
        """Optionally get workers ready (and ``preload`` modules imported there) while the
        coordinator is still checking the run; ``map_unordered`` must work without it."""

    def shutdown(self) -> None:
        """Release whatever ``start`` or ``map_unordered`` left running (idempotent)."""

    def describe(self) -> dict:
        return {"kind": self.kind, "jobs": self.jobs, "isolated": self.isolated, "timeout_s": self.timeout_s}

    def check_specs(self, filters, datasets) -> None:
        """Raise ``ValueError`` for filter or dataset specs this executor cannot run (e.g. a
        relative data root that remote workers cannot resolve); the runner's pre-flight calls it
        once per run, before anything is written or started."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None



class ExecutorConfigError(SnowbenchError, ValueError):
    """Executor settings that do not go together, said in the terms of :func:`make_executor`
    (``kind``, ``jobs``, option names). ``code`` names the case and ``kind`` the executor, so a
    caller can phrase it in its own terms (the CLI names its flags)."""

    def __init__(self, message: str, code: str, kind: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.kind = kind




class ExecutorLostError(SnowbenchError, ConnectionError):
    """The machinery that runs the units failed, not a unit: a Dask scheduler that is gone, no
    worker left, no progress at all. The runner stops the run as *interrupted* (nothing in flight
    is recorded as failed; finished units stay stored) and the run can be resumed."""
