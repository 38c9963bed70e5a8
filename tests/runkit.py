"""Executors that misbehave on purpose, for the run-store and run-integrity tests."""

from __future__ import annotations

from snowbench.executors import SerialExecutor


class InterruptAfter(SerialExecutor):
    """Runs ``n`` units, then raises KeyboardInterrupt as Ctrl-C would."""

    def __init__(self, n: int) -> None:
        self.n = n

    def map_unordered(self, fn, units, on_scan=None):
        for i, u in enumerate(units):
            if i == self.n:
                raise KeyboardInterrupt
            yield fn(u)
