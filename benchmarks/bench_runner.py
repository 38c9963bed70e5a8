"""Runner throughput: wall time of a run against the sum of its timed filter calls, before and after
issue 16, side by side in one process (ratios; the machine's load hits both alike).

    nice .venv/bin/python benchmarks/bench_runner.py [--repeats 3] [--filters 1,5,12] [--datasets wads,synthetic-default]
    .venv/bin/python benchmarks/bench_runner.py --bound [--rounds 3] [--no-stages] [--before COMMIT]

``--bound`` checks issue 24's run-overhead goal on the CLI itself, see :func:`bound_main`.

Variants, run back to back for every (dataset, filter set):

- ``before``: scan cache off, de-duplication by ``np.unique(axis=0)`` (what the WADS issue text
  measured), run arrays written with ``np.savez_compressed``;
- ``after (cold)``: the scan cache on, starting empty (every scan is a miss in the first unit
  and a hit in every later one), ``dedup_points``, uncompressed arrays;
- ``after (warm)``: the same again with the cache the cold run filled (a second identical run).

Every run is ``run_benchmark`` with the serial executor (in-process: imports are paid once per
process, not per run; ``snowbench run`` adds them, see the README). Per stage, the seconds spent
in: scan load (read, ring, cache; de-dup excluded), de-dup, the timed call (sum of
``latency_ms``), the untimed score pass, counts (confusion counts and range bins), storage (unit
parts and the final tables). ``other`` is the rest (warm-up calls, Scan checks, bookkeeping).
Also times the four de-dup paths on one WADS frame. Counts of every variant are checked equal.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
WADS = REPO.parent / "shared" / "data" / "wads-mini"
FILTER_SETS = {1: ["dror"], 5: ["dror", "dsor", "lior", "dlior", "ddior"],
               12: ["none", "all", "random", "dror", "dsor", "lior", "dlior", "ddior", "ror", "sor", "lisnownet", "liornet"]}
STAGES = ("load", "dedup", "timed call", "score", "counts", "storage")
COUNTS = ["filter_key", "scan_index", "n_points", "n_pred_snow", "n_label_snow", "tp", "fp", "fn", "tn", "ignored"]


def np_unique_dedup(points):
    """The de-dup before issue 16 measured in its text: np.unique over the rows."""
    u, idx, inv = np.unique(points, axis=0, return_index=True, return_inverse=True)
    return u, idx.astype(np.int64), inv.reshape(-1).astype(np.int64)


def compressed_save(path, *, durable=True, **arrays):
    from snowbench.results import atomic_write_bytes

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue(), durable=durable)
    return len(buf.getvalue())


class Stages:
    """Accumulates seconds per stage; nested calls of one stage count once (outermost)."""

    def __init__(self):
        self.sec = dict.fromkeys(STAGES, 0.0)
        self.depth = dict.fromkeys(STAGES, 0)

    def wrap(self, stage, fn):
        def timed(*a, **k):
            self.depth[stage] += 1
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.depth[stage] -= 1
                if self.depth[stage] == 0:
                    self.sec[stage] += time.perf_counter() - t
        return timed


@contextlib.contextmanager
def patched(variant: str, stages: Stages, cache_dir: Path):
    """Install the variant's code paths and the stage timers; undo everything afterwards."""
    import snowbench.datasets._io as io_mod
    import snowbench.datasets.synthetic as syn
    import snowbench.datasets.wads as wads

    import snowbench.evaluate as evaluate
    import snowbench.metrics as metrics
    import snowbench.store as store
    from snowbench.base import SnowFilter

    saved = []

    def put(obj, name, value):
        saved.append((obj, name, getattr(obj, name)))
        setattr(obj, name, value)

    env = {k: os.environ.get(k) for k in ("SNOWBENCH_NO_CACHE", "SNOWBENCH_CACHE")}
    os.environ["SNOWBENCH_CACHE"] = str(cache_dir)
    if variant == "before":
        os.environ["SNOWBENCH_NO_CACHE"] = "1"
        put(io_mod, "dedup_points", np_unique_dedup)  # the WADS reader de-duplicates through _io.build_scan
        put(store, "atomic_save_npz", compressed_save)
    else:
        os.environ.pop("SNOWBENCH_NO_CACHE", None)
    put(io_mod, "dedup_points", stages.wrap("dedup", io_mod.dedup_points))
    for cls in (wads.WADSDataset, syn.DefaultSyntheticDataset):
        put(cls, "load", stages.wrap("load", cls.load))
    put(SnowFilter, "score_snow", stages.wrap("score", SnowFilter.score_snow))
    put(metrics, "confusion_counts", stages.wrap("counts", metrics.confusion_counts))
    put(evaluate, "binned_counts", stages.wrap("counts", evaluate.binned_counts))
    put(store.RunStore, "write_part", stages.wrap("storage", store.RunStore.write_part))
    put(store.RunStore, "finalize", stages.wrap("storage", store.RunStore.finalize))
    try:
        yield
    finally:
        for obj, name, value in reversed(saved):
            setattr(obj, name, value)
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def one_run(variant, dataset, filters, cache_dir, runs_dir):
    import pandas as pd

    from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

    dspec = DatasetSpec.of("wads", root=str(WADS)) if dataset == "wads" else DatasetSpec.of(dataset)
    stages = Stages()
    with patched(variant, stages, cache_dir):
        t = time.perf_counter()
        run_dir = run_benchmark([FilterSpec.of(f) for f in filters], [dspec], runs_dir=runs_dir, command="bench_runner")
        wall = time.perf_counter() - t
    rec = pd.read_csv(run_dir / "records.csv")
    assert (rec["status"] == "ok").all(), rec.loc[rec["status"] != "ok", "error"].tolist()[:3]
    stages.sec["timed call"] = float(rec["latency_ms"].sum()) / 1e3
    stages.sec["load"] -= stages.sec["dedup"]  # de-dup runs inside load
    return wall, dict(stages.sec), rec[COUNTS].sort_values(["filter_key", "scan_index"]).reset_index(drop=True)


