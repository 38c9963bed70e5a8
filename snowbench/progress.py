"""Progress bars for long runs: tqdm, silent with ``--quiet``, in CI and off a TTY.

One helper shared by the runner and the report/compare tools so every long
operation behaves the same way::

    for scan in progress(scans, total=n, desc="dror on wads", quiet=args.quiet):
        ...

``quiet=None`` means "decide from the environment": bars are shown only when
stderr (where tqdm draws) is an interactive terminal and the ``CI`` environment
variable is unset or empty/"0"/"false" -- CI logs would otherwise fill with
carriage-return spam.  ``quiet=True`` always silences, ``quiet=False`` forces a
bar (still only drawn by tqdm itself; useful in tests).
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Protocol, TypeVar, runtime_checkable

T = TypeVar("T")

__all__ = ["progress", "progress_enabled", "RunProgress", "StepProgress", "ScanProgress", "ScanTracker", "tracker_for"]


def _ci_set() -> bool:
    value = os.environ.get("CI", "")
    return value.strip().lower() not in ("", "0", "false", "no")


def progress_enabled(quiet: bool | None = None) -> bool:
    """Whether a bar would be drawn for this ``quiet`` setting in this environment."""
    if quiet is not None:
        return not quiet
    if _ci_set():
        return False
    # tqdm writes to stderr; the brief says "stdout is not a TTY" -> require both,
    # so piping either stream (e.g. `snowbench run ... > log`) silences the bar.
    for stream in (sys.stdout, sys.stderr):
        isatty = getattr(stream, "isatty", None)
        if isatty is None or not isatty():
            return False
    return True


def progress(
    iterable: Iterable[T],
    total: int | None = None,
    desc: str = "",
    quiet: bool | None = None,
) -> Iterator[T]:
    """Wrap ``iterable`` in a tqdm bar when :func:`progress_enabled`; otherwise return it unchanged.

    tqdm is imported only when a bar is drawn, so silent runs never pay for it.
    """
    if not progress_enabled(quiet):
        return iter(iterable)
    from tqdm.auto import tqdm

    if total is None:
        try:
            total = len(iterable)  # type: ignore[arg-type]
        except TypeError:
            total = None
    return iter(tqdm(iterable, total=total, desc=desc or None, leave=False, dynamic_ncols=True))


# ---- per-scan progress of a run -------------------------------------------------------------
def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else (f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s")


class ScanTracker(Protocol):
    """Follows one run's units: ``on_scan(unit_id, scan_index)`` (or None) is handed to the
    executor, and ``wrap(results)`` passes the finished units' results through."""

    on_scan: Callable[[str, int], None] | None

    def wrap(self, results: Iterable) -> Iterator: ...


@runtime_checkable
class ScanProgress(Protocol):
    """Per-scan progress of a run (:class:`RunProgress` is one): ``track(units)`` returns a
    :class:`ScanTracker` for them, or None when silenced."""

    def track(self, units) -> ScanTracker | None: ...


class _UnitTracker:
    """A :class:`ScanTracker` over finished units only: ``progress(results, total, desc)``."""

    on_scan = None

    def __init__(self, progress_fn: Callable | None, total: int, desc: str) -> None:
        self.progress_fn, self.total, self.desc = progress_fn, total, desc

    def wrap(self, results: Iterable) -> Iterator:
        if self.progress_fn is None:
            return iter(results)
        return iter(self.progress_fn(results, total=self.total, desc=self.desc))


def tracker_for(progress_arg, units: list, desc: str = "snowbench run") -> ScanTracker:
    """The tracker of ``units`` for what ``run_benchmark(progress=)`` was given: a
    :class:`ScanProgress` tracks scans; a plain wrapper ``f(iterable, total=, desc=)`` (such as
    :func:`progress`), or a silenced ScanProgress called that way, counts finished units;
    None shows nothing."""
    if isinstance(progress_arg, ScanProgress):
        tracker = progress_arg.track(units)
        if tracker is not None:
            return tracker
    return _UnitTracker(progress_arg, len(units), desc)


