"""Executors: where work units run.

One interface, :meth:`Executor.map_unordered`, behind which

- :class:`SerialExecutor` runs units one after another in the coordinating process: no
  isolation and no timeout, nothing between the filter and the clock but the timing call;
- :class:`ProcessExecutor` runs them in supervised worker processes (``spawn``): a unit whose
  worker hangs past the per-scan timeout, calls ``os._exit``, segfaults or is killed for
  memory is reported as that unit's failure (filter, scan, signal or exit code named), the
  worker is replaced, and every other unit still runs. This is the default of ``snowbench run``.

Workers never write files: they *return* :class:`~snowbench.runner.UnitResult` objects and the
coordinator alone writes the run directory. A unit function takes ``(unit, on_scan=None)`` and
calls ``on_scan(scan_index)`` before each scan, which is how the supervisor knows what a worker
is doing when it has to be stopped.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from multiprocessing.connection import wait
from typing import Any

__all__ = ["Executor", "SerialExecutor", "ProcessExecutor", "make_executor", "WORKERS_ENV",
           "DEFAULT_TIMEOUT_S", "describe_exit"]

#: Environment variable that tells a unit how many units run at once on this machine (learned
#: filters size their thread pools by it). Set by every executor for the code it runs.
WORKERS_ENV = "SNOWBENCH_WORKERS"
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


class Executor:
    """Runs work units and yields their results as they finish (any order).

    ``map_unordered`` must yield exactly one result per unit; a unit that could not finish is
    yielded as a result whose ``error`` says why (the failure is data, never a crash of the run).
    """

    kind = "abstract"
    jobs = 1
    isolated = False
    timeout_s: float | None = None

    def map_unordered(self, fn: Callable, units: Iterable) -> Iterator:
        raise NotImplementedError

    def start(self, fn: Callable, preload: Iterable[str] = ()) -> None:
        """Optionally get workers ready (and ``preload`` modules imported there) while the
        coordinator is still checking the run; ``map_unordered`` must work without it."""

    def shutdown(self) -> None:
        """Release whatever ``start`` or ``map_unordered`` left running (idempotent)."""

    def describe(self) -> dict:
        return {"kind": self.kind, "jobs": self.jobs, "isolated": self.isolated, "timeout_s": self.timeout_s}


class SerialExecutor(Executor):
    """In the coordinating process, one unit at a time: the mode for publishable timings.

    A filter that raises, or calls ``sys.exit``, fails only its scan; one that hangs or crashes
    the interpreter takes the run with it (use :class:`ProcessExecutor` for isolation).
    """

    kind = "serial"

    def map_unordered(self, fn, units):
        old = os.environ.get(WORKERS_ENV)
        os.environ[WORKERS_ENV] = "1"
        try:
            for u in units:
                yield fn(u)
        finally:
            if old is None:
                os.environ.pop(WORKERS_ENV, None)
            else:
                os.environ[WORKERS_ENV] = old


def _worker_main(conn, fn, jobs: int, preload: tuple[str, ...] = ()) -> None:
    """A supervised worker: receive a unit, run it, send the result; ``None`` ends it."""
    # The coordinator handles Ctrl-C (it stops the workers and keeps what finished).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ[WORKERS_ENV] = str(jobs)
    import importlib

    for mod in preload:  # the filters' modules, imported while the coordinator runs pre-flight
        try:
            importlib.import_module(mod)
        except Exception:  # noqa: BLE001 - the unit itself will report the import error
            pass
    while True:
        try:
            unit = conn.recv()
        except (EOFError, OSError):
            return  # the coordinator is gone
        if unit is None:
            return

        def on_scan(idx, _uid=unit.unit_id):
            conn.send(("scan", _uid, int(idx)))

        try:
            res = fn(unit, on_scan=on_scan)
        except BaseException as exc:  # noqa: BLE001 - reported as the unit's failure
            conn.send(("error", unit.unit_id, f"{type(exc).__name__}: {exc}"))
            continue
        conn.send(("done", unit.unit_id, res))


class _Worker:
    def __init__(self, ctx, fn, jobs: int, preload: tuple[str, ...] = ()) -> None:
        self.fn = fn
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, fn, jobs, preload), daemon=True)
        self.proc.start()
        child.close()  # so that a dead worker reads as EOF here
        self.unit = None
        self.scan: int | None = None
        self.since = time.monotonic()

    def assign(self, unit) -> None:
        self.unit, self.scan, self.since = unit, None, time.monotonic()
        self.conn.send(unit)

    def stop(self, grace_s: float = 2.0) -> None:
        if self.proc.is_alive():
            try:
                self.conn.send(None)
            except (OSError, ValueError):
                pass
            self.proc.join(grace_s)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(grace_s)
        self.conn.close()

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5.0)
        self.conn.close()


class ProcessExecutor(Executor):
    """Supervised local worker processes (``spawn``: safe with torch and OpenMP pools).

    Parameters
    ----------
    jobs : int
        Worker processes, i.e. units running at once (>= 1). For timings you publish use 1.
    timeout_s : float or None
        A worker that sends no sign of progress for this long (the setup of a unit, or one scan
        with its warm-up) is killed and its unit recorded as failed. ``None``: no limit.
    """

    kind = "process"
    isolated = True

    def __init__(self, jobs: int = 1, timeout_s: float | None = DEFAULT_TIMEOUT_S) -> None:
        if int(jobs) < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        if timeout_s is not None and not float(timeout_s) > 0:
            raise ValueError(f"timeout_s must be > 0 seconds (or None), got {timeout_s}")
        self.jobs = int(jobs)
        self.timeout_s = None if timeout_s is None else float(timeout_s)
        self._ready: list[_Worker] = []  # started by start(), not yet used

    def start(self, fn, preload=()) -> None:
        """Spawn the workers now: their start-up (interpreter, imports) overlaps the
        coordinator's pre-flight instead of following it."""
        ctx = multiprocessing.get_context("spawn")
        while len(self._ready) < self.jobs:
            self._ready.append(_Worker(ctx, fn, self.jobs, tuple(preload)))

    def shutdown(self) -> None:
        ready, self._ready = self._ready, []
        for w in ready:
            w.stop()

    def _failure(self, unit, why: str):
        from snowbench.runner import UnitResult

        return UnitResult(unit.unit_id, error=why)

    @staticmethod
    def _where(w: _Worker) -> str:
        u = w.unit
        at = "while setting up its unit" if w.scan is None else f"on scan index {w.scan}"
        return f"filter {u.filter.name!r} ({u.filter_key}) {at} (dataset {u.dataset_key})"

    def map_unordered(self, fn, units):
        ctx = multiprocessing.get_context("spawn")
        pending: deque = deque(units)
        idle: list[_Worker] = [w for w in self._ready if w.fn is fn and w.proc.is_alive()]
        for w in self._ready:
            if w not in idle:
                w.stop()
        self._ready = []
        busy: list[_Worker] = []
        try:
            while pending or busy:
                while pending and len(busy) < self.jobs:
                    w = idle.pop() if idle else _Worker(ctx, fn, self.jobs)
                    w.assign(pending.popleft())
                    busy.append(w)
                timeout = None
                if self.timeout_s is not None:
                    now = time.monotonic()
                    timeout = max(0.0, min(w.since + self.timeout_s - now for w in busy)) + 0.01
                ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout))
                for w in list(busy):
                    out: Any = None
                    if w.conn in ready or w.proc.sentinel in ready:
                        out = self._drain(w)
                    if out is None and self.timeout_s is not None and time.monotonic() - w.since > self.timeout_s:
                        w.kill()
                        busy.remove(w)
                        out = self._failure(w.unit, f"TimeoutError: {self._where(w)} made no progress for "
                                                    f"{self.timeout_s:g} s (--timeout-s); the worker was killed")
                        yield out
                        continue
                    if out is None:
                        continue
                    busy.remove(w)
                    if out == "dead":
                        yield self._failure(w.unit, f"WorkerDied: the worker process running {self._where(w)} "
                                                    f"{describe_exit(w.proc.exitcode)}")
                        w.kill()
                    else:
                        idle.append(w)
                        yield out
        finally:
            for w in busy:
                w.kill()
            for w in idle:
                w.stop()

    def _drain(self, w: _Worker):
        """Read what the worker sent: a result, ``"dead"``, or None (still working)."""
        eof = False
        while True:
            try:
                if not w.conn.poll():
                    break
                msg = w.conn.recv()
            except (EOFError, OSError):
                eof = True
                break
            kind, _uid, payload = msg
            if kind == "scan":
                w.scan, w.since = payload, time.monotonic()
            elif kind == "done":
                return payload
            elif kind == "error":
                return self._failure(w.unit, payload)
        if eof or not w.proc.is_alive():
            w.proc.join(5.0)  # the pipe closes a moment before the exit code is known
            return "dead"
        return None


def make_executor(jobs: int = 1, *, kind: str = "process", timeout_s: float | None = DEFAULT_TIMEOUT_S) -> Executor:
    """``"serial"`` (in-process) or ``"process"`` (supervised workers)."""
    if kind == "serial":
        if int(jobs) != 1:
            raise ValueError("the serial executor runs one unit at a time: use --jobs 1, or --executor process")
        return SerialExecutor()
    if kind == "process":
        return ProcessExecutor(jobs, timeout_s)
    raise ValueError(f"unknown executor {kind!r}; choose serial or process")
