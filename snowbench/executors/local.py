"""Executors on this machine: :class:`SerialExecutor` (in the coordinating process) and
:class:`ProcessExecutor` (supervised ``spawn`` worker processes)."""

from __future__ import annotations

import contextlib
import gc
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from multiprocessing.connection import wait
from typing import Any

from snowbench.errors import ConfigError
from snowbench.executors.base import (
    DEFAULT_TIMEOUT_S,
    NUMBA_WARM_MODULE,
    WORKERS_ENV,
    Executor,
    describe_exit,
    failed_result,
)
from snowbench.timing import on_warmup_done, set_before_timed_calls

__all__ = ["SerialExecutor", "ProcessExecutor"]


class SerialExecutor(Executor):
    """In the coordinating process, one unit at a time: the mode for publishable timings.

    A filter that raises, or calls ``sys.exit``, fails only its scan; one that hangs or crashes
    the interpreter takes the run with it (use :class:`ProcessExecutor` for isolation).
    """

    kind = "serial"

    def map_unordered(self, fn, units, on_scan=None):
        old = os.environ.get(WORKERS_ENV)
        os.environ[WORKERS_ENV] = "1"
        try:
            for u in units:
                cb = on_scan
                yield fn(u) if cb is None else fn(u, on_scan=lambda i, _uid=u.unit_id, _cb=cb: _cb(_uid, i))
        finally:
            if old is None:
                os.environ.pop(WORKERS_ENV, None)
            else:
                os.environ[WORKERS_ENV] = old


PARENT_CHECK_S = 1.0  # how often a worker checks that its coordinator is alive


def _die_with_parent(parent_pid: int) -> None:
    """End this worker when its coordinator ends, even by ``kill -9``, while a filter hangs.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, so the kernel kills this process when the
    thread that started it ends. Everywhere: a daemon thread that checks every
    ``PARENT_CHECK_S`` seconds that the parent is still ``parent_pid`` and ends the process with
    ``os._exit`` otherwise (a filter that holds the GIL in C code delays that check only).
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1: PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass  # the thread below still ends it
    if os.getppid() != parent_pid:  # the coordinator died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_CHECK_S)
        os._exit(1)

    threading.Thread(target=watch, name="snowbench-parent-watch", daemon=True).start()


#: Exit status of a worker process that ran out of memory outside a unit (starting, or sending
#: a result); :func:`snowbench.executors.describe_exit` names memory for it.
EXIT_NO_MEMORY = 86


def address_space_limit() -> int | None:
    """This process's address-space limit in bytes (``ulimit -v``, RLIMIT_AS), None when unlimited."""
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    except (ImportError, OSError, AttributeError):
        return None
    return None if soft == resource.RLIM_INFINITY else int(soft)


@contextlib.contextmanager
def _spawn_env():
    """The environment a worker is spawned with: under an address-space limit one OpenBLAS thread
    unless set (OpenBLAS reserves a buffer per thread when it loads; under ``ulimit -v 400000``
    a numba + scipy worker's OpenBLAS start-up was seen to spin for good instead of failing)."""
    if address_space_limit() is None or "OPENBLAS_NUM_THREADS" in os.environ:
        yield
        return
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    try:
        yield
    finally:
        os.environ.pop("OPENBLAS_NUM_THREADS", None)


def _worker_main(conn, fn, jobs: int, preload: tuple[str, ...] = (), parent_pid: int | None = None) -> None:
    """A supervised worker: say it is ready, then receive a unit, run it, send the result;
    ``None`` ends it. It ends with its coordinator ``parent_pid`` (:func:`_die_with_parent`);
    out of memory outside a unit it exits with :data:`EXIT_NO_MEMORY`."""
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    try:
        _worker_loop(conn, fn, jobs, preload)
    except MemoryError:
        os._exit(EXIT_NO_MEMORY)


def _resume_gc() -> None:
    """Turn the cyclic garbage collector back on after :func:`_worker_loop` paused it, once:
    ``gc.freeze()`` first, so that no later pass walks what the worker built while starting
    (modules, the compiled code that its first warm-up loaded)."""
    if not gc.isenabled():
        gc.freeze()
        gc.enable()