class RunProgress:
    """Progress of a run by scans, not work units: filter, dataset, scan i/N, done/total, ETA.

    Callable like :func:`progress` (so it can stand wherever a progress wrapper is expected);
    :meth:`track` follows one run's units. On a terminal (see :func:`progress_enabled`) it draws
    a tqdm bar over scans; otherwise (a log file, CI) it writes one line to ``stream`` at most
    every ``interval_s`` seconds (default 10, or ``$SNOWBENCH_PROGRESS_S``) and a last one at
    the end. ``quiet=True`` silences both.
    """

    def __init__(self, quiet: bool | None = None, interval_s: float | None = None, stream=None,
                 desc: str = "snowbench run"):
        if interval_s is None:  # SNOWBENCH_PROGRESS_S overrides the 10 s between lines
            interval_s = float(os.environ.get("SNOWBENCH_PROGRESS_S") or 10.0)
        self.quiet, self.interval_s, self.stream, self.desc = quiet, float(interval_s), stream, desc

    def __call__(self, iterable, total=None, desc=""):
        return progress(iterable, total=total, desc=desc, quiet=self.quiet)

    def track(self, units) -> _RunTracker | None:
        """A tracker of ``units`` (objects with ``unit_id``, ``scan_indices``, ``filter.name``,
        ``dataset.name``), or None when silenced."""
        if self.quiet:
            return None
        return _RunTracker(list(units), bar=progress_enabled(self.quiet), interval_s=self.interval_s,
                           stream=self.stream, desc=self.desc)


class _RunTracker:
    def __init__(self, units, bar: bool, interval_s: float, stream, desc: str):
        import time

        self._time = time.monotonic
        self.units = {u.unit_id: u for u in units}
        self.total = sum(len(u.scan_indices) for u in units)
        self.done_in = dict.fromkeys(self.units, 0)   # unit_id -> scans finished
        self._running: dict[str, tuple[int, float]] = {}  # unit_id -> (position, start time) of its scan
        # filter name -> [seconds, scans] measured on first scans (warm-up included) and on the others
        self._first: dict[str, list[float]] = {}
        self._later: dict[str, list[float]] = {}
        self.current, self.current_unit, self.printed = "", None, ""
        self.t0 = self.last = self._time()
        self.interval_s, self.stream, self.desc = interval_s, stream, desc
        self._lock = threading.RLock()
        self.closed = False
        self.bar = None
        if bar:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, desc=desc, unit="scan", leave=False, dynamic_ncols=True)

    @property
    def done(self) -> int:
        return sum(self.done_in.values())

    def on_scan(self, unit_id: str, scan_index: int) -> None:
        """Unit ``unit_id`` starts scan ``scan_index`` (the scans before it are finished).
        Thread-safe: the Dask executor calls it from its client's event-loop thread."""
        with self._lock:
            self._on_scan(unit_id, scan_index)

    def _on_scan(self, unit_id: str, scan_index: int) -> None:
        u = self.units.get(unit_id)
        if self.closed or u is None or self.done_in[unit_id] >= len(u.scan_indices):
            return  # the run's display is closed, an unknown unit, or a late report of a finished one
        try:
            pos = list(u.scan_indices).index(int(scan_index))
        except ValueError:
            return
        self.done_in[unit_id] = max(self.done_in[unit_id], pos)
        self._measure(unit_id, pos)
        self.current = f"{u.filter.name} on {u.dataset.name}, scan {pos + 1}/{len(u.scan_indices)}"
        self.current_unit = unit_id
        self._show()

    def _measure(self, unit_id: str, pos: int) -> None:
        """Unit ``unit_id`` is at scan position ``pos``: the scans since its last report took
        the time since then; credit it to the unit's filter."""
        now = self._time()
        prev = self._running.pop(unit_id, None)
        if prev is not None and pos > prev[0]:
            table = self._first if prev[0] == 0 else self._later
            acc = table.setdefault(self.units[unit_id].filter.name, [0.0, 0])
            acc[0] += now - prev[1]
            acc[1] += pos - prev[0]
        if pos < len(self.units[unit_id].scan_indices):
            self._running[unit_id] = (pos, now)

    def seconds_per_scan(self) -> dict[str, float]:
        """Measured seconds per scan of each filter seen so far: from scans after a unit's first
        where there are any (the first includes the warm-up calls), else from first scans."""
        out = {}
        for name in set(self._first) | set(self._later):
            s, n = self._later.get(name) or self._first[name]
            if n:
                out[name] = s / n
        return out

    def eta_s(self) -> float | None:
        """Seconds left: every remaining scan weighted by its filter's measured time per scan
        (filters not measured yet: the mean of the measured ones; nothing measured: equal
        weights), scaled by elapsed time over the weighted finished scans (so parallel
        workers and per-scan overheads are accounted for)."""
        done = self.done
        if not 0 < done < self.total:
            return None
        elapsed = self._time() - self.t0
        rate = self.seconds_per_scan()
        fallback = sum(rate.values()) / len(rate) if rate else 1.0
        done_w = rem_w = 0.0
        for uid, u in self.units.items():
            w = rate.get(u.filter.name, fallback)
            done_w += self.done_in[uid] * w
            rem_w += (len(u.scan_indices) - self.done_in[uid]) * w
        return elapsed * rem_w / done_w if done_w > 0 else None

    def unit_done(self, unit_id: str) -> None:
        with self._lock:
            if unit_id in self.done_in:
                self._measure(unit_id, len(self.units[unit_id].scan_indices))
                self.done_in[unit_id] = len(self.units[unit_id].scan_indices)
            if unit_id == self.current_unit:
                self.current = ""
            self._show()

    def line(self) -> str:
        done, elapsed = self.done, self._time() - self.t0
        left = self.eta_s()
        eta = f", ETA {_clock(left)}" if left is not None else ""
        pct = f" ({100 * done / self.total:.0f}%)" if self.total else ""
        now = f"; now {self.current}" if self.current and done < self.total else ""
        return f"{self.desc}: {done}/{self.total} scans{pct}, {_clock(elapsed)} elapsed{eta}{now}"

    def _show(self, final: bool = False) -> None:
        if self.bar is not None:
            self.bar.n = self.done
            self.bar.set_postfix_str(self.current, refresh=False)
            self.bar.refresh()
            return
        now = self._time()
        line = self.line()
        if (final or now - self.last >= self.interval_s) and line != self.printed:
            self.last, self.printed = now, line
            print(line, file=self.stream or sys.stderr, flush=True)

    def wrap(self, results):
        """Pass ``results`` (objects with ``unit_id``) through, counting finished units."""
        try:
            for res in results:
                self.unit_done(res.unit_id)
                yield res
            with self._lock:
                if self.bar is None and self.done and self._time() - self.t0 >= self.interval_s:
                    self._show(final=True)  # a last line, for runs long enough to have had a line
        finally:
            with self._lock:  # late Dask reports find the display closed
                self.closed = True
                if self.bar is not None:
                    self.bar.close()