def bench_dedup(repeats: int) -> list[str]:
    from snowbench.datasets import _io

    pts = _io.read_bin(WADS / "sequences" / "36" / "velodyne" / "042223.bin")
    cases = {"np.unique(axis=0) (before)": lambda: np_unique_dedup(pts),
             "lexsort of 4 columns (main at 8de950f)": lambda: _io._dedup_from_order(pts, _io._dedup_lexsort(pts)),
             "64-bit rank keys (dedup_points of issue 16)": lambda: _io._dedup_from_order(pts, _io._dedup_rank_keys(pts)),
             "dedup_points: stable sort of the first word (issue 24)": lambda: _io.dedup_points(pts)}
    t = {k: [] for k in cases}
    for _ in range(max(repeats, 5)):
        for k, f in cases.items():
            t0 = time.perf_counter()
            f()
            t[k].append(time.perf_counter() - t0)
    base = np.median(t["np.unique(axis=0) (before)"])
    lines = [f"de-dup of frame 36/042223 ({pts.shape[0]:,} raw points), median of {max(repeats, 5)}:",
             "| method | ms | speed-up vs np.unique |", "|---|---|---|"]
    lines += [f"| {k} | {1e3 * np.median(v):.1f} | {base / np.median(v):.1f}x |" for k, v in t.items()]
    return lines


BOUND_FILTERS = "dror,dsor,lior,dlior,ddior"


def _cli_argv(out: Path) -> list[str]:
    return ["run", "--filters", BOUND_FILTERS, "--dataset", "wads", "--data-root", str(WADS), "--quiet", "--out", str(out)]


