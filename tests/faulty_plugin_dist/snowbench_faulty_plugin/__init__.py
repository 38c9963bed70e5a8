"""Filters that misbehave on purpose (hang, exit, crash), for the run-integrity tests."""

import os
import signal
import sys
import time

import numpy as np

from snowbench.base import FilterCard, SnowFilter


class _Faulty(SnowFilter):
    card = FilterCard(name="faulty", title="Faulty", family="baseline")

    def _keep_all(self, scan):
        return np.zeros(len(scan), dtype=bool)


class Sleepy(_Faulty):
    """Keeps every point after sleeping ``seconds_per_scan`` (a slow but healthy filter)."""

    card = FilterCard(name="faulty_sleepy", title="Sleepy", family="baseline")

    def __init__(self, seconds_per_scan: float = 0.3) -> None:
        self.seconds_per_scan = seconds_per_scan

    def _predict(self, scan):
        time.sleep(float(self.seconds_per_scan))
        return self._keep_all(scan)


class Hang(_Faulty):
    card = FilterCard(name="faulty_hang", title="Hang", family="baseline")

    def __init__(self) -> None:
        pass

    def _predict(self, scan):
        time.sleep(3600)
        return self._keep_all(scan)


class Exit(_Faulty):
    card = FilterCard(name="faulty_exit", title="Exit", family="baseline")

    def __init__(self, code: int = 3) -> None:
        self.code = code

    def _predict(self, scan):
        sys.exit(self.code)


class HardExit(_Faulty):
    card = FilterCard(name="faulty_hard_exit", title="HardExit", family="baseline")

    def __init__(self, code: int = 3) -> None:
        self.code = code

    def _predict(self, scan):
        os._exit(self.code)


class Segfault(_Faulty):
    card = FilterCard(name="faulty_segfault", title="Segfault", family="baseline")

    def __init__(self) -> None:
        pass

    def _predict(self, scan):
        os.kill(os.getpid(), signal.SIGSEGV)
        time.sleep(5)
        return self._keep_all(scan)
