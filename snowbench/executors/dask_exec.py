"""The Dask executor: each work unit is one task on a Dask cluster (a ``LocalCluster`` it starts,
or an existing scheduler). Needs the extra ``snowbench[dask]``; ``distributed`` is imported only
when it is used."""

from __future__ import annotations

import asyncio
import concurrent.futures
import hashlib
import importlib.util
import logging
import os
import platform
import re
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable

from snowbench.errors import ConfigError, MissingDependencyError, SnowbenchError
from snowbench.executors.base import (
    DEFAULT_TIMEOUT_S,
    WORKERS_ENV,
    Executor,
    ExecutorConfigError,
    ExecutorLostError,
    failed_result,
)

__all__ = ["DaskExecutor", "DaskClusterError", "DaskSchedulerUnreachable", "NoWorkersError", "WorkerMismatchError", "code_identity",
           "DEFAULT_DASK_RETRIES", "PROGRESS_TOPIC"]

DEFAULT_DASK_RETRIES = 2
log = logging.getLogger(__name__)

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


def _relative_paths(spec) -> list[tuple[str, str]]:
    """The parameters of ``spec`` that name files by a relative path."""
    return [(k, v) for k, v in spec.params
            if _PATH_PARAM.search(k) and isinstance(v, str) and v and not os.path.isabs(v)]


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
    return _Watched(fn, unit, report).run(timeout_s)


class _Watched:
    """A unit in a thread of its own, with the time of its last sign of progress."""

    def __init__(self, fn, unit, report: Callable | None) -> None:
        self.fn, self.unit, self.report = fn, unit, report
        self.scan: int | None = None
        self.since = time.monotonic()
        self.box: dict = {}

    def on_scan(self, idx) -> None:
        self.scan, self.since = int(idx), time.monotonic()
        if self.report is not None:
            self.report(idx)

    def target(self) -> None:
        try:
            self.box["res"] = self.fn(self.unit, on_scan=self.on_scan)
        except BaseException as exc:  # noqa: BLE001 - the unit's failure
            self.box["err"] = f"{type(exc).__name__}: {exc}"

    def run(self, timeout_s: float):
        t = threading.Thread(target=self.target, name=f"snowbench-{self.unit.unit_id}", daemon=True)
        t.start()
        while True:
            t.join(min(1.0, timeout_s))
            if not t.is_alive():
                break
            if time.monotonic() - self.since > timeout_s:
                return None, (f"TimeoutError: {_where(self.unit, self.scan)} made no progress for {timeout_s:g} s "
                              "(--timeout-s); its Dask worker is restarted")
        if "err" in self.box:
            return None, self.box["err"]
        return self.box["res"], None