def _worker_loop(conn, fn, jobs: int, preload: tuple[str, ...] | None) -> None:
    # The coordinator handles Ctrl-C (it stops the workers and keeps what finished).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Imports and the first unit's warm-up (numba's first call imports and builds its compiler
    # state) allocate much and free little: traced on the loaded 2-core machine, the collector's
    # passes over them took 0.25 s of a worker. It is paused until that warm-up has ended
    # (snowbench.timing.on_warmup_done; after the first unit at the latest).
    gc.disable()
    on_warmup_done(_resume_gc)
    os.environ[WORKERS_ENV] = str(jobs)
    first = _NO_MESSAGE  # a message read before the loop (see below)
    if preload is None:  # spawned before the run's filters were known: their modules follow
        try:
            first = conn.recv()
        except (EOFError, OSError):
            return
        if _kind(first) == PRELOAD:
            preload, first = first[1], _NO_MESSAGE
    _preload(preload or ())
    set_before_timed_calls(lambda unit_id: _wait_until_quiet(conn, unit_id))
    conn.send(("ready", None, os.getpid()))
    while True:
        try:
            unit, first = (conn.recv() if first is _NO_MESSAGE else first), _NO_MESSAGE
        except (EOFError, OSError):
            return  # the coordinator is gone
        if unit is None:
            _exit_now(conn)
        if _kind(unit) == PRELOAD:  # modules named after the spawn
            _preload(unit[1])
            continue
        if _kind(unit) == QUIET:  # for a unit that timed nothing
            continue

        def on_scan(idx, _uid=unit.unit_id):
            conn.send(("scan", _uid, int(idx)))

        try:
            res = fn(unit, on_scan=on_scan)
        except MemoryError as exc:
            res = None  # frees what the unit held before the message is built
            conn.send(("error", unit.unit_id, _out_of_memory(exc)))
            continue
        except BaseException as exc:  # noqa: BLE001 - reported as the unit's failure
            conn.send(("error", unit.unit_id, f"{type(exc).__name__}: {exc}"))
            continue
        finally:
            _resume_gc()
        conn.send(("done", unit.unit_id, res))


PRELOAD = "preload"  # the message (PRELOAD, modules): import these modules before the next unit
_NO_MESSAGE = object()  # _worker_loop: no message was read ahead of its loop
QUIET = "quiet"  # the message (QUIET, unit_id): the coordinator has stored what came before that unit


def _kind(msg) -> str | None:
    """PRELOAD or QUIET for those messages from the coordinator; None for a unit or ``None``."""
    return msg[0] if isinstance(msg, tuple) and msg else None


def _wait_until_quiet(conn, unit_id: str) -> None:
    """Before the first timed call of unit ``unit_id``: wait for the coordinator's (QUIET,
    unit_id), having told it that it waits (``wants_quiet``). The coordinator gives a worker its
    next unit before it stores the last one's result (:meth:`ProcessExecutor.map_unordered`), so
    the unit's set-up, scan loads and warm-up run meanwhile, and says QUIET once it has stored
    it and has stopped its idle work: no storage or idle work of the coordinator overlaps a
    timed call. A QUIET of another unit (one that timed nothing) is skipped; a lost
    coordinator ends the wait (the unit's result then has nowhere to go)."""
    try:  # the coordinator stops its idle work (map_unordered's ``idle``) when asked
        conn.send(("wants_quiet", unit_id, None))
    except (EOFError, OSError):
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if _kind(msg) == QUIET and msg[1] == unit_id:
            return
        if _kind(msg) == PRELOAD:
            _preload(msg[1])


def _preload(modules) -> None:
    """Import the filters' modules (while the coordinator still runs pre-flight); an import
    error is left to the unit, which reports it. :data:`~snowbench.executors.base.NUMBA_WARM_MODULE`
    among them also loads numba's start-up (:func:`_warm_numba`)."""
    import importlib

    for mod in modules:
        if mod == NUMBA_WARM_MODULE:
            _warm_numba()
            continue
        try:
            importlib.import_module(mod)
        except MemoryError:
            raise
        except Exception:  # noqa: BLE001 - the unit itself will report the import error
            pass


