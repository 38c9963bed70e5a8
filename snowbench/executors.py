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
is doing when it has to be stopped.
"""

from __future__ import annotations

import hashlib
import importlib.util
import multiprocessing
import os
import platform
import re
import signal
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from typing import Any

from snowbench.errors import ConfigError, MissingDependencyError, SnowbenchError

__all__ = ["UnitResult", "Executor", "SerialExecutor", "ProcessExecutor", "DaskExecutor", "make_executor", "WORKERS_ENV",
           "EXECUTORS", "ExecutorKind", "ExecutorConfigError", "register_executor", "unregister_executor",
           "DEFAULT_TIMEOUT_S", "DEFAULT_DASK_RETRIES", "describe_exit", "code_identity", "WorkerMismatchError"]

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
        relative data root that remote workers cannot resolve); called before anything is written."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None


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
    _on_scan: Callable | None = None

    def __init__(self, jobs: int = 1, timeout_s: float | None = DEFAULT_TIMEOUT_S) -> None:
        if int(jobs) < 1:
            raise ConfigError(f"jobs must be >= 1, got {jobs}")
        if timeout_s is not None and not float(timeout_s) > 0:
            raise ConfigError(f"timeout_s must be > 0 seconds (or None), got {timeout_s}")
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
        return UnitResult(unit.unit_id, error=why)

    @staticmethod
    def _where(w: _Worker) -> str:
        u = w.unit
        at = "while setting up its unit" if w.scan is None else f"on scan index {w.scan}"
        return f"filter {u.filter.name!r} ({u.filter_key}) {at} (dataset {u.dataset_key})"

    def map_unordered(self, fn, units, on_scan=None):
        self._on_scan = on_scan  # told by _drain of each scan a worker starts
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
                if self._on_scan is not None:
                    self._on_scan(_uid, payload)
            elif kind == "done":
                return payload
            elif kind == "error":
                return self._failure(w.unit, payload)
        if eof or not w.proc.is_alive():
            w.proc.join(5.0)  # the pipe closes a moment before the exit code is known
            return "dead"
        return None


# ---- Dask ------------------------------------------------------------------------------------
DEFAULT_DASK_RETRIES = 2

# Parameters that name files: a remote worker resolves a relative one against its own working
# directory, so it would read other files (or none) than the coordinator did.
_PATH_PARAM = re.compile(r"(?:^|_)(?:root|path|dir|file|weights|checkpoint)$")


class WorkerMismatchError(SnowbenchError, RuntimeError):
    """A Dask worker runs other snowbench code, or sees other data, than the coordinator."""


def _hash_package_sources(names=("snowbench", "snowbench.filters", "snowbench.datasets", "liornet")) -> str:
    h = hashlib.sha256()
    for name in names:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            spec = None
        if spec is None or not spec.submodule_search_locations:
            h.update(f"{name}\tabsent\n".encode())
            continue
        for loc in spec.submodule_search_locations:
            base = os.path.abspath(loc)
            files = []
            for dirpath, dirnames, filenames in os.walk(base):
                dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
                files += [os.path.join(dirpath, f) for f in filenames if f.endswith(".py")]
            for f in sorted(files):
                rel = os.path.relpath(f, base).replace(os.sep, "/")
                with open(f, "rb") as fh:
                    h.update(f"{name}/{rel}\t".encode() + hashlib.sha256(fh.read()).digest())
    return h.hexdigest()[:16]


_CODE_IDENTITY: dict | None = None


def code_identity() -> dict:
    """``{"version": snowbench.__version__, "code": hash of the .py sources}`` of this process.

    The hash covers ``snowbench``, its built-in filters and datasets and ``liornet`` (relative
    path and bytes of every ``.py`` file), so two installs of one version with different local
    edits differ. Cached per process; the version is read each call (tests change it)."""
    global _CODE_IDENTITY
    import snowbench

    if _CODE_IDENTITY is None:
        _CODE_IDENTITY = {"code": _hash_package_sources()}
    return {"version": snowbench.__version__, "code": _CODE_IDENTITY["code"]}


# Per worker process: the verdict of each expected identity (token -> reason or None), so the
# dataset fingerprints are computed once per worker, not once per unit.
_WORKER_VERDICTS: dict[str, str | None] = {}


def _worker_mismatch(expected: dict) -> str | None:
    """On a worker: why it must not run the coordinator's units (None: it may)."""
    token = expected["token"]
    if token in _WORKER_VERDICTS:
        return _WORKER_VERDICTS[token]
    mine = code_identity()
    why = None
    if mine["version"] != expected["version"]:
        why = (f"runs snowbench {mine['version']}, the coordinator runs {expected['version']}; "
               "install the same snowbench on every machine")
    elif mine["code"] != expected["code"]:
        why = (f"runs snowbench {mine['version']} from other source files than the coordinator (code hash "
               f"{mine['code']} vs {expected['code']}); install the same snowbench on every machine")
    else:
        for dkey, (spec, fp) in expected["datasets"].items():
            try:
                got = spec.build().fingerprint()
            except Exception as exc:  # noqa: BLE001 - reported as the reason
                why = f"cannot open dataset {spec.name!r} ({dkey}): {type(exc).__name__}: {exc}"
                break
            if got != fp:
                why = (f"sees dataset {spec.name!r} ({dkey}) with fingerprint {got}, the coordinator {fp}: the "
                       "workers must read the same files (a shared filesystem, same paths)")
                break
    _WORKER_VERDICTS[token] = why
    return why


