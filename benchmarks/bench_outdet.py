"""3D-OutDet (plugin ``snowbench-outdet``) end to end against Open3D ROR, in one process.

One de-duplicated wads-mini frame; each round runs both jobs once, in turn (load changes hit
both alike); figures are medians over rounds, and the ratio outdet / ROR is the figure to
compare across machines (the median of the per-round ratios, with their range). outdet end to
end = kNN (9 nearest, with indices) + features + forward + decision + score
(``predict_with_score``, what runs time); ROR = the ``ror`` filter with its defaults. Each
round also times outdet's stages one by one, as the filter runs them (kNN with indices, rows
in the grid's order; features; forward at the filter's 2 threads; decision + score, mapped
back to the scan's order) and, single-threaded, each layer of the forward pass
(gathers, matrix products, BatchNorm/activation, head) in wall and thread CPU time; the
per-layer replica of :func:`snowbench_outdet.fast.margins` is checked to give the same margins.
Beside each job's wall time it prints the process CPU time (all threads) and the ratio of CPU
times outdet / ROR: the work each does, which moves less with the machine's load.
Threads: ``OMP_NUM_THREADS`` (set it to 2 for the README figure; the filter runs with
``threads=2``). With ``--against REV``, a third job in the same rounds runs the same steps with
``plugins/snowbench-outdet/snowbench_outdet/fast.py`` and ``filters/_gridknn.py`` as they are
at git revision REV (the before/after of a speed change, with its ratio to ROR).

Usage (from the repository root)::

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_outdet.py --rounds 9 [--against main]

``OMP_WAIT_POLICY=PASSIVE`` in the environment makes idle OpenMP workers (numba's kNN threads)
sleep instead of spinning after a parallel region; the header says which policy ran.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

FRAME = "042231"
LAYERS = ("conv1 gather", "conv1 addmm", "BN1 + LeakyReLU", "conv2 + skip gather", "conv2 + BN2 + skip addmm",
          "LeakyReLU", "head addmm (1 channel)")


def layer_times(w, x, d, ind, acc):
    """fast.margins' single-thread path, layer by layer; adds (wall ms, CPU ms) per layer to acc;
    returns the margins (logit 1 - logit 0)."""
    import numpy as np
    import torch
    import torch.nn.functional as fn
    from snowbench_outdet import fast

    n, c, step = len(x), w.b1.shape[0], fast.CHUNK
    t = {k: torch.from_numpy(v) for k, v in vars(w).items()}
    h1 = np.empty((n, c), np.float32)
    h1t = torch.from_numpy(h1)
    g1, g2 = np.empty((step, w.w1flat.shape[0]), np.float32), np.empty((step, w.w2skip.shape[0]), np.float32)
    a, out_t = torch.empty((step, c)), torch.empty((1, n))
    w_head, b_col = t["wmargin"], t["bmargin"][:, None]
    clock = [time.perf_counter(), time.thread_time()]

    def lap(name):
        now = (time.perf_counter(), time.thread_time())
        acc[name][0] += 1e3 * (now[0] - clock[0])
        acc[name][1] += 1e3 * (now[1] - clock[1])
        clock[:] = now

    with fast.torch_threads(1):
        for i0 in range(0, n, step):
            i1 = min(n, i0 + step)
            fast._gather1(x, d, ind, i0, i1, g1), lap("conv1 gather")
            torch.addmm(t["b1"], torch.from_numpy(g1)[:i1 - i0], t["w1flat"], out=h1t[i0:i1]), lap("conv1 addmm")
            fast._bn_lrelu(h1[i0:i1], w.s1, w.t1), lap("BN1 + LeakyReLU")
        for i0 in range(0, n, step):
            i1 = min(n, i0 + step)
            ai = a[:i1 - i0]
            fast._gather(h1, x, ind, i0, i1, g2), lap("conv2 + skip gather")
            torch.addmm(t["t2"], torch.from_numpy(g2)[:i1 - i0], t["w2skip"], out=ai), lap("conv2 + BN2 + skip addmm")
            fn.leaky_relu_(ai, 0.2), lap("LeakyReLU")
            torch.addmm(b_col, w_head, ai.t(), out=out_t[:, i0:i1]), lap("head addmm (1 channel)")
    return out_t.numpy()[0]


def load_at(rev: str, path: str, tmp: str):
    """The module at ``path`` (repository-relative) as it is at git revision ``rev``."""
    import importlib.util

    src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=HERE.parent, capture_output=True, text=True)
    if src.returncode != 0:
        raise SystemExit(f"bench_outdet: cannot read {path} at {rev!r}: {src.stderr.strip()}")
    name = "at_rev_" + Path(path).stem
    file = Path(tmp) / f"{name}.py"
    file.write_text(src.stdout)
    spec = importlib.util.spec_from_file_location(name, file)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def outdet_at(rev: str, net, tmp: str):
    """A job running outdet's inference (kNN, features, forward, decision + score) with fast.py
    and _gridknn.py as they are at ``rev``."""
    import numpy as np
    from snowbench_outdet.filter import MEAN, STD

    fast, grid = (load_at(rev, p, tmp) for p in ("plugins/snowbench-outdet/snowbench_outdet/fast.py", "filters/_gridknn.py"))
    w = fast.EvalWeights(net)

    def job(scan):
        d, ind = grid.grid_knn_sqdist(scan.xyz, 9, return_index=True)
        np.sqrt(d, out=d)
        x = fast.features(scan.xyz, scan.intensity_as("raw255"), d, MEAN, STD)
        if hasattr(fast, "margins"):  # the one-channel head
            z = fast.margins(w, x, d, ind, threads=2)
            return z > 0, (1.0 / (1.0 + np.exp(-z.astype(np.float64)))).astype(np.float32)
        lg = fast.logits(w, x, d, ind, threads=2)
        z = (lg[:, 1] - lg[:, 0]).astype(np.float64)
        return lg[:, 1] > lg[:, 0], (1.0 / (1.0 + np.exp(-z))).astype(np.float32)
    return job


def run_rounds(jobs, scan, rounds):
    """Per-round times of the jobs, outdet's stages and its network's layers (ms)."""
    import numpy as np
    from snowbench_outdet import fast
    from snowbench_outdet.filter import MEAN, STD

    from snowbench.neighbors import knn_self

    times = {k: [] for k in jobs}
    cpu = {k: [] for k in jobs}  # process CPU time, all threads
    stages = {k: [] for k in ("kNN (9, with indices, grid order)", "features", "forward (2 threads)", "decision + score")}
    layers = {k: [] for k in LAYERS}
    w = jobs["outdet"].eval_weights_
    xyz, inten = scan.xyz, scan.intensity_as("raw255")
    for _ in range(rounds):
        for name, f in jobs.items():
            t, c = time.perf_counter(), time.process_time()
            f(scan) if callable(f) else f.predict_with_score(scan) if f.has_score else f.predict_snow(scan)
            times[name].append(1e3 * (time.perf_counter() - t))
            cpu[name].append(1e3 * (time.process_time() - c))
        t0 = time.perf_counter(), time.process_time()
        d, ind, order = knn_self(xyz, 9, return_index=True, grid_order=True)
        t1 = time.perf_counter(), time.process_time()
        x = fast.features(np.take(xyz, order, axis=0), np.take(inten, order), d, MEAN, STD)
        t2 = time.perf_counter(), time.process_time()
        z_rows = fast.margins(w, x, d, ind, threads=2)
        t3 = time.perf_counter(), time.process_time()
        z = np.empty_like(z_rows)
        z[order] = z_rows
        _ = z > 0, (1.0 / (1.0 + np.exp(-z.astype(np.float64)))).astype(np.float32)
        t4 = time.perf_counter(), time.process_time()
        for k, (a, b) in zip(stages, ((t0, t1), (t1, t2), (t2, t3), (t3, t4)), strict=True):
            stages[k].append((1e3 * (b[0] - a[0]), 1e3 * (b[1] - a[1])))  # (wall ms, process CPU ms)
        acc = {k: [0.0, 0.0] for k in LAYERS}
        if not np.array_equal(layer_times(w, x, d, ind, acc), z_rows):
            raise SystemExit("bench_outdet: the per-layer replica's margins differ from fast.margins'")
        for k, v in acc.items():
            layers[k].append(v)
    return times, cpu, stages, layers


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--against", metavar="REV", help="also time outdet's fast.py and _gridknn.py at this git revision")
    args = ap.parse_args()
    import numpy as np
    from _wads import wads_scans

    import snowbench

    scan = wads_scans(frames=[FRAME])[0]
    jobs = {"outdet": snowbench.create_filter("outdet", threads=2), "Open3D ROR": snowbench.create_filter("ror")}
    for f in jobs.values():
        f.prepare()
        f.predict_with_score(scan) if f.has_score else f.predict_snow(scan)  # warm-up (numba compile, caches)
    tmp = tempfile.TemporaryDirectory()
    if args.against:
        jobs[f"outdet at {args.against}"] = outdet_at(args.against, jobs["outdet"].net_, tmp.name)
        if not np.array_equal(jobs[f"outdet at {args.against}"](scan)[0], jobs["outdet"].predict_snow(scan)):
            print(f"note: outdet's masks at {args.against} differ from the working tree's on this frame")
    import numba

    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    print("load before:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    times, cpu_times, stages, layers = run_rounds(jobs, scan, args.rounds)
    print("load after: ", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    med = {k: statistics.median(v) for k, v in times.items()}
    ratios = [a / b for a, b in zip(times["outdet"], times["Open3D ROR"], strict=True)]
    print(f"CPU {cpu}; frame 36/{FRAME}, {len(scan)} points (de-duplicated), {args.rounds} rounds, numba threads "
          f"{numba.get_num_threads()} ({numba.threading_layer()}), OMP_WAIT_POLICY "
          f"{os.environ.get('OMP_WAIT_POLICY', 'unset')}, median ms (wall; process CPU time, all threads):")
    for k, v in med.items():
        print(f"  {k:<24} {v:8.1f}   (range {min(times[k]):.1f}-{max(times[k]):.1f}); CPU {statistics.median(cpu_times[k]):.1f}")
    print("  outdet stages, timed one by one in the same rounds (wall ms; process CPU ms):")
    for k, v in stages.items():
        print(f"    {k:<34} {statistics.median(a for a, _ in v):8.1f}; CPU {statistics.median(c for _, c in v):.1f}")
    net_cpu = sum(statistics.median(v[1] for v in layers[k]) for k in LAYERS)
    print("  forward pass layer by layer, 1 thread (wall ms, thread CPU ms, share of CPU):")
    for k in LAYERS:
        wall, cpu_ms = (statistics.median(v[i] for v in layers[k]) for i in (0, 1))
        print(f"    {k:<26} {wall:8.1f} {cpu_ms:8.1f} {100 * cpu_ms / net_cpu:5.0f} %")
    print(f"  ratio outdet / ROR: {statistics.median(ratios):.2f} (per-round median; range {min(ratios):.2f}-{max(ratios):.2f}; "
          f"ratio of medians {med['outdet'] / med['Open3D ROR']:.2f})")
    cpu_r = [a / b for a, b in zip(cpu_times["outdet"], cpu_times["Open3D ROR"], strict=True)]
    print(f"  ratio of CPU times outdet / ROR: {statistics.median(cpu_r):.2f} (per-round median; range "
          f"{min(cpu_r):.2f}-{max(cpu_r):.2f})")
    knn = stages["kNN (9, with indices, grid order)"]
    print(f"  ratio kNN alone / ROR: {statistics.median(a for a, _ in knn) / med['Open3D ROR']:.2f}; of CPU times "
          f"{statistics.median(c for _, c in knn) / statistics.median(cpu_times['Open3D ROR']):.2f}")
    for k in times:
        if k.startswith("outdet at "):
            r = [a / b for a, b in zip(times[k], times["Open3D ROR"], strict=True)]
            print(f"  ratio {k} / ROR: {statistics.median(r):.2f} (range {min(r):.2f}-{max(r):.2f}); "
                  f"working tree / {k[10:]}: {med['outdet'] / med[k]:.2f}")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
