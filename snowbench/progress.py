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
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

__all__ = ["progress", "progress_enabled", "RunProgress"]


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
        self.current = f"{u.filter.name} on {u.dataset.name}, scan {pos + 1}/{len(u.scan_indices)}"
        self.current_unit = unit_id
        self._show()

    def unit_done(self, unit_id: str) -> None:
        with self._lock:
            if unit_id in self.done_in:
                self.done_in[unit_id] = len(self.units[unit_id].scan_indices)
            if unit_id == self.current_unit:
                self.current = ""
            self._show()

    def line(self) -> str:
        done, elapsed = self.done, self._time() - self.t0
        eta = f", ETA {_clock(elapsed / done * (self.total - done))}" if 0 < done < self.total else ""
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
