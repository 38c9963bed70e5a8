"""Run-store scaling (issue 23): memory and time of ``snowbench run`` / ``report`` / ``show`` at
hundreds and thousands of synthetic scans, and the size of the run directory.

    nice .venv/bin/python benchmarks/bench_store.py --scans 200,2000 --filters dror,dsor,lior \\
        --workdir /tmp/bench-store [--json out.json] [--python OTHER_CHECKOUT/.venv/bin/python]
    nice .venv/bin/python benchmarks/bench_store.py --quick      # 20 scans, one filter: a smoke run
    nice .venv/bin/python benchmarks/bench_store.py --prepare --scans 2000 --workdir /tmp/bench-store  # scans only

For every N of ``--scans``:

1. ``snowbench synth`` writes N labelled WADS-64 scans (``--rates`` snowfall rates, one sequence
   each, N / rates scans per rate, seed 0) into ``WORKDIR/synth-N`` once; a later call reuses
   them (the folder's ``synthetic.json`` must match), so two checkouts can be measured on the
   same files.
2. ``snowbench run --filters F --dataset wads --data-root WORKDIR/synth-N --no-cache --no-history
   --jobs J --quiet --out WORKDIR/runs/<label>-N`` (one work unit per filter x sequence).
3. ``snowbench report RUN --out WORKDIR/reports/<label>-N``, then ``snowbench show RUN``.

Every command runs in a fresh interpreter (``--python``, default this one, so ``--python`` of
another checkout's venv measures that checkout's code) through a small wrapper that calls
``snowbench.cli.main`` and, when it returns, writes the process's own peak resident set size
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``: the kernel's high-water mark of that one
process, exact, where polling RSS with psutil could miss a short peak) and, for ``run``, the
largest peak among its finished worker processes (``RUSAGE_CHILDREN``). "Coordinator peak" is
the former. Times are wall seconds of the whole command, interpreter start and imports included
(what a user waits for). The run directory's size excludes the report (written elsewhere).
``--no-cache`` keeps thousands of scans out of the user's scan cache; the scans are decoded from
their files by every unit instead.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_RATES = (0.5, 1.0, 2.0, 4.0)

# Runs one snowbench command in this interpreter and records its own peak RSS (and its finished
# children's largest) in the JSON file named by argv[1].
_WRAPPER = r"""
import json, resource, sys
code = 70
try:
    import snowbench
    from snowbench.cli import main
    code = main(sys.argv[2:])
except SystemExit as exc:
    code = exc.code if isinstance(exc.code, int) else 1
finally:
    me = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    with open(sys.argv[1], "w") as f:
        json.dump({"self_kib": me, "children_kib": kids, "code": code,
                   "snowbench": getattr(sys.modules.get("snowbench"), "__file__", None)}, f)