def _warm_numba() -> None:
    """numba's one-time start-up (:mod:`snowbench._numba_warm`), unless an address-space limit
    is set (there numba may fail to load; the unit that needs it reports that) or numba is not
    installed."""
    if address_space_limit() is not None:
        return
    try:
        from snowbench._numba_warm import warm_numba
    except ImportError:
        return
    try:
        warm_numba()
    except MemoryError:
        raise
    except Exception:  # noqa: BLE001 - a unit that needs numba reports its own failure
        pass


def _exit_now(conn) -> None:
    """End the worker at once when the coordinator says so: flush what it printed, close the
    pipe, then ``os._exit(0)``. A worker holds nothing else to save (results went through the
    pipe, scan-cache entries and numba's cache files are complete on disk when written), and
    the coordinator waited 0.58 s for the interpreter's orderly teardown (numpy, numba, LLVM)
    in a trace on the loaded 2-core development machine."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    with contextlib.suppress(OSError):
        conn.close()
    os._exit(0)


def _out_of_memory(exc: BaseException | None = None) -> str:
    limit = address_space_limit()
    return (f"MemoryError: out of memory in the worker process{f' ({exc})' if exc and str(exc) else ''}"
            + (f"; address-space limit {limit // 1024} KiB (ulimit -v)" if limit is not None else ""))


class _Worker:
    def __init__(self, ctx, fn, jobs: int, preload: tuple[str, ...] | None = (), spawned=None) -> None:
        """Spawn a worker for ``fn``; or, with ``spawned`` = (process, connection), take one
        already started that way (the ``snowbench`` command's, :mod:`snowbench._launch`)."""
        self.fn = fn
        self.awaits_preload = preload is None  # it waits for a PRELOAD message before it is ready
        preload = () if preload is None else tuple(preload)
        self.preload = preload  # the modules it imports (at start, or sent after)
        if spawned is not None:
            self.proc, self.conn = spawned
        else:
            self.conn, child = ctx.Pipe(duplex=True)
            self.proc = ctx.Process(target=_worker_main, args=(child, fn, jobs, None if self.awaits_preload else preload,
                                                               os.getpid()), daemon=True)
            with _spawn_env():
                self.proc.start()
            child.close()  # so that a dead worker reads as EOF here
        self.started = False  # True once the worker said it is ready (its imports done)
        self.unit = None
        self.scan: int | None = None
        self.since = time.monotonic()
        self.quiet_sent = True  # the coordinator said QUIET for the unit it runs (none yet)
        self.wants_quiet = False  # the worker waits for that QUIET (its unit is about to time)

    def assign(self, unit) -> None:
        self.unit, self.scan, self.since = unit, None, time.monotonic()
        self.conn.send(unit)
        self.quiet_sent = self.wants_quiet = False

    def say_quiet(self) -> None:
        """Tell the worker that the coordinator stores nothing now (:func:`_wait_until_quiet`)."""
        if not self.quiet_sent:
            self.quiet_sent = True
            try:
                self.conn.send((QUIET, self.unit.unit_id))
            except (OSError, ValueError):
                pass  # a dead worker: its sentinel says so

    def request_stop(self) -> None:
        """Tell the worker to end (it exits at once, :func:`_exit_now`); :meth:`reap` waits for it."""
        if self.proc.is_alive():
            try:
                self.conn.send(None)
            except (OSError, ValueError):
                pass

    def reap(self, grace_s: float = 2.0) -> None:
        """Wait up to ``grace_s`` for the worker to end after :meth:`request_stop`, then kill it."""
        self.proc.join(grace_s)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(grace_s)
        self.conn.close()

    def stop(self, grace_s: float = 2.0) -> None:
        self.request_stop()
        self.reap(grace_s)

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

    A worker is given its next unit before the caller stores the result it just sent, and waits
    for the caller to ask for more before that unit's first timed call (after its set-up and
    warm-up; :func:`_wait_until_quiet`): storing overlaps untimed work only.

    When ``map_unordered`` has yielded its last result its workers are told to end and end at
    once (:func:`_exit_now`); :meth:`shutdown` waits for them (the runner calls it after the
    run is stored).
    """

    kind = "process"
    isolated = True
    _on_scan: Callable | None = None

    def __init__(self, jobs: int = 1, timeout_s: float | None = DEFAULT_TIMEOUT_S) -> None:
        if int(jobs) < 1:
            raise ConfigError(f"jobs must be >= 1, got {jobs}")
        if timeout_s is not None and not float(timeout_s) > 0:
            raise ConfigError(f"timeout_s must be > 0 seconds (or None), got {timeout_s}")
        self.jobs = int(jobs)
        self.timeout_s = None if timeout_s is None else float(timeout_s)
        self._ready: list[_Worker] = []  # started by start(), not yet used
        self._ending: list[_Worker] = []  # told to end by map_unordered, reaped by shutdown()
        self._took_early = False  # start() took the worker the snowbench command started

    def describe(self) -> dict:
        """The base fields, and ``early_worker``: whether the worker was the one the ``snowbench``
        command started before its imports (:mod:`snowbench._launch`)."""
        return {**super().describe(), "early_worker": self._took_early}

    def start(self, fn, preload=()) -> None:
        """Spawn the workers now: their start-up (interpreter, imports, the ``preload`` modules,
        numba's start-up when :data:`~snowbench.executors.base.NUMBA_WARM_MODULE` is among them) overlaps
        the coordinator's work instead of following it. It may be called again (the CLI calls it
        first with ``preload=None``, before it resolves the run's filters, then with their
        modules; pre-flight once it has built them): workers already started for ``fn`` are sent
        the ``preload`` modules they lack. A worker started with ``preload=None`` imports its own
        modules, then waits for that second call before it says it is ready (so that
        :meth:`starting` stays true until its numba start-up is done too); given a unit instead,
        it runs it. With one job and ``preload=None``, a worker the ``snowbench`` command started
        for ``fn`` before its imports (:func:`snowbench._launch.take_worker`) is taken instead
        of spawning one."""
        ctx = multiprocessing.get_context("spawn")
        for w in self._ready:
            if w.fn is not fn or not w.proc.is_alive() or preload is None:
                continue
            missing = tuple(m for m in preload if m not in w.preload)
            if missing or w.awaits_preload:
                try:
                    w.conn.send((PRELOAD, missing))
                    w.preload += missing
                    w.awaits_preload = False
                except (OSError, ValueError):
                    pass  # a dead worker: map_unordered stops it and starts another
        if not self._ready and self.jobs == 1 and preload is None:
            launched = sys.modules.get("snowbench._launch")  # the snowbench command may have one
            spawned = launched.take_worker(fn) if launched is not None else None
            if spawned is not None:
                self._ready.append(_Worker(ctx, fn, self.jobs, None, spawned=spawned))
                self._took_early = True
        while len(self._ready) < self.jobs:
            self._ready.append(_Worker(ctx, fn, self.jobs, preload))

    def starting(self) -> bool:
        """True while every worker :meth:`start` spawned is still starting (none has sent a
        message yet, its "ready" included)."""
        return bool(self._ready) and not any(w.conn.poll() or not w.proc.is_alive() for w in self._ready)

    def shutdown(self) -> None:
        ready, self._ready = self._ready, []
        ending, self._ending = self._ending, []
        for w in ready:  # started, never given a unit (a run refused before it began): they hold nothing
            w.kill()  # at once: one still starting (numba) would read the request to end only after that
        for w in ending:
            w.reap()

    @staticmethod
    def _where(w: _Worker) -> str:
        u = w.unit
        at = "while setting up its unit" if w.scan is None else f"on scan index {w.scan}"
        return f"filter {u.filter.name!r} ({u.filter_key}) {at} (dataset {u.dataset_key})"

    def _take_ready(self, fn) -> list[_Worker]:
        """The workers :meth:`start` spawned for ``fn`` and still alive; the others are stopped."""
        idle = [w for w in self._ready if w.fn is fn and w.proc.is_alive()]
        for w in self._ready:
            if w not in idle:
                w.stop()
        self._ready = []
        return idle

    def _wait_timeout(self, busy: list[_Worker]) -> float | None:
        if self.timeout_s is None:
            return None
        now = time.monotonic()
        return max(0.0, min(w.since + self.timeout_s - now for w in busy)) + 0.01

    def _outcome(self, w: _Worker, ready: set):
        """What worker ``w`` has to report: a result, ``"dead"``, ``"timeout"`` or None (working)."""
        out: Any = None
        if w.conn in ready or w.proc.sentinel in ready:
            out = self._drain(w)
        if out is None and self.timeout_s is not None and time.monotonic() - w.since > self.timeout_s:
            return "timeout"
        return out

    def _settle(self, w: _Worker, out, idle: list[_Worker]):
        """The result to yield for worker ``w``'s outcome ``out``; the worker is reused or killed."""
        if isinstance(out, str) and out == "timeout":
            w.kill()
            return failed_result(w.unit, f"TimeoutError: {self._where(w)} made no progress for "
                                         f"{self.timeout_s:g} s (--timeout-s); the worker was killed")
        if isinstance(out, str) and out == "dead":
            res = failed_result(w.unit, self._why_dead(w))
            w.kill()
            return res
        idle.append(w)
        return out

    #: :meth:`map_unordered` takes ``idle``: work for the coordinator before any timed call.
    runs_idle_work = True

    def map_unordered(self, fn, units, on_scan=None, idle=None):
        """Results of ``fn(unit)`` for ``units`` in the order they finish (the Executor protocol).

        ``idle``: an iterable whose steps (each ``next()``, about one scan load: the runner fills
        the scan cache with them) this coordinator runs between the workers' messages until a
        worker is about to make its first timed call (it says ``wants_quiet`` and waits for
        QUIET) or the steps run out; the rest are dropped (a generator is closed). A step that
        raises ends them too. No step overlaps a timed call."""
        self._on_scan = on_scan  # told by _drain of each scan a worker starts
        ctx = multiprocessing.get_context("spawn")
        pending: deque = deque(units)
        idle_workers = self._take_ready(fn)
        busy: list[_Worker] = []
        steps = None if idle is None else iter(idle)

        def assign_pending():
            while pending and len(busy) < self.jobs:
                w = idle_workers.pop() if idle_workers else _Worker(ctx, fn, self.jobs)
                w.assign(pending.popleft())
                busy.append(w)

        def stop_idle():
            nonlocal steps
            if steps is not None and hasattr(steps, "close"):
                steps.close()
            steps = None

        try:
            while pending or busy:
                assign_pending()
                if steps is not None and any(w.wants_quiet for w in busy):
                    stop_idle()
                if steps is None:
                    for w in busy:  # the caller has stored what it was given: timed calls may begin
                        w.say_quiet()
                conns = [w.conn for w in busy] + [w.proc.sentinel for w in busy]
                ready = set(wait(conns, 0.0 if steps is not None else self._wait_timeout(busy)))
                finished = []
                for w in list(busy):
                    out = self._outcome(w, ready)
                    if out is not None:
                        busy.remove(w)
                        finished.append(self._settle(w, out, idle_workers))
                if steps is not None and not ready:  # nothing to read: one step of idle work
                    try:
                        next(steps)
                    except Exception:  # noqa: BLE001 - StopIteration, or idle work that failed: no more
                        stop_idle()
                # The next units set up and warm up while the caller stores these results; their
                # timed calls wait for the QUIET above, sent when the caller asks for more.
                assign_pending()
                yield from finished
        finally:
            stop_idle()
            for w in busy:
                w.kill()
            for w in idle_workers:  # they end while the coordinator stores the run; shutdown() reaps them
                w.request_stop()
            self._ending.extend(idle_workers)

    def _why_dead(self, w: _Worker) -> str:
        code = w.proc.exitcode
        how = (_out_of_memory().removeprefix("MemoryError: ") if code == EXIT_NO_MEMORY else describe_exit(code))
        if not w.started:
            return (f"WorkerDied: the worker process for {self._where(w)} could not start: {how}"
                    + (" (out of memory?)" if code == 1 and address_space_limit() is not None else ""))
        return f"WorkerDied: the worker process running {self._where(w)} {how}"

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
            if kind == "ready":
                w.started = True
            elif kind == "scan":
                w.scan, w.since = payload, time.monotonic()
                if self._on_scan is not None:
                    self._on_scan(_uid, payload)
            elif kind == "wants_quiet":
                w.wants_quiet = w.unit is not None and _uid == w.unit.unit_id
            elif kind == "done":
                return payload
            elif kind == "error":
                return failed_result(w.unit, payload)
        if eof or not w.proc.is_alive():
            w.proc.join(5.0)  # the pipe closes a moment before the exit code is known
            return "dead"
        return None