def _worker_address() -> tuple[str, str]:
    try:
        from distributed import get_worker

        w = get_worker()
        return w.address, str(w.ip)
    except (ImportError, ValueError):
        return f"pid {os.getpid()}", "127.0.0.1"


def _where(unit, scan) -> str:
    at = "while setting up" if scan is None else f"on scan index {scan}"
    return f"filter {unit.filter.name!r} ({unit.filter_key}) {at} of {unit.dataset_key}"


def _run_watched(fn, unit, timeout_s: float | None, report: Callable | None = None):
    """``(result, None)``, or ``(None, reason)`` when the unit raised or made no progress for
    ``timeout_s`` (a thread cannot be killed: the caller restarts the worker process).
    ``report(scan_index)``, when given, is told before each scan (progress for the coordinator)."""
    if timeout_s is None:
        try:
            return (fn(unit) if report is None else fn(unit, on_scan=report)), None
        except BaseException as exc:  # noqa: BLE001 - the unit's failure
            return None, f"{type(exc).__name__}: {exc}"
    state: dict = {"scan": None, "since": time.monotonic()}
    box: dict = {}

    def on_scan(idx) -> None:
        state["scan"], state["since"] = int(idx), time.monotonic()
        if report is not None:
            report(idx)

    def target() -> None:
        try:
            box["res"] = fn(unit, on_scan=on_scan)
        except BaseException as exc:  # noqa: BLE001 - the unit's failure
            box["err"] = f"{type(exc).__name__}: {exc}"

    t = threading.Thread(target=target, name=f"snowbench-{unit.unit_id}", daemon=True)
    t.start()
    while True:
        t.join(min(1.0, timeout_s))
        if not t.is_alive():
            break
        if time.monotonic() - state["since"] > timeout_s:
            return None, (f"TimeoutError: {_where(unit, state['scan'])} made no progress for {timeout_s:g} s "
                          "(--timeout-s); its Dask worker is restarted")
    if "err" in box:
        return None, box["err"]
    return box["res"], None


# One topic for every run, each event tagged with its run's batch id: a long-lived scheduler
# keeps one bounded event log (distributed.admin.low-level-log-length) instead of one per run.
PROGRESS_TOPIC = "snowbench-progress"


def _progress_reporter(batch: str | None, unit_id: str) -> Callable | None:
    """``report(scan_index)`` that logs a Dask event ``[batch, unit_id, scan_index]`` under
    :data:`PROGRESS_TOPIC` (the coordinator subscribes to it), or None outside a worker or
    without a batch."""
    if batch is None:
        return None
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return None

    def report(idx) -> None:
        try:
            worker.log_event(PROGRESS_TOPIC, [batch, unit_id, int(idx)])
        except Exception:  # noqa: BLE001 - progress is best effort, never a unit's failure
            pass

    return report


