"""Provenance of a run: git state, package versions, machine and thread settings."""

from __future__ import annotations

import functools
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


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> tuple[str, frozenset]:
    """(model name, feature flags) of the first CPU in /proc/cpuinfo; ("", {}) elsewhere.
    Read once per process: the flags cannot change, and every golden case and bf16 check asks."""
    model, flags = "", frozenset()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and not model:
                model = value.strip()
            elif key in ("flags", "Features") and not flags:  # x86 / aarch64
                flags = frozenset(value.split())
            if model and flags:
                break
    except OSError:
        pass
    return model, flags


def cpu_isa(flags: frozenset | None = None) -> str:
    """The widest x86 vector ISA of this CPU as figures are labelled: ``AVX-512``, ``AVX2``,
    ``SSE4.2`` or ``baseline``; with ``+BF16`` / ``+AMX`` where the CPU computes bfloat16 natively.
    Other architectures: ``platform.machine()`` (with ``+BF16`` when the CPU lists ``bf16``)."""
    flags = _cpuinfo()[1] if flags is None else flags
    if platform.machine().lower() not in ("x86_64", "amd64", "i386", "i686"):
        return platform.machine() + ("+BF16" if "bf16" in flags else "")
    base = ("AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else
            "SSE4.2" if "sse4_2" in flags else "baseline")
    extra = "".join(tag for tag, flag in (("+BF16", "avx512_bf16"), ("+AMX", "amx_bf16")) if flag in flags)
    return base + extra


def native_bf16() -> bool:
    """True when the CPU has bfloat16 arithmetic instructions (x86 AVX512_BF16 or AMX-BF16,
    Arm BF16). Without them torch emulates bfloat16 in float32 code, which is slower than float32."""
    flags = _cpuinfo()[1]
    return bool({"avx512_bf16", "amx_bf16", "bf16"} & flags)


def kernel_class() -> str:
    """Which floating-point kernels compute here, as far as results can depend on them: the
    machine, and once torch is imported, its version, the capability of its own CPU kernels
    (``ATEN_CPU_CAPABILITY`` caps it) and the ISA cap of its oneDNN convolutions
    (``ONEDNN_MAX_CPU_ISA``, else the CPU's). Golden files record it (``snowbench.testing.golden``)."""
    parts = [platform.machine()]
    torch = sys.modules.get("torch")
    if torch is not None:
        cap = torch.backends.cpu.get_cpu_capability()
        hw = cpu_isa().split("+")[0]
        cap_isa = (os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or "").upper()
        capped = ("AVX-512" if cap_isa.startswith("AVX512") else "AVX2" if cap_isa.startswith("AVX2") else
                  "SSE4.1" if cap_isa.startswith("SSE41") else hw)
        order = ["baseline", "SSE4.1", "SSE4.2", "AVX2", "AVX-512"]
        onednn = min(hw, capped, key=lambda v: order.index(v) if v in order else len(order))
        parts += [f"torch-{torch.__version__}", f"aten-{cap}", f"onednn-{onednn}"]
    return " ".join(parts)


def machine_info() -> dict:
    node = platform.node()
    proc = platform.processor() or platform.machine()
    cpu_model, flags = _cpuinfo()
    ident = f"{cpu_model or proc}|{os.cpu_count()}|{platform.system()}"
    return {
        "node": node, "platform": platform.platform(), "processor": proc, "cpu_model": cpu_model,
        "isa": cpu_isa(flags), "cpu_count": os.cpu_count(),
        # Timings are comparable between runs with the same machine_id (CPU model, core count, OS).
        "machine_id": hashlib.sha256(ident.encode()).hexdigest()[:12],
    }
