"""Provenance of a run: git state, package versions, machine and thread settings."""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

__all__ = ["git_info", "package_versions", "machine_info", "thread_info"]

_PACKAGES = ("snowbench", "numpy", "scipy", "pandas", "pykdtree", "matplotlib", "torch", "open3d", "open3d-cpu")


def git_info(cwd: str | os.PathLike | None = None) -> dict:
    """Commit, dirty flag and branch of the source tree snowbench runs from (None outside git)."""
    cwd = cwd or Path(__file__).resolve().parent.parent

    def git(*args):
        return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)

    try:
        commit = git("rev-parse", "HEAD")
        if commit.returncode != 0:
            return {"commit": None, "dirty": None, "branch": None}
        status = git("status", "--porcelain", "--untracked-files=no")
        branch = git("rev-parse", "--abbrev-ref", "HEAD")
        return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip()), "branch": branch.stdout.strip()}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None, "branch": None}


def package_versions() -> dict:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def thread_info(executor_jobs: int | None = None) -> dict:
    """Thread settings; ``executor_jobs`` = the run's process count (for the learned-filter policy)."""
    info = {"cpu_count": os.cpu_count()}
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        if var in os.environ:
            info[var] = os.environ[var]
    try:
        info["affinity"] = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        pass
    from snowbench.threads import policy_info

    # The learned filters' default thread count (cores // concurrent workers; snowbench.threads).
    info["policy"] = policy_info(executor_jobs)
    if "torch" in sys.modules:  # report torch threads only if a filter already loaded it
        info["torch_threads"] = sys.modules["torch"].get_num_threads()
    return info


def machine_info() -> dict:
    node = platform.node()
    proc = platform.processor() or platform.machine()
    cpu_model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    ident = f"{cpu_model or proc}|{os.cpu_count()}|{platform.system()}"
    return {
        "node": node, "platform": platform.platform(), "processor": proc, "cpu_model": cpu_model,
        "cpu_count": os.cpu_count(),
        # Timings are comparable between runs with the same machine_id (CPU model, core count, OS).
        "machine_id": hashlib.sha256(ident.encode()).hexdigest()[:12],
    }