class StepProgress:
    """Progress of a command that works through ``total`` items in stages (``snowbench report``:
    datasets, then tables, bootstrap and figures of each): a tqdm bar over items on a terminal;
    otherwise, like :class:`RunProgress`, one line to ``stream`` (stderr) at most every
    ``interval_s`` seconds (default 10, or ``$SNOWBENCH_PROGRESS_S``) as stages begin, and a last
    line when any was printed. ``quiet=True`` silences both; ``quiet=None`` decides from the
    environment (:func:`progress_enabled`) between bar and lines."""

    def __init__(self, total: int, desc: str, quiet: bool | None = None, interval_s: float | None = None, stream=None):
        import time

        if interval_s is None:
            interval_s = float(os.environ.get("SNOWBENCH_PROGRESS_S") or 10.0)
        self._time = time.monotonic
        self.total, self.desc, self.quiet, self.interval_s, self.stream = int(total), desc, quiet, float(interval_s), stream
        self.done, self.item, self.stage, self.printed = 0, "", "", 0
        self.t0 = self.last = self._time()
        self.bar = None
        if not quiet and progress_enabled(quiet):
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, desc=desc, leave=False, dynamic_ncols=True)

    def line(self) -> str:
        elapsed = self._time() - self.t0
        at = f"{min(self.done + 1, self.total)}/{self.total}" if self.done < self.total else f"{self.total}/{self.total}"
        what = f" ({self.item})" if self.item and self.done < self.total else ""
        now = f"; now {self.stage}" if self.stage and self.done < self.total else ""
        return f"{self.desc}: {at}{what}, {_clock(elapsed)} elapsed{now}"

    def start(self, item: str) -> None:
        """Item ``item`` begins (the ones before it are finished)."""
        self.item, self.stage = item, ""
        self._show()

    def now(self, stage: str) -> None:
        """A stage of the current item begins."""
        self.stage = stage
        self._show()

    def finish_item(self) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.update(1)

    def _show(self, final: bool = False) -> None:
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.set_postfix_str(f"{self.item}: {self.stage}" if self.stage else self.item, refresh=True)
            return
        now = self._time()
        if final or now - self.last >= self.interval_s:
            self.last = now
            self.printed += 1
            print(self.line(), file=self.stream or sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.printed and not self.quiet:
            self.done = self.total
            self._show(final=True)

    def __enter__(self) -> StepProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