sys.exit(code)
"""


def _list(text: str, kind=str) -> list:
    return [kind(t) for t in text.split(",") if t.strip()]


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def dir_bytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def measured(python: str, args: list[str], env: dict) -> dict:
    """Run ``snowbench ARGS`` through the wrapper; its wall seconds, peak RSS (MiB), exit code."""
    with tempfile.NamedTemporaryFile("r", suffix=".json", delete=False) as tmp:
        out = tmp.name
    try:
        t0 = time.perf_counter()
        proc = subprocess.run([python, "-c", _WRAPPER, out, *args], env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        try:
            got = json.loads(Path(out).read_text() or "{}")
        except ValueError:
            got = {}
    finally:
        os.unlink(out)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise SystemExit(f"bench_store: `snowbench {' '.join(args)}` exited {proc.returncode}:\n" + "\n".join(tail))
    return {"wall_s": wall, "peak_mib": got.get("self_kib", 0) / 1024, "children_peak_mib": got.get("children_kib", 0) / 1024,
            "snowbench": got.get("snowbench")}


def synth_data(python: str, root: Path, n: int, rates: tuple[float, ...], env: dict) -> tuple[Path, int, float]:
    """WORKDIR/synth-N with ceil(N / rates) scans per rate; reused when its synthetic.json matches."""
    per_rate = math.ceil(n / len(rates))
    want = {"scans_per_rate": per_rate, "rates": list(rates), "seed": 0, "sensor": "wads64"}
    stamp = root / "bench_store.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == want:
        return root, per_rate * len(rates), 0.0
    if root.exists():
        shutil.rmtree(root)
    args = ["synth", "--out", str(root), "--scans", str(per_rate), "--snowfall-mmh", *map(str, rates), "--seed", "0"]
    res = measured(python, args, env)
    root.mkdir(parents=True, exist_ok=True)
    stamp.write_text(json.dumps(want))
    return root, per_rate * len(rates), res["wall_s"]


def bench_one(python: str, workdir: Path, label: str, n: int, filters: list[str], rates, jobs: int, env: dict) -> dict:
    data, n_scans, synth_s = synth_data(python, workdir / f"synth-{n}", n, rates, env)
    run_dir = workdir / "runs" / f"{label}-{n}"
    report_dir = workdir / "reports" / f"{label}-{n}"
    for d in (run_dir, report_dir):
        if d.exists():
            shutil.rmtree(d)
    run = measured(python, ["run", "--filters", ",".join(filters), "--dataset", "wads", "--data-root", str(data),
                            "--no-cache", "--no-history", "--jobs", str(jobs), "--quiet", "--out", str(run_dir)], env)
    size = dir_bytes(run_dir)
    report = measured(python, ["report", str(run_dir), "--out", str(report_dir), "--quiet"], env)
    show = measured(python, ["show", str(run_dir)], env)
    return {"label": label, "scans": n_scans, "filters": filters, "jobs": jobs, "synth_s": synth_s,
            "run_s": run["wall_s"], "coordinator_peak_mib": run["peak_mib"], "worker_peak_mib": run["children_peak_mib"],
            "report_s": report["wall_s"], "report_peak_mib": report["peak_mib"],
            "show_s": show["wall_s"], "show_peak_mib": show["peak_mib"],
            "run_dir_mib": size / (1 << 20), "snowbench": run["snowbench"]}


def markdown(rows: list[dict]) -> str:
    head = ("| code | scans | filters | run s | coordinator peak MiB | largest worker MiB | report s | report peak MiB "
            "| show s | run dir MiB |")
    lines = [head, "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['label']} | {r['scans']} | {','.join(r['filters'])} | {r['run_s']:.1f} | {r['coordinator_peak_mib']:.0f} "
                     f"| {r['worker_peak_mib']:.0f} | {r['report_s']:.1f} | {r['report_peak_mib']:.0f} | {r['show_s']:.2f} "
                     f"| {r['run_dir_mib']:.1f} |")
    return "\n".join(lines)


def scaling(rows: list[dict]) -> list[str]:
    """Per label, the ratio of each time between the largest and smallest N (linear: = the N ratio)."""
    out = []
    for label in dict.fromkeys(r["label"] for r in rows):
        rs = sorted((r for r in rows if r["label"] == label), key=lambda r: r["scans"])
        if len(rs) < 2:
            continue
        a, b = rs[0], rs[-1]
        ratio = b["scans"] / a["scans"]
        parts = ", ".join(f"{k} x{b[k] / a[k]:.2f}" for k in ("run_s", "report_s", "show_s") if a[k] > 0)
        out.append(f"{label}: {a['scans']} -> {b['scans']} scans (x{ratio:g}): {parts}")
    return out


def write_json(path: Path, rows: list[dict]) -> None:
    """The rows so far, with the CPU and the load average when written."""
    path.write_text(json.dumps({"cpu": cpu_name(), "cores": os.cpu_count(), "load": os.getloadavg(), "rows": rows}, indent=1))


def git_commit(python: str) -> str:
    """The commit of the checkout whose snowbench ``python`` imports (short hash, "+dirty" when modified)."""
    try:
        src = subprocess.run([python, "-c", "import snowbench, os; print(os.path.dirname(snowbench.__file__))"],
                             capture_output=True, text=True, check=True).stdout.strip()
        head = subprocess.run(["git", "-C", src, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "-C", src, "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", default="200,2000", help="comma-separated scan counts (default 200,2000)")
    ap.add_argument("--filters", default="dror,dsor,lior", help="comma-separated filters, all in one run (default dror,dsor,lior)")
    ap.add_argument("--rates", default=",".join(map(str, DEFAULT_RATES)),
                    help="snowfall rates in mm/h, one sequence each (default 0.5,1.0,2.0,4.0)")
    ap.add_argument("--workdir", default=None, help="folder for scans, runs and reports (default: a new folder under /tmp); "
                                                    "keep it outside the repository")
    ap.add_argument("--python", default=sys.executable, help="interpreter whose snowbench is measured (default: this one)")
    ap.add_argument("--label", default=None, help="name of the code in the table (default: the checkout's short commit)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes of `snowbench run` (default 2)")
    ap.add_argument("--json", default=None, help="also write the rows as JSON to this file")
    ap.add_argument("--quick", action="store_true", help="20 scans, dror only: a smoke run of the whole path")
    ap.add_argument("--prepare", action="store_true", help="only write the scans of --scans into the workdir, then exit")
    args = ap.parse_args(argv)
    scans = [20] if args.quick else _list(args.scans, int)
    filters = ["dror"] if args.quick else _list(args.filters)
    rates = tuple(_list(args.rates, float))
    if not scans or min(scans) < 1 or not filters or not rates or args.jobs < 1:
        ap.error("--scans, --filters and --rates need at least one value; scans and --jobs >= 1")
    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench-store-"))
    workdir = workdir.resolve()
    if workdir == REPO or REPO in workdir.parents:
        ap.error(f"--workdir {workdir} is inside the repository; choose a folder outside it (e.g. /tmp/bench-store)")
    workdir.mkdir(parents=True, exist_ok=True)
    python = os.path.abspath(args.python) if os.sep in args.python else args.python  # a bare name: found on PATH
    json_out = Path(args.json).resolve() if args.json else None
    # Every command runs in the workdir: `python -c` puts its folder first on sys.path, so a
    # snowbench package in the caller's folder (a checkout) would shadow the one --python has.
    os.chdir(workdir)
    env = dict(os.environ)
    env["SNOWBENCH_HISTORY"] = str(workdir / "history-unused.duckdb")  # no run is recorded (--no-history); nothing to find
    env.setdefault("SNOWBENCH_PROGRESS_S", "3600")
    if args.prepare:
        for n in scans:
            data, n_scans, secs = synth_data(python, workdir / f"synth-{n}", n, rates, env)
            how = f"written in {secs:.0f} s" if secs else "already there"
            print(f"{data}: {n_scans} scans ({how})")
        return 0
    label = args.label or git_commit(python)
    rows = []
    for n in scans:
        row = bench_one(python, workdir, label, n, filters, rates, args.jobs, env)
        rows.append(row)
        # each row as soon as it is measured: a long series stopped half-way keeps its first rows
        print(f"# {markdown([row]).splitlines()[-1]}  (load {os.getloadavg()[0]:.1f})", file=sys.stderr, flush=True)
        if json_out:
            write_json(json_out, rows)
    load = os.getloadavg()
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; load average {load[0]:.1f}; python {platform.python_version()}; "
          f"snowbench {rows[0]['snowbench']}")
    print(f"workdir: {workdir}")
    print()
    print(markdown(rows))
    for line in scaling(rows):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