def _dask_task(fn, unit, expected: dict, timeout_s: float | None, progress_batch: str | None = None):
    """One work unit as one Dask task: ``(kind, payload, worker address)`` with kind ``done``
    (payload: the UnitResult), ``failed``, ``timeout`` (reason) or ``mismatch`` (reason).
    With ``progress_batch`` the worker logs an event before each scan (per-scan progress)."""
    addr, host = _worker_address()
    why = _worker_mismatch(expected)
    if why:
        return "mismatch", f"Dask worker {addr} on {platform.node()} {why}", addr
    os.environ[WORKERS_ENV] = str(expected["jobs_by_host"].get(host) or 1)
    res, err = _run_watched(fn, unit, timeout_s, _progress_reporter(progress_batch, unit.unit_id))
    if err is not None:
        return ("timeout" if err.startswith("TimeoutError") else "failed"), err, addr
    for rec in res.records:
        rec["worker"] = addr  # per-scan latency is attributed to the worker (and its machine id)
    return "done", res, addr


class DaskExecutor(Executor):
    """Each work unit is one task on a Dask cluster; the coordinator alone writes the run.

    Parameters
    ----------
    scheduler : str or None
        Address of a running scheduler (``tcp://HOST:8786``). ``None``: start a
        ``LocalCluster`` of ``n_workers`` processes with one thread each.
    n_workers : int
        Worker processes of the ``LocalCluster`` (ignored with ``scheduler``).
    timeout_s : float or None
        A unit that makes no progress for this long (its setup, or one scan with its warm-up)
        is recorded as failed and its worker restarted. ``None``: no limit.
    retries : int
        ``LocalCluster`` only: a unit whose worker dies (segfault, ``os._exit``, out of memory,
        machine lost) is rerun up to this many times on another worker, then recorded as failed
        (Dask's ``distributed.scheduler.allowed-failures``). The coordinator hands the cluster
        at most one unit per worker thread, so only units running in the dead process are
        charged. With ``scheduler`` the scheduler's own setting applies (default 3) and is read
        back into :meth:`describe`.
    connect_timeout_s : float
        How long to wait for the scheduler and for its first worker.
    stall_timeout_s : float or None
        The no-progress deadline of the whole run: when no unit finishes and no scan begins on
        any worker for this long, the run stops with :class:`DaskClusterError` (finished units
        stay stored). Default: ``2 * timeout_s + 60`` (a stuck unit is timed out by its worker
        after ``timeout_s`` and restarted, so a healthy cluster always moves sooner); ``None``
        with ``timeout_s=None``.
    no_worker_grace_s : float
        How long the cluster may have no worker at all before the run stops with
        :class:`DaskClusterError` (default 60 s: a nanny restarts a dead worker in seconds).

    Workers check, before their first unit, that they run the same snowbench version and source
    (:func:`code_identity`) and see every dataset with the coordinator's fingerprint; otherwise
    the run stops with :class:`WorkerMismatchError`. Units carry dataset *specs*, so every worker
    must read the same files: relative paths in specs are made absolute for a ``LocalCluster``
    (same machine) and refused for a remote scheduler (:meth:`check_specs`).

    Use as a context manager to keep one cluster across several runs (a sweep's two phases).
    """

    kind = "dask"
    isolated = True

    def __init__(self, scheduler: str | None = None, n_workers: int = 2, *,
                 timeout_s: float | None = DEFAULT_TIMEOUT_S, retries: int = DEFAULT_DASK_RETRIES,
                 connect_timeout_s: float = 60.0, stall_timeout_s: float | None | str = "auto",
                 no_worker_grace_s: float = 60.0) -> None:
        if scheduler is None and int(n_workers) < 1:
            raise ConfigError(f"n_workers must be >= 1, got {n_workers}")
        if timeout_s is not None and not float(timeout_s) > 0:
            raise ConfigError(f"timeout_s must be > 0 seconds (or None), got {timeout_s}")
        if isinstance(retries, bool) or int(retries) != retries or int(retries) < 0:
            raise ConfigError(f"retries must be an integer >= 0, got {retries!r}")
        if scheduler is not None and not re.match(r"^[a-z][a-z0-9+]*://", str(scheduler)):
            raise ConfigError(f"Dask scheduler address {scheduler!r} must look like tcp://HOST:PORT")
        self.scheduler = None if scheduler is None else str(scheduler)
        self.n_workers = int(n_workers)
        self.jobs = self.n_workers if scheduler is None else 0
        self.timeout_s = None if timeout_s is None else float(timeout_s)
        self.retries = int(retries)
        self.connect_timeout_s = float(connect_timeout_s)
        if stall_timeout_s == "auto":
            stall_timeout_s = None if self.timeout_s is None else 2 * self.timeout_s + 60.0
        if stall_timeout_s is not None and not float(stall_timeout_s) > 0:
            raise ConfigError(f"stall_timeout_s must be > 0 seconds (or None), got {stall_timeout_s}")
        if not float(no_worker_grace_s) > 0:
            raise ConfigError(f"no_worker_grace_s must be > 0 seconds, got {no_worker_grace_s}")
        self.stall_timeout_s = None if stall_timeout_s is None else float(stall_timeout_s)
        self.no_worker_grace_s = float(no_worker_grace_s)
        self._last_progress = time.monotonic()
        self.client_ = None
        self.cluster_ = None
        self.allowed_failures_: int | None = None
        self.workers_: dict = {}
        self._held = 0

    # -- connection -----------------------------------------------------------------------------
    def __enter__(self) -> DaskExecutor:
        self._connect()
        self._held += 1
        return self

    def __exit__(self, *exc) -> None:
        self._held -= 1
        if self._held <= 0:
            self.close()

    def _connect(self):
        if self.client_ is not None:
            return self.client_
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError:
            raise MissingDependencyError("the Dask executor needs the extra: pip install 'snowbench[dask]'") from None
        import logging

        if not logging.getLogger().isEnabledFor(logging.INFO):
            # Dask logs every worker start and stop at INFO; outside -v only its errors are shown
            # (a lost unit is recorded and reported by the run itself).
            logging.getLogger("distributed").setLevel(logging.ERROR)
        if self.scheduler is None:
            with dask.config.set({"distributed.scheduler.allowed-failures": self.retries,
                                  "distributed.scheduler.worker-saturation": 1.0}):
                self.cluster_ = LocalCluster(n_workers=self.n_workers, threads_per_worker=1, processes=True,
                                             dashboard_address=None, silence_logs=logging.ERROR,
                                             # no dashboard; its HTTP endpoint on any free port
                                             scheduler_kwargs={"dashboard_address": ":0"})
            self.client_ = Client(self.cluster_)
        else:
            try:
                self.client_ = Client(self.scheduler, timeout=self.connect_timeout_s)
            except (OSError, TimeoutError) as exc:
                raise OSError(f"cannot reach the Dask scheduler at {self.scheduler}: {exc}") from None
            try:
                self.client_.wait_for_workers(1, timeout=self.connect_timeout_s)
            except (TimeoutError, OSError):
                self.close()
                raise NoWorkersError(f"no Dask worker joined the scheduler {self.scheduler} within "
                                   f"{self.connect_timeout_s:g} s; start some with "
                                   f"`dask worker {self.scheduler} --nthreads 1 --nworkers K`") from None
        self.allowed_failures_ = int(self.client_.run_on_scheduler(_scheduler_allowed_failures))
        self._refresh_workers()
        return self.client_

    def _refresh_workers(self) -> None:
        info = self.client_.scheduler_info(n_workers=-1)["workers"] if self.client_ is not None else {}
        self.workers_ = {a: {"host": w.get("host"), "nthreads": w.get("nthreads")} for a, w in info.items()}
        if self.scheduler is not None:
            self.jobs = sum(int(w["nthreads"] or 1) for w in self.workers_.values())

    def close(self) -> None:
        client, cluster = self.client_, self.cluster_
        self.client_ = self.cluster_ = None
        for thing in (client, cluster):
            if thing is not None:
                try:
                    thing.close()
                except Exception:  # noqa: BLE001 - shutting down; nothing left to report
                    pass

    def describe(self) -> dict:
        d = super().describe()
        d.update(scheduler=self.scheduler or "LocalCluster", threads_per_worker=1 if self.scheduler is None else None,
                 allowed_failures=self.retries if self.scheduler is None else self.allowed_failures_)
        if self.workers_:
            d["workers"] = self.workers_
            d["threads_per_worker"] = sorted({w["nthreads"] for w in self.workers_.values()})
        return d

    # -- specs ----------------------------------------------------------------------------------
    def check_specs(self, filters, datasets) -> None:
        """Refuse, with one line, a relative file path in a spec when the workers are remote."""
        if self.scheduler is None:
            return
        for what, specs in (("filter", filters), ("dataset", datasets)):
            for spec in specs:
                for k, v in spec.params:
                    if _PATH_PARAM.search(k) and isinstance(v, str) and v and not os.path.isabs(v):
                        raise ConfigError(
                            f"{what} {spec.name!r}: {k}={v!r} is a relative path, which a worker of the Dask scheduler "
                            f"{self.scheduler} resolves against its own working directory; give an absolute path on a "
                            f"filesystem every worker mounts at the same place (here: {os.path.abspath(v)})")

    def _for_workers(self, unit):
        """The unit as workers get it: relative dataset paths made absolute (LocalCluster: same
        machine, so the same files). Its id and keys are unchanged, so results still match."""
        import dataclasses

        params = tuple((k, os.path.abspath(v) if _PATH_PARAM.search(k) and isinstance(v, str) and v
                        and not os.path.isabs(v) else v) for k, v in unit.dataset.params)
        if params == unit.dataset.params:
            return unit
        return dataclasses.replace(unit, dataset=dataclasses.replace(unit.dataset, params=params))

    def _expected(self, units) -> dict:
        datasets = {}
        for u in units:
            if u.dataset_key not in datasets:
                datasets[u.dataset_key] = (u.dataset, u.dataset.build().fingerprint())
        jobs_by_host: dict[str, int] = {}
        for w in self.workers_.values():
            jobs_by_host[w["host"]] = jobs_by_host.get(w["host"], 0) + int(w["nthreads"] or 1)
        ident = code_identity()
        token = hashlib.sha256(repr((ident, sorted((k, v[1]) for k, v in datasets.items()))).encode()).hexdigest()[:16]
        return {**ident, "datasets": datasets, "jobs_by_host": jobs_by_host, "token": f"{token}-{uuid.uuid4().hex[:6]}"}

    # -- running --------------------------------------------------------------------------------
    def map_unordered(self, fn, units, on_scan=None):
        units = list(units)
        if not units:
            return
        self.check_specs({u.filter_key: u.filter for u in units}.values(), {u.dataset_key: u.dataset for u in units}.values())
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        client = self._connect()
        held_here = self._held == 0
        futures: dict = {}
        subscribed = False  # to the per-scan progress topic
        try:
            sent = [self._for_workers(u) for u in units]
            expected = self._expected(sent)
            # Every connected worker checks itself before any unit is sent; a worker that joins
            # later checks itself before its first unit (_dask_task).
            verdicts = client.run(_worker_mismatch, expected)
            bad = [f"Dask worker {a} {why}" for a, why in sorted(verdicts.items()) if why]
            if bad:
                raise WorkerMismatchError(bad[0] + (f" (and {len(bad) - 1} more worker(s))" if len(bad) > 1 else ""))
            batch = uuid.uuid4().hex[:8]
            pending = deque(zip(units, sent, strict=True))
            # Workers log an event before each scan; the handler runs on the client's event loop
            # thread, so the progress tracker it calls is thread-safe. Every event is progress
            # for the no-progress deadline too, so the coordinator always listens.
            callback = on_scan
            self._last_progress = time.monotonic()

            def on_event(event, _cb=callback, _batch=batch) -> None:
                try:
                    tag, unit_id, idx = event[1]
                    if tag == _batch:
                        self._last_progress = time.monotonic()
                        if _cb is not None:
                            _cb(unit_id, int(idx))
                except Exception:  # noqa: BLE001 - a progress line must never stop a run
                    pass

            client.subscribe_topic(PROGRESS_TOPIC, on_event)
            subscribed = True

            def submit_up_to_capacity(ac=None) -> None:
                # At most one unit per worker thread is with the cluster: a unit waiting on a
                # worker behind one that crashes it would be charged for that crash.
                capacity = max(1, sum(int(w["nthreads"] or 1) for w in self.workers_.values()))
                while pending and len(futures) < capacity:
                    u, s = pending.popleft()
                    f = client.submit(_dask_task, fn, s, expected, self.timeout_s, batch if subscribed else None,
                                      key=f"snowbench-{u.unit_id}-{batch}", pure=False, retries=0)
                    futures[f] = u
                    if ac is not None:
                        ac.add(f)

            submit_up_to_capacity()
            done = as_completed(list(futures))
            watch = _ClusterWatch(self, client)
            for f in self._completed(done, watch):
                u = futures.pop(f)
                if f.status == "finished":
                    kind, payload, addr = f.result()
                    if kind == "mismatch":
                        raise WorkerMismatchError(payload)
                    if kind == "done":
                        yield payload
                    else:
                        if kind == "timeout":
                            try:
                                client.restart_workers([addr], raise_for_error=False)
                            except Exception:  # noqa: BLE001 - a worker without nanny keeps its thread
                                pass
                        yield self._failure(u, payload)
                else:
                    exc = f.exception()
                    if isinstance(exc, KilledWorker):
                        n = self.allowed_failures_ if self.allowed_failures_ is not None else self.retries
                        why = (f"WorkerDied: the Dask worker running {_where(u, None).replace(' while setting up', '')} "
                               f"died {n + 1} time(s) (rerun {n} time(s), the limit; --dask-retries): {exc}")
                    else:
                        why = f"{type(exc).__name__}: {exc}"
                    yield self._failure(u, why)
                f.release()
                if pending:
                    self._refresh_workers()  # workers may have joined or left
                    submit_up_to_capacity(done)
        finally:
            for f in futures:
                f.cancel()
            if subscribed and self.client_ is not None:
                try:
                    self.client_.unsubscribe_topic(PROGRESS_TOPIC)
                except Exception:  # noqa: BLE001 - closing down
                    pass
            if held_here:
                self.close()

    def _completed(self, done, watch):
        """The futures of ``done`` as they finish, checking the cluster while none is ready."""
        while not done.is_empty():
            if done.has_ready():
                f = next(done)
                self._last_progress = time.monotonic()
                yield f
                continue
            watch.check(self._last_progress)
            time.sleep(_POLL_S)

    @staticmethod
    def _failure(unit, why: str):
        return UnitResult(unit.unit_id, error=why)