def _timed_sum_s(run_dir: Path) -> float:
    """The sum of ``latency_ms`` of a run's records.csv, in seconds (every row must be ok)."""
    import csv

    with open(run_dir / "records.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    bad = [r["error"] for r in rows if r["status"] != "ok"]
    if bad or len(rows) != 60:
        raise SystemExit(f"bench_runner: the run in {run_dir} has {len(rows)} records, {len(bad)} failed: {bad[:2]}")
    return sum(float(r["latency_ms"]) for r in rows) / 1e3


def _counts_of(run_dir: Path) -> list[tuple]:
    import csv

    with open(run_dir / "records.csv", newline="") as fh:
        return sorted(tuple(r[c] for c in COUNTS) for r in csv.DictReader(fh))


def _one_cli_run(tmp: Path, tag: str, history: Path | None, trace: Path | None = None,
                 before: Path | None = None) -> tuple[float, float, Path, float]:
    """One ``snowbench run`` (a new process) with a new, empty scan cache: (wall s, timed s, run
    dir, cpu s of the run's processes). ``before``: a tree made by :func:`_before_tree`, put
    first on ``PYTHONPATH``."""
    import subprocess

    cache, out = tmp / f"cache-{tag}", tmp / f"run-{tag}"
    cache.mkdir()
    env = dict(os.environ, SNOWBENCH_CACHE=str(cache))
    env.pop("SNOWBENCH_NO_CACHE", None)
    if history is not None:
        env["SNOWBENCH_HISTORY"] = str(history)
    cwd, cmd = REPO, [str(Path(sys.executable).with_name("snowbench"))]
    if before is not None:  # its own entry point (older trees have no console_main); cwd not on sys.path first
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(before), env.get("PYTHONPATH", "")) if p)
        cwd, cmd = tmp, [sys.executable, "-c", "import sys; from snowbench.cli import main; sys.exit(main())"]
    if trace is not None:
        env["SB_TRACE"] = str(trace)
        cmd = [sys.executable, str(REPO / "benchmarks" / "_runner_trace.py")]
    ru0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.monotonic()
    proc = subprocess.run(cmd + _cli_argv(out), env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall, ru1 = time.monotonic() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)  # the CLI and its reaped workers
    if proc.returncode:
        raise SystemExit(f"bench_runner: snowbench run exited {proc.returncode}: {proc.stderr.strip()[-2000:]}")
    if trace is not None:
        with open(trace, "a") as fh:
            fh.write(f"0\tbench\tprocess: launch to exit (cpu: of the run's processes)\t{t0:.6f}\t{t0 + wall:.6f}\t{cpu:.6f}\n")
    return wall, _timed_sum_s(out), out, cpu


