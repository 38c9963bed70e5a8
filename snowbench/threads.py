"""CPU thread policy of the learned filters (torch intra-op threads during inference).

torch starts as many threads as the machine has cores, whatever else runs. With two workers
(``snowbench run --jobs 2``) or another busy process on the same cores that oversubscribes
them, and a scan's forward pass gets several times slower (measured:
docs/liornet.md#thread-policy-measured). The default here is therefore

    threads = max(1, usable cores // concurrent workers)

- usable cores: ``len(os.sched_getaffinity(0))`` (the cores this process may run on, which is
  what a container or ``taskset`` limits), else ``os.cpu_count()``;
- concurrent workers: the environment variable ``SNOWBENCH_WORKERS``, which the executors of
  :mod:`snowbench.executors` set for the code they run (1 serial, the job count in each process
  worker); 1 when unset. Set it yourself when other processes share the cores.

A filter's explicit ``threads=`` parameter overrides the policy. This module never imports
torch at import time; :func:`torch_threads` imports it on use.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["WORKERS_ENV", "usable_cores", "concurrent_workers", "default_threads", "resolve_threads",
           "policy_info", "torch_threads"]

from snowbench.errors import ConfigError
from snowbench.executors import (
    WORKERS_ENV,  # "SNOWBENCH_WORKERS": processes running filters at once
)


def usable_cores() -> int:
    """Cores this process may run on (affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def concurrent_workers() -> int:
    """Processes running filters at once: ``$SNOWBENCH_WORKERS``, else 1.

    Raises ValueError naming the variable when it is set to something other than a positive
    integer.
    """
    raw = os.environ.get(WORKERS_ENV)
    if raw is None or raw.strip() == "":
        return 1
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ConfigError(f"{WORKERS_ENV}={raw!r} is not a positive integer; unset it or give the number of "
                         f"processes that run filters at once")
    return n


def default_threads() -> int:
    """``max(1, usable_cores() // concurrent_workers())``."""
    return max(1, usable_cores() // concurrent_workers())


def resolve_threads(threads: int | None) -> int:
    """The thread count a filter uses: its ``threads`` parameter, or the policy when None."""
    return default_threads() if threads is None else int(threads)


def policy_info(executor_jobs: int | None = None) -> dict:
    """What the policy sees, for run manifests (no torch import).

    ``executor_jobs`` describes the code an executor runs: the executors of
    :mod:`snowbench.executors` set ``$SNOWBENCH_WORKERS`` to their job count (1 for the serial
    one) around it. Without it, this process's environment is read.
    """
    if executor_jobs is not None:
        workers, source = max(1, int(executor_jobs)), "executor jobs (exported as SNOWBENCH_WORKERS)"
    else:
        raw = os.environ.get(WORKERS_ENV)
        source = WORKERS_ENV if raw not in (None, "") else "default (1)"
        try:
            workers = concurrent_workers()
        except ValueError:
            workers = None
    threads = None if workers is None else max(1, usable_cores() // workers)
    return {"usable_cores": usable_cores(), "workers": workers, "workers_source": source,
            "learned_filter_default_threads": threads}


@contextmanager
def torch_threads(n: int) -> Iterator[int]:
    """Run the block with ``torch.set_num_threads(n)``; the previous setting is restored after."""
    import torch

    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(n)
    try:
        yield n
    finally:
        if torch.get_num_threads() != old:
            torch.set_num_threads(old)