# The "scan index" of the event a worker logs when it starts a unit.
_STARTED = -1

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
    report = _progress_reporter(progress_batch, unit.unit_id)
    if report is not None:
        report(_STARTED)  # the coordinator counts the starts of each unit: a rerun starts it again
    res, err = _run_watched(fn, unit, timeout_s, report)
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
        How long to wait for the scheduler and for its first worker (a closed port at the
        scheduler's address is refused at once: :class:`DaskSchedulerUnreachable`).
    stall_timeout_s : float or None
        The no-progress deadline of the whole run: when no unit finishes and no scan begins on
        any worker for this long, ``map_unordered`` raises :class:`DaskClusterError` (the
        runner ends the run as interrupted; finished units stay stored). Default:
        ``2 * timeout_s + 60`` (a stuck unit is timed out by its worker after ``timeout_s`` and
        restarted, so a healthy cluster always moves sooner); ``None`` with ``timeout_s=None``.
    no_worker_grace_s : float
        How long the cluster may have no worker at all before ``map_unordered`` raises
        :class:`DaskClusterError` (default 60 s: a nanny restarts a dead worker in seconds); a
        lost scheduler raises it at once.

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
        self.ran_units_: dict[str, int] = {}  # worker address -> units it finished (this executor's runs)
        self.retries_: dict[str, int] = {}    # unit id -> times it was rerun because its worker died
        self.workers_seen_: dict = {}         # every worker connected at some point of a run
        self._held = 0

    # -- connection -----------------------------------------------------------------------------
    def __enter__(self) -> DaskExecutor:
        """Keep one cluster until the block ends (connected on first use: :meth:`start`)."""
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
            _probe_scheduler(self.scheduler, min(self.connect_timeout_s, _PROBE_TIMEOUT_S))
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
        info = self.client_.scheduler_info(n_workers=-1).get("workers", {}) if self.client_ is not None else {}
        self.workers_ = {a: {"host": w.get("host"), "nthreads": w.get("nthreads")} for a, w in info.items()}
        self.workers_seen_.update(self.workers_)
        if self.scheduler is not None:
            self.jobs = sum(int(w["nthreads"] or 1) for w in self.workers_.values())

    def close(self) -> None:
        client, cluster = self.client_, self.cluster_
        self.client_ = self.cluster_ = None
        # A client whose scheduler is gone logs its cancelled reconnection with a traceback as it
        # closes; the run has said what happened, so that log is kept quiet.
        quiet = logging.getLogger("distributed.client")
        level = quiet.level
        if client is not None and client.status != "running":
            quiet.setLevel(logging.CRITICAL)
        try:
            for thing in (client, cluster):
                if thing is not None:
                    try:
                        thing.close()
                    except Exception:  # noqa: BLE001 - shutting down; nothing left to report
                        pass
        finally:
            quiet.setLevel(level)

    def describe(self) -> dict:
        d = super().describe()
        d.update(scheduler=self.scheduler or "LocalCluster", threads_per_worker=1 if self.scheduler is None else None,
                 allowed_failures=self.retries if self.scheduler is None else self.allowed_failures_)
        if self.ran_units_:
            # the workers that actually ran units (a replacement of a dead worker included)
            d["workers"] = {a: {**self.workers_seen_.get(a, {"host": None, "nthreads": None}), "units": n}
                            for a, n in sorted(self.ran_units_.items())}
            d["workers_lost"] = sorted(a for a in self.workers_seen_ if a not in self.workers_)
            d["retries"] = dict(sorted(self.retries_.items()))
        elif self.workers_:
            d["workers"] = self.workers_
        if d.get("workers"):
            d["threads_per_worker"] = sorted({w["nthreads"] for w in d["workers"].values() if w["nthreads"]})
        return d

    # -- specs ----------------------------------------------------------------------------------
    def check_specs(self, filters, datasets) -> None:
        """Refuse, with one line (:class:`~snowbench.executors.ExecutorConfigError`, code
        ``"relative_path"``), a relative file path in a spec when the workers are remote."""
        if self.scheduler is None:
            return
        for what, specs in (("filter", filters), ("dataset", datasets)):
            for spec in specs:
                for k, v in _relative_paths(spec):
                    raise ExecutorConfigError(
                        f"{what} {spec.name!r}: {k}={v!r} is a relative path, which a worker of the Dask scheduler "
                        f"{self.scheduler} resolves against its own working directory; give an absolute path on a "
                        f"filesystem every worker mounts at the same place (here: {os.path.abspath(v)})",
                        "relative_path", "dask")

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
        """What every worker must match: this code's identity and, per dataset, the fingerprint
        pre-flight took (carried by the units; never recomputed here)."""
        datasets = {}
        for u in units:
            datasets.setdefault(u.dataset_key, (u.dataset, u.data_fingerprint))
        jobs_by_host: dict[str, int] = {}
        for w in self.workers_.values():
            jobs_by_host[w["host"]] = jobs_by_host.get(w["host"], 0) + int(w["nthreads"] or 1)
        ident = code_identity()
        token = hashlib.sha256(repr((ident, sorted((k, v[1]) for k, v in datasets.items()))).encode()).hexdigest()[:16]
        return {**ident, "datasets": datasets, "jobs_by_host": jobs_by_host, "token": f"{token}-{uuid.uuid4().hex[:6]}"}

    # -- running --------------------------------------------------------------------------------
    def start(self, fn, preload=()) -> None:
        """Connect to the scheduler (or start the LocalCluster) while pre-flight goes on, so the
        run's manifest records the workers."""
        self._connect()

    def shutdown(self) -> None:
        """Close the cluster :meth:`start` connected, unless a ``with`` block keeps it."""
        if self._held <= 0:
            self.close()

    def map_unordered(self, fn, units, on_scan=None):
        """Results of ``fn(unit)`` as the cluster finishes them. The specs were checked by the
        runner's pre-flight (:meth:`check_specs`); every worker checks its code and data first."""
        units = list(units)
        if not units:
            return
        client = self._connect()
        held_here = self._held == 0
        run = _DaskRun(self, client, fn, units)
        try:
            run.check_workers()
            run.subscribe(on_scan)
            run.submit()
            yield from run.results()
        finally:
            run.close()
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



_POLL_S = 0.2


class _DaskRun:
    """One ``map_unordered`` call: its futures, the units still to send, the progress topic."""

    def __init__(self, ex: DaskExecutor, client, fn, units: list) -> None:
        self.ex, self.client, self.fn = ex, client, fn
        sent = [ex._for_workers(u) for u in units]
        self.expected = ex._expected(sent)
        self.batch = uuid.uuid4().hex[:8]
        self.pending = deque(zip(units, sent, strict=True))
        self.futures: dict = {}
        self.starts: dict[str, int] = {}  # unit id -> times a worker started it (progress events)
        self.subscribed = False  # to the per-scan progress topic

    def check_workers(self) -> None:
        """Every connected worker checks itself before any unit is sent; a worker that joins
        later checks itself before its first unit (_dask_task)."""
        verdicts = self.client.run(_worker_mismatch, self.expected)
        bad = [f"Dask worker {a} {why}" for a, why in sorted(verdicts.items()) if why]
        if bad:
            raise WorkerMismatchError(bad[0] + (f" (and {len(bad) - 1} more worker(s))" if len(bad) > 1 else ""))

    def subscribe(self, on_scan) -> None:
        """Workers log an event before each scan; the handler runs on the client's event loop
        thread, so the progress tracker it calls is thread-safe. Every event is progress for the
        no-progress deadline too, so the coordinator always listens."""
        ex, batch, starts = self.ex, self.batch, self.starts
        ex._last_progress = time.monotonic()

        def on_event(event) -> None:
            try:
                tag, unit_id, idx = event[1]
                if tag == batch:
                    ex._last_progress = time.monotonic()
                    if int(idx) == _STARTED:
                        starts[unit_id] = starts.get(unit_id, 0) + 1
                    elif on_scan is not None:
                        on_scan(unit_id, int(idx))
            except Exception:  # noqa: BLE001 - a progress line must never stop a run
                pass

        self.client.subscribe_topic(PROGRESS_TOPIC, on_event)
        self.subscribed = True

    def submit(self, ac=None) -> None:
        """At most one unit per worker thread is with the cluster: a unit waiting on a worker
        behind one that crashes it would be charged for that crash."""
        capacity = max(1, sum(int(w["nthreads"] or 1) for w in self.ex.workers_.values()))
        while self.pending and len(self.futures) < capacity:
            u, s = self.pending.popleft()
            f = self.client.submit(_dask_task, self.fn, s, self.expected, self.ex.timeout_s,
                                   self.batch if self.subscribed else None,
                                   key=f"snowbench-{u.unit_id}-{self.batch}", pure=False, retries=0)
            self.futures[f] = u
            if ac is not None:
                ac.add(f)

    def results(self):
        from distributed import as_completed

        done = as_completed(list(self.futures))
        watch = _ClusterWatch(self.ex, self.client)
        for f in self.ex._completed(done, watch):
            u = self.futures.pop(f)
            yield self._result_of(f, u)
            f.release()
            if self.pending:
                self.ex._refresh_workers()  # workers may have joined or left
                self.submit(done)
        self.ex._refresh_workers()  # the workers at the end: those that left are recorded as lost

    def _result_of(self, f, u):
        if f.status != "finished":
            return self._not_finished(f, u)
        try:
            kind, payload, addr = f.result()
        except (OSError, asyncio.CancelledError, concurrent.futures.CancelledError) as exc:
            # the result could not be fetched (a comm error), or the future was cancelled meanwhile
            raise DaskClusterError(_scheduler_lost(self.ex, f"the result of {u.unit_id} could not be fetched: "
                                                            f"{type(exc).__name__}: {exc}")) from None
        if kind == "mismatch":
            raise WorkerMismatchError(payload)
        self._note_ran(u, addr)
        if kind == "done":
            return payload
        if kind == "timeout":
            try:
                self.client.restart_workers([addr], raise_for_error=False)
            except Exception:  # noqa: BLE001 - a worker without nanny keeps its thread
                pass
        return failed_result(u, payload)

    def _not_finished(self, f, u):
        """A future that did not finish: the unit's failure when its worker died too often
        (``KilledWorker``) or the task itself errored; :class:`DaskClusterError` when the cluster
        lost it (cancelled, or the scheduler is gone), so nothing in flight is recorded as failed."""
        if f.status in ("cancelled", "lost") or self.client.status != "running":
            raise DaskClusterError(_scheduler_lost(self.ex, f"the unit {u.unit_id} was {f.status} by the cluster "
                                                            f"(client {self.client.status})"))
        return failed_result(u, self._why_lost(f.exception(), u))

    def _note_ran(self, u, addr: str) -> None:
        """Which worker ran ``u``, and how often it was rerun because a worker died under it."""
        ex = self.ex
        if addr not in ex.workers_seen_:
            ex._refresh_workers()  # a worker that joined since (a replacement): its host and threads
        ex.ran_units_[addr] = ex.ran_units_.get(addr, 0) + 1
        n = self.starts.get(u.unit_id, 1) - 1
        if n > 0:
            ex.retries_[u.unit_id] = n
            log.warning("unit %s was rerun %d time(s) because the Dask worker running it died; it finished on %s",
                        u.unit_id, n, addr)

    def _why_lost(self, exc, u) -> str:
        from distributed.scheduler import KilledWorker

        if not isinstance(exc, KilledWorker):
            return f"{type(exc).__name__}: {exc}"
        ex = self.ex
        n = ex.allowed_failures_ if ex.allowed_failures_ is not None else ex.retries
        return (f"WorkerDied: the Dask worker running {_where(u, None).replace(' while setting up', '')} "
                f"died {n + 1} time(s) (rerun {n} time(s), the limit; --dask-retries): {exc}")

    def close(self) -> None:
        if self.ex.client_ is None:  # the executor was shut down first (its cluster is gone)
            return
        for f in self.futures:
            f.cancel()
        if self.subscribed:
            try:
                self.ex.client_.unsubscribe_topic(PROGRESS_TOPIC)
            except Exception:  # noqa: BLE001 - closing down
                pass


class DaskClusterError(ExecutorLostError):
    """The Dask cluster can no longer run the units: the scheduler is gone, no worker left, or no
    progress at all for longer than the no-progress deadline. Units already finished are stored;
    the runner ends the run as interrupted (resume it)."""


class DaskSchedulerUnreachable(ConnectionRefusedError):
    """Nothing answers at the Dask scheduler's address (an ``OSError``: the environment)."""


_PROBE_TIMEOUT_S = 5.0


def _probe_scheduler(address: str, timeout_s: float) -> None:
    """Fail at once, naming ``address``, when nothing listens there (a closed port answers a TCP
    connect with a refusal at once; Dask's client would retry for its whole connect timeout)."""
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(address)
        host, port = parts.hostname, parts.port
    except ValueError:
        return
    if parts.scheme not in ("tcp", "tls") or not host or port is None:
        return  # another transport (ucx, inproc): left to Dask
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise DaskSchedulerUnreachable(f"cannot reach the Dask scheduler at {address}: {why} "
                                       f"(is `dask scheduler` running there?)") from None


def _scheduler_lost(ex, detail: str) -> str:
    return (f"lost the Dask scheduler {ex.scheduler or '(LocalCluster)'} ({detail}); units in flight are not "
            f"recorded, finished units are stored: resume the run once the cluster is back")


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
        if self.client.status != "running":  # the connection to the scheduler broke
            raise DaskClusterError(_scheduler_lost(ex, f"client {self.client.status}"))
        if now < self.next_poll:
            return
        self.next_poll = now + 1.0  # ask the scheduler at most once a second
        try:
            n = len(self.client.scheduler_info(n_workers=-1)["workers"])
        except Exception as exc:  # noqa: BLE001 - the scheduler itself is gone
            raise DaskClusterError(_scheduler_lost(ex, f"{type(exc).__name__}: {exc}")) from None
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