def _before_tree(commit: str, tmp: Path) -> Path:
    """The ``snowbench`` package of ``commit`` laid out for ``PYTHONPATH`` (``filters/`` and
    ``datasets/`` inside it, as the installed package maps them), with a ``sitecustomize`` that
    drops this checkout's editable-install finder, so that the CLI and its spawned workers
    import that commit's code (the outdet plugin stays this checkout's)."""
    import subprocess

    src, tree = tmp / "before-src", tmp / "before"
    src.mkdir()
    archive = subprocess.run(["git", "archive", commit], cwd=REPO, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    tree.mkdir()
    shutil.copytree(src / "snowbench", tree / "snowbench")
    shutil.copytree(src / "filters", tree / "snowbench" / "filters")
    shutil.copytree(src / "datasets", tree / "snowbench" / "datasets")
    if (src / "liornet").is_dir():
        shutil.copytree(src / "liornet", tree / "liornet")
    (tree / "sitecustomize.py").write_text(
        "import sys\nsys.meta_path[:] = [f for f in sys.meta_path if '__editable___snowbench_0_1_0' not in repr(f)]\n")
    return tree


def _stage_table(trace: Path) -> list[str]:
    """Per process and stage: calls, summed seconds, first start and last end after the launch."""
    rows = [line.rstrip("\n").split("\t") for line in open(trace) if line.strip()]
    t0 = min(float(r[3]) for r in rows if r[1] == "bench")
    agg: dict = {}
    for _pid, role, stage, a, b, cpu in rows:
        k = (role, stage)
        n, tot, ctot, lo, hi = agg.get(k, (0, 0.0, 0.0, float("inf"), 0.0))
        if float(a) == 0:  # a total without a time span (the gc passes)
            agg[k] = (n + 1, tot + float(b), ctot, lo, hi)
            continue
        agg[k] = (n + 1, tot + float(b) - float(a), ctot + float(cpu), min(lo, float(a) - t0), max(hi, float(b) - t0))
    lines = ["| process | stage | calls | wall s (sum) | cpu s (sum) | from s | to s |", "|---|---|---|---|---|---|---|"]
    for (role, stage), (n, tot, ctot, lo, hi) in sorted(agg.items(), key=lambda kv: (kv[1][3], kv[0][0])):
        span = f"{lo:.3f} | {hi:.3f}" if hi else "- | -"
        lines.append(f"| {role} | {stage} | {n} | {tot:.3f} | {ctot:.3f} | {span} |")
    return lines


def _bound_rounds(tmp: Path, hist: Path, rounds: int, before: Path | None) -> list[bool]:
    """The rounds (each ``before`` then this code when ``before`` is given), printed as they end."""
    variants = [("before", before), ("this code", None)] if before is not None else [("this code", None)]
    print("| round | code | wall s | timed calls s | 1.5 x timed + 1.5 s | met | wall - timed s | cpu s | load avg (1 min) before, after |")
    print("|---|---|---|---|---|---|---|---|---|", flush=True)
    met, counts = [], None
    for r in range(1, rounds + 1):
        for name, tree in variants:
            load0 = os.getloadavg()[0]
            wall, timed, out, cpu = _one_cli_run(tmp, f"r{r}-{name.replace(' ', '-')}", hist, before=tree)
            bound = 1.5 * timed + 1.5
            if tree is None:
                met.append(wall <= bound)
            c = _counts_of(out)
            if counts is not None and c != counts:
                raise SystemExit(f"bench_runner: counts of round {r} ({name}) differ from the first run's")
            counts = c
            print(f"| {r} | {name} | {wall:.2f} | {timed:.2f} | {bound:.2f} | {'yes' if wall <= bound else 'no'} | "
                  f"{wall - timed:.2f} | {cpu:.2f} | {load0:.2f}, {os.getloadavg()[0]:.2f} |", flush=True)
    return met


def bound_main(rounds: int, stages: bool, history: str | None, before: str | None = None) -> int:
    """Issue 24's bound on the CLI: ``rounds`` runs of ``snowbench run --filters
    dror,dsor,lior,dlior,ddior --dataset wads --data-root ../shared/data/wads-mini`` back to back,
    each a new process with a new empty scan cache (``SNOWBENCH_CACHE``) and the default
    executor; wall = launch to exit, timed = the sum of ``latency_ms`` in ``records.csv``; the
    bound is wall <= 1.5 x timed + 1.5 s. The history is recorded (the default): into
    ``history`` if given, else into one new temporary file that the rounds share. With
    ``before`` (a commit), each round first runs that commit's code (:func:`_before_tree`,
    after one untimed run that fills its numba cache). Then, unless ``stages`` is False, one
    more run under ``benchmarks/_runner_trace.py`` prints where its time went (coordinator and
    worker). Counts must be equal in every run. Exit 1 if a round of this code missed the bound."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-bound-"))
    hist = Path(history) if history else tmp / "history.duckdb"
    print(f"machine: {_cpu_name()}, {os.cpu_count()} CPUs; python {sys.version.split()[0]}")
    print(f"command: SNOWBENCH_CACHE=<new empty dir> snowbench {' '.join(_cli_argv(Path('OUT')))}; history {hist}")
    tree = None
    if before:
        tree = _before_tree(before, tmp)
        _one_cli_run(tmp, "before-warm-up", tmp / "warm-up.duckdb", before=tree)
        print(f"before: commit {before}, from {tree}")
    met = _bound_rounds(tmp, hist, rounds, tree)
    print(f"bound met in {sum(met)} of {rounds} rounds of this code; counts equal in every run: yes")
    if stages:
        trace = tmp / "trace.tsv"
        wall, timed, _, _ = _one_cli_run(tmp, "trace", hist, trace=trace)
        print(f"\nstage split of one more run under benchmarks/_runner_trace.py (wall {wall:.2f} s, timed {timed:.2f} s, "
              f"load {os.getloadavg()[0]:.2f}); seconds after its launch:")
        for line in _stage_table(trace):
            print(line)
    shutil.rmtree(tmp, ignore_errors=True)
    return 0 if all(met) else 1


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _bound_cli() -> int:
    bp = argparse.ArgumentParser(description="issue 24's run-overhead bound on the CLI")
    bp.add_argument("--bound", action="store_true")
    bp.add_argument("--rounds", type=int, default=3)
    bp.add_argument("--no-stages", action="store_true", help="skip the traced run and its stage split")
    bp.add_argument("--history", help="history file the runs record into (default: a new temporary one)")
    bp.add_argument("--before", metavar="COMMIT", help="also run this commit's code first in every round (git archive)")
    a = bp.parse_args()
    return bound_main(a.rounds, not a.no_stages, a.history, a.before)


def _variant_runs(dataset: str, k: int, repeats: int, tmp: Path, syn_root: Path) -> dict:
    """{variant: [(wall, stages)] * repeats} for the ``k``-filter set on ``dataset``; counts checked equal."""
    filters = FILTER_SETS[k]
    res: dict = {"before": [], "after (cold)": [], "after (warm)": []}
    for rep in range(repeats):
        cdir = tmp / f"cache-{dataset}-{k}-{rep}"
        cdir.mkdir()
        if dataset == "synthetic-default":  # the file set, not the scan cache, is shared
            os.symlink(syn_root, cdir / syn_root.name)
        counts = []
        for variant in res:
            wall, st, cnt = one_run(variant.split(" ")[0], dataset, filters, cdir, tmp / "runs")
            res[variant].append((wall, st))
            counts.append(cnt)
        for c in counts[1:]:
            assert c.equals(counts[0]), f"{dataset} {k} filters: counts differ between variants"
    return res


def main() -> None:
    if "--bound" in sys.argv[1:]:
        raise SystemExit(_bound_cli())
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=1, help="runs of every variant (medians reported)")
    ap.add_argument("--filters", default="1,5,12", help="filter-set sizes, from 1, 5, 12")
    ap.add_argument("--datasets", default="wads,synthetic-default")
    args = ap.parse_args()
    sizes = [int(s) for s in args.filters.split(",")]
    names = [d.strip() for d in args.datasets.split(",")]
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f} at start, numpy {np.__version__}, python {sys.version.split()[0]}")
    for line in bench_dedup(args.repeats):
        print(line)
    tmp = Path(tempfile.mkdtemp(prefix="bench-runner-"))
    # synthetic-default's own file set lives under SNOWBENCH_CACHE too: make it once, share it.
    os.environ["SNOWBENCH_CACHE"] = str(tmp / "shared")
    from snowbench.registry import datasets as reg

    reg.create("synthetic-default").ensure()
    syn_root = reg.create("synthetic-default").root
    # Imports, numba compilation and model loads once, before anything is timed.
    import snowbench.runner as runner

    for dataset in names:
        dspec = runner.DatasetSpec.of("wads", root=str(WADS)) if dataset == "wads" else runner.DatasetSpec.of(dataset)
        runner.run_benchmark([runner.FilterSpec.of(f) for f in FILTER_SETS[max(sizes)]], [dspec],
                             runs_dir=tmp / "warmup", max_scans=1, command="bench_runner warm-up")
    print(f"\nruns: median of {args.repeats}; seconds; ratio = wall / timed calls; each row printed when done")
    print("| dataset | filters | variant | wall s | timed calls s | ratio | " + " | ".join(STAGES[:2] + STAGES[3:]) + " | other |")
    print("|---|---|---|---|---|---|" + "---|" * (len(STAGES) - 1) + "---|", flush=True)
    for dataset in names:
        for k in sizes:
            res = _variant_runs(dataset, k, args.repeats, tmp, syn_root)
            for variant, vals in res.items():
                wall = float(np.median([w for w, _ in vals]))
                st = {s: float(np.median([v[1][s] for v in vals])) for s in STAGES}
                other = wall - sum(st.values())
                print(f"| {dataset} | {k} | {variant} | {wall:.2f} | {st['timed call']:.2f} | {wall / st['timed call']:.2f} | "
                      + " | ".join(f"{st[s]:.2f}" for s in STAGES if s != "timed call") + f" | {other:.2f} |", flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    print("counts (records.csv) equal across the variants of every row: yes (asserted)")
    print(f"load average {os.getloadavg()[0]:.1f} at end")


if __name__ == "__main__":
    main()