_POLL_S = 0.2


class DaskClusterError(SnowbenchError, ConnectionError):
    """The Dask cluster can no longer run the units: no worker left, or no progress at all for
    longer than the no-progress deadline. Units already finished are stored; resume the run."""


class _ClusterWatch:
    """What the coordinator checks while it waits: some worker is alive (for at most
    ``executor.no_worker_grace_s`` without one: a LocalCluster's nanny restarts a worker in a few
    seconds), and something happened (a unit finished or a scan began) within
    ``executor.stall_timeout_s``."""

    def __init__(self, executor: DaskExecutor, client) -> None:
        self.executor, self.client = executor, client
        self.no_worker_since: float | None = None
        self.next_poll = 0.0

    def check(self, last_progress: float) -> None:
        ex, now = self.executor, time.monotonic()
        stall = ex.stall_timeout_s
        if stall is not None and now - last_progress > stall:
            raise DaskClusterError(
                f"the Dask cluster made no progress for {stall:g} s (no unit finished, no scan began; "
                f"per-unit limit --timeout-s {ex.timeout_s if ex.timeout_s is not None else 'none'}); "
                f"finished units are stored: resume the run once the cluster is healthy")
        if now < self.next_poll:
            return
        self.next_poll = now + 1.0  # ask the scheduler at most once a second
        try:
            n = len(self.client.scheduler_info(n_workers=-1)["workers"])
        except Exception as exc:  # noqa: BLE001 - the scheduler itself is gone
            raise DaskClusterError(f"lost the Dask scheduler {ex.scheduler or '(LocalCluster)'}: "
                                   f"{type(exc).__name__}: {exc}") from None
        if n:
            self.no_worker_since = None
            return
        if self.no_worker_since is None:
            self.no_worker_since = now
        elif now - self.no_worker_since > ex.no_worker_grace_s:
            raise DaskClusterError(
                f"no Dask worker left on {ex.scheduler or 'the LocalCluster'} for {ex.no_worker_grace_s:g} s "
                f"(all died or left and none replaced them); finished units are stored: start workers and "
                f"resume the run")


def _scheduler_allowed_failures(dask_scheduler) -> int:
    return dask_scheduler.allowed_failures


class NoWorkersError(SnowbenchError, RuntimeError):
    """A Dask cluster without workers to run units on."""


class ExecutorConfigError(SnowbenchError, ValueError):
    """Executor settings that do not go together, said in the terms of :func:`make_executor`
    (``kind``, ``jobs``, option names). ``code`` names the case and ``kind`` the executor, so a
    caller can phrase it in its own terms (the CLI names its flags)."""

    def __init__(self, message: str, code: str, kind: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.kind = kind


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
