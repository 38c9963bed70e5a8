"""Learned filters on a CPU, per stage, beside a published-shape LiSnowNet forward and Open3D ROR.

One wads-mini frame (de-duplicated, 64 x 2048 range image), batch 1, every figure the median
of interleaved rounds (each round runs every job once, in turn, so load changes hit all jobs
alike), for 1 and 2 torch threads, in one process. Jobs:

- ``published LiSnowNet forward``: :mod:`_lisnownet_published`, a forward of the official
  shape (1, 2, 64, 2048) and parameter count (1,462,450) rebuilt from the published layer
  list, random weights, no projection: the "official forward" the LiSnowNet speed goal is
  set against (README);
- ``Open3D ROR``: the ``ror`` filter with its defaults (Open3D ``remove_radius_outlier``,
  nb_points 3, radius 0.08 m; Open3D's own threads, not torch's);
- LiSnowNet and LIORNet per stage (projection, second pass, network, back-projection), end to
  end (``predict_with_score``: mask and score, as runs time them) and end to end on the
  reference path (``backend="torch-reference"``: the trained modules unchanged);
- LIORNet with ``backend="torch-bf16"`` (numerically different; bound in the README);
- the exported backends (:mod:`snowbench.nn.backends`), network alone and end to end:
  ``backend="onnxruntime"`` for both filters, ``backend="openvino"`` and
  ``backend="openvino-int8"`` for LIORNet, each where its runtime is installed
  (``snowbench[onnx]``, ``snowbench[openvino]``, both for int8); the first run exports the
  networks to ONNX and quantises LIORNet's (cached by weights digest, not timed);
- LIORNet's distilled student (``weights="student"``: a U-Net of base width 4, its own accuracy
  in liornet/weights/README.md), network and end to end with ``backend="torch"``, and end to end
  with ``backend="openvino"`` where OpenVINO is installed;
- ``range-image projection alone``: :func:`snowbench.projection.project_scan` (ring, column,
  nearest-wins winners), the part the 8 ms goal of docs/learned-speed.md is set for.

Then the oversubscription rows: the end-to-end time per scan of a learned filter in a process
alone (``SNOWBENCH_WORKERS=1``: threads = all usable cores) against two processes at once
(``SNOWBENCH_WORKERS=2``: the thread policy gives each cores // 2), and, for contrast, two
processes at once that each use every core (what torch's default thread count does).

The load average (``uptime``) is printed before and after: on a shared machine, compare
figures only within one run.

Usage (from the repository root)::

    nice .venv/bin/python benchmarks/bench_learned.py                   # 7 rounds
    nice .venv/bin/python benchmarks/bench_learned.py --rounds 11 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

FRAME = "042231"


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        one, five, fifteen = os.getloadavg()
        return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f}"


def _scan():
    from _wads import wads_scans

    return wads_scans(frames=[FRAME])[0]


def _jobs(scan):
    """name -> callable, for one thread count (set by the caller)."""
    import _lisnownet_published
    import torch
    from snowbench.filters.lisnownet import FEATURE_CHANNELS, LiSnowNet, snow_rule
    from snowbench.filters.lisnownet.model import residual_image

    from liornet.data import second_pass_points
    from liornet.filter import LIORNetFilter
    from liornet.inference import _features, build_pass_images, forward_probabilities
    from snowbench.nn.rangeimage import scan_to_range_image
    from snowbench.projection import project_scan, project_subset
    from snowbench.provenance import native_bf16
    from snowbench.registry import filters

    published = _lisnownet_published.build()
    img_lsn, proj_lsn = scan_to_range_image(scan, FEATURE_CHANNELS)  # (2, 64, 2048)
    x_pub = torch.from_numpy(img_lsn)[None]

    lsn = LiSnowNet()
    lsn_ref = LiSnowNet(backend="torch-reference")
    lior = LIORNetFilter()
    lior_ref = LIORNetFilter(backend="torch-reference")
    # The filter refuses bf16 on a CPU without bfloat16 instructions; its network is still timed
    # (emulated) so the cost of emulation is on record.
    # The bf16 network is the float32 inference copy under autocast, so it is timed on lior's.
    bf16_native = native_bf16()
    lior_bf16 = LIORNetFilter(backend="torch-bf16") if bf16_native else None
    student = LIORNetFilter(weights="student")  # the distilled U-Net of base width 4
    ror = filters.create("ror")
    exported = _exported_filters()  # (filter name, backend) -> prepared filter
    learned = tuple(f for f in (lsn, lsn_ref, lior, lior_ref, lior_bf16, student, *exported.values()) if f is not None)
    for f in learned:
        f.prepare()
    res = residual_image(lsn.infer_model_, img_lsn)
    z, inten, rng = scan.xyz[:, 2], scan.intensity_as("unit"), scan.range
    images, passes = build_pass_images(scan)
    probs = forward_probabilities(lior.infer_net_, images)

    def published_forward():
        with torch.inference_mode():
            published(x_pub)

    def lior_projection():
        proj0 = project_scan(scan)
        return proj0, proj0.image(_features(scan, "auto"), fill=np.float32(0.0))

    proj0 = passes[0][0]
    feats = _features(scan, "auto")

    def lior_second_pass():
        members = np.flatnonzero(second_pass_points(proj0, rng))
        return project_subset(proj0, scan.xyz, members).image(feats[members], fill=np.float32(0.0))

    def lior_back_projection():
        out = np.zeros(len(scan), np.float32)
        for prob_img, (proj, members, decided) in zip(probs, passes, strict=True):
            out[members[decided]] = proj.back_project(prob_img)[decided]
        out = np.where(lior._pp_keep(scan), out, np.float32(0.0))
        return out > 0.5

    def lsn_back_projection():
        score = proj_lsn.back_project(res[0] * res[1] ** 3)
        return snow_rule(score, z, inten, rng, tau=8e-3)

    jobs = {
        "published LiSnowNet forward (1, 2, 64, 2048)": published_forward,
        "Open3D ROR (ror filter)": lambda: ror.predict_snow(scan),
        "LiSnowNet: projection": lambda: scan_to_range_image(scan, FEATURE_CHANNELS),
        "LiSnowNet: network": lambda: residual_image(lsn.infer_model_, img_lsn),
        "LiSnowNet: back-projection + rule": lsn_back_projection,
        "LiSnowNet end to end": lambda: lsn.predict_with_score(scan),
        "LiSnowNet end to end, reference path": lambda: lsn_ref.predict_with_score(scan),
        "LIORNet: projection (first pass)": lior_projection,
        "LIORNet: second-pass image": lior_second_pass,
        "LIORNet: network (both images, one batch)": lambda: forward_probabilities(lior.infer_net_, images),
        "LIORNet: back-projection + PP": lior_back_projection,
        "LIORNet end to end": lambda: lior.predict_with_score(scan),
        "LIORNet end to end, reference path": lambda: lior_ref.predict_with_score(scan),
        "LIORNet network, bf16" + ("" if bf16_native else " (emulated: no bf16 instructions)"):
            lambda: forward_probabilities(lior.infer_net_, images, backend="torch-bf16"),
    }
    if bf16_native:
        jobs["LIORNet end to end, bf16"] = lambda: lior_bf16.predict_with_score(scan)
    jobs["LIORNet student: network (both images, one batch)"] = lambda: forward_probabilities(student.infer_net_, images)
    jobs["LIORNet student end to end"] = lambda: student.predict_with_score(scan)
    jobs["range-image projection alone (project_scan)"] = lambda: project_scan(scan)
    jobs.update(_exported_jobs(exported, scan, img_lsn, images))
    return jobs, learned, len(passes)


def _exported_jobs(exported: dict, scan, img_lsn, images) -> dict:
    from liornet.inference import forward_probabilities

    jobs = {}
    for (name, backend), f in exported.items():
        if name == "lisnownet":
            jobs[f"LiSnowNet: network, {backend}"] = lambda f=f: f.infer_model_(img_lsn[None])
            jobs[f"LiSnowNet end to end, {backend}"] = lambda f=f: f.predict_with_score(scan)
        elif name == "liornet-student":
            jobs[f"LIORNet student end to end, {backend}"] = lambda f=f: f.predict_with_score(scan)
        else:
            jobs[f"LIORNet: network, {backend}"] = lambda f=f: forward_probabilities(f.infer_net_, images, backend=f.backend)
            jobs[f"LIORNet end to end, {backend}"] = lambda f=f: f.predict_with_score(scan)
    return jobs


def _exported_filters() -> dict:
    """The filters with an exported backend whose runtime is installed, prepared (export once)."""
    from snowbench.errors import MissingDependencyError
    from snowbench.registry import filters

    out = {}
    for name, backend in (("lisnownet", "onnxruntime"), ("liornet", "onnxruntime"), ("liornet", "openvino"),
                          ("liornet", "openvino-int8"), ("liornet-student", "openvino")):
        f = (filters.create("liornet", backend=backend, weights="student") if name == "liornet-student"
             else filters.create(name, backend=backend))
        try:
            f.prepare()
        except MissingDependencyError as exc:
            print(f"# skipped {name} backend={backend}: {exc}")
            continue
        out[(name, backend)] = f
    return out


def measure(rounds: int, threads: list[int], scan) -> dict:
    import torch

    from snowbench.threads import torch_threads

    jobs, learned, n_passes = _jobs(scan)
    times = {(t, k): [] for t in threads for k in jobs}
    for t in threads:  # warm-up
        for f in learned:
            f.threads = t
        with torch_threads(t):
            for fn in jobs.values():
                fn()
    for _ in range(rounds):
        for t in threads:
            for f in learned:
                f.threads = t
            with torch_threads(t):
                assert torch.get_num_threads() == t
                for k, fn in jobs.items():
                    t0 = time.perf_counter()
                    fn()
                    times[(t, k)].append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": {f"{k} @{t}": statistics.median(v) for (t, k), v in times.items()},
            "jobs": list(jobs), "lior_passes": n_passes}


# ---- where LIORNet's network time goes ----------------------------------------------------
def lior_blocks(scan, rounds: int, threads: int) -> dict:
    """Median ms per U-Net++ block X^{i,j} of LIORNet's torch inference copy (forward hooks,
    both pass images in one batch), and the rest of the forward (pooling, upsampling,
    concatenation, head) as ``other``."""
    from liornet.filter import LIORNetFilter
    from liornet.inference import build_pass_images, forward_probabilities
    from snowbench.threads import torch_threads

    f = LIORNetFilter(threads=threads)
    f.prepare()
    images, _ = build_pass_images(scan)
    net = f.infer_net_
    per = {}
    t_start = {}

    def pre(name):
        return lambda m, a: t_start.__setitem__(name, time.perf_counter())

    def post(name):
        return lambda m, a, o: per.setdefault(name, []).append((time.perf_counter() - t_start[name]) * 1e3)

    handles = [b.register_forward_pre_hook(pre(k)) for k, b in net.blocks.items()]
    handles += [b.register_forward_hook(post(k)) for k, b in net.blocks.items()]
    total = []
    with torch_threads(threads):
        forward_probabilities(net, images)  # warm-up
        per.clear()
        for _ in range(rounds):
            t0 = time.perf_counter()
            forward_probabilities(net, images)
            total.append((time.perf_counter() - t0) * 1e3)
    for h in handles:
        h.remove()
    out = {f"X^{{{k.replace('_', ',')}}}": statistics.median(v) for k, v in per.items()}
    out["other"] = statistics.median(total) - sum(out.values())
    out["whole network"] = statistics.median(total)
    return out


# ---- OpenVINO runtime settings for LIORNet's network ---------------------------------------
def _ov_compile_seconds(path, cfg: dict) -> float:
    import openvino as ov

    t0 = time.perf_counter()
    ov.Core().compile_model(str(path), "CPU", cfg)
    return time.perf_counter() - t0


def ov_settings(scan, rounds: int, threads: int) -> dict:
    """LIORNet's network (both pass images) under OpenVINO settings, float32 and int8 files of
    the filters' own backends, interleaved rounds, median ms; and compile seconds in a fresh
    ``ov.Core`` without and with ``CACHE_DIR`` (cold: an empty folder, warm: the same again)."""
    import tempfile

    import openvino as ov

    from liornet.filter import LIORNetFilter
    from liornet.inference import build_pass_images

    images = np.ascontiguousarray(build_pass_images(scan)[0], dtype=np.float32)
    base = {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY"}
    variants = {"as the backend (pinning default)": (base, False), "CPU pinning off": ({**base, "ENABLE_CPU_PINNING": False}, False),
                "CPU pinning on": ({**base, "ENABLE_CPU_PINNING": True}, False), "two batch-1 calls": (base, True),
                "1 thread": ({**base, "INFERENCE_NUM_THREADS": 1}, False)}
    jobs, compile_s = {}, {}
    for backend in ("openvino", "openvino-int8"):
        f = LIORNetFilter(backend=backend, threads=threads)
        f.prepare()
        path = f.infer_net_.onnx_path
        with tempfile.TemporaryDirectory() as d:
            compile_s[backend] = {"no cache": _ov_compile_seconds(path, base),
                                  "cache cold": _ov_compile_seconds(path, {**base, "CACHE_DIR": d}),
                                  "cache warm": _ov_compile_seconds(path, {**base, "CACHE_DIR": d})}
        for name, (cfg, split) in variants.items():
            req = ov.Core().compile_model(str(path), "CPU", cfg).create_infer_request()
            if split:
                jobs[f"{backend}, {name}"] = lambda req=req: [req.infer({0: images[i:i + 1]})[0].copy() for i in range(len(images))]
            else:
                jobs[f"{backend}, {name}"] = lambda req=req: req.infer({0: images})[0]
    times = {k: [] for k in jobs}
    for fn in jobs.values():  # warm-up
        fn()
    for _ in range(rounds):
        for k, fn in jobs.items():
            t0 = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": {k: statistics.median(v) for k, v in times.items()}, "compile_s": compile_s}


def _print_ov_settings(res: dict, threads: int) -> None:
    print(f"\n| LIORNet network under OpenVINO settings ({threads} threads unless named) | ms |\n|---|---|")
    for k, v in res["median_ms"].items():
        print(f"| {k} | {v:.1f} |")
    print("\n| OpenVINO compile (fresh Core) | no cache s | CACHE_DIR cold s | CACHE_DIR warm s |\n|---|---|---|---|")
    for k, v in res["compile_s"].items():
        print(f"| {k} | {v['no cache']:.2f} | {v['cache cold']:.2f} | {v['cache warm']:.2f} |")


# ---- oversubscription: separate processes -------------------------------------------------
def worker(name: str, scans: int, threads: int | None) -> None:
    from snowbench.registry import filters

    scan = _scan()
    f = filters.create(name, threads=threads)
    f.prepare()
    f.predict_with_score(scan)
    ms = []
    for _ in range(scans):
        t0 = time.perf_counter()
        f.predict_with_score(scan)
        ms.append((time.perf_counter() - t0) * 1e3)
    from snowbench.threads import resolve_threads

    print(json.dumps({"median_ms": statistics.median(ms), "torch_threads": resolve_threads(threads)}))


def _spawn(name, scans, workers_env, threads, n):
    env = dict(os.environ, SNOWBENCH_WORKERS=str(workers_env))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", name, "--scans", str(scans)]
    if threads is not None:
        cmd += ["--worker-threads", str(threads)]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True) for _ in range(n)]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    return statistics.median(o["median_ms"] for o in outs), outs[0]["torch_threads"]


def oversubscription(name: str, scans: int, repeats: int) -> dict:
    from snowbench.threads import usable_cores

    cores = usable_cores()
    res = {"alone": [], "two_policy": [], "two_all_cores": []}
    thr = {}
    for _ in range(repeats):  # interleaved
        ms, thr["alone"] = _spawn(name, scans, 1, None, 1)
        res["alone"].append(ms)
        ms, thr["two_policy"] = _spawn(name, scans, 2, None, 2)
        res["two_policy"].append(ms)
        ms, thr["two_all_cores"] = _spawn(name, scans, 1, cores, 2)
        res["two_all_cores"].append(ms)
    return {k: statistics.median(v) for k, v in res.items()} | {"threads": thr}


RATIOS = {
    "LiSnowNet / published forward": ("LiSnowNet end to end", "published LiSnowNet forward (1, 2, 64, 2048)"),
    "LiSnowNet / ROR": ("LiSnowNet end to end", "Open3D ROR (ror filter)"),
    "LIORNet / ROR": ("LIORNet end to end", "Open3D ROR (ror filter)"),
    "LIORNet bf16 / ROR": ("LIORNet end to end, bf16", "Open3D ROR (ror filter)"),
    "LiSnowNet onnxruntime / published forward": ("LiSnowNet end to end, onnxruntime",
                                                  "published LiSnowNet forward (1, 2, 64, 2048)"),
    "LIORNet onnxruntime / ROR": ("LIORNet end to end, onnxruntime", "Open3D ROR (ror filter)"),
    "LIORNet openvino / ROR": ("LIORNet end to end, openvino", "Open3D ROR (ror filter)"),
    "LIORNet openvino-int8 / ROR": ("LIORNet end to end, openvino-int8", "Open3D ROR (ror filter)"),
    "LIORNet student / ROR": ("LIORNet student end to end", "Open3D ROR (ror filter)"),
    "LIORNet student openvino / ROR": ("LIORNet student end to end, openvino", "Open3D ROR (ror filter)"),
    "LiSnowNet reference / optimised": ("LiSnowNet end to end, reference path", "LiSnowNet end to end"),
    "LIORNet reference / optimised": ("LIORNet end to end, reference path", "LIORNet end to end"),
}


def _print_stage_table(med: dict, jobs: list, ths: list) -> dict:
    """Print the per-job medians and the :data:`RATIOS` rows; return the ratios."""
    print("\n| job | " + " | ".join(f"{t} thread{'s' if t > 1 else ''} ms" for t in ths) + " |")
    print("|---|" + "---|" * len(ths))
    for k in jobs:
        print(f"| {k} | " + " | ".join(f"{med[f'{k} @{t}']:.1f}" for t in ths) + " |")
    out_ratios = {}
    for name, (a, b) in RATIOS.items():
        if f"{a} @{ths[0]}" not in med:
            continue
        vals = [med[f"{a} @{t}"] / med[f"{b} @{t}"] for t in ths]
        out_ratios[name] = vals
        print(f"| ratio {name} | " + " | ".join(f"{v:.2f}x" for v in vals) + " |")
    return out_ratios


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--over-scans", type=int, default=5, help="scans per process in the oversubscription rows")
    ap.add_argument("--over-repeats", type=int, default=2)
    ap.add_argument("--no-over", action="store_true", help="skip the oversubscription rows")
    ap.add_argument("--blocks", action="store_true", help="also time LIORNet's network per U-Net++ block (last thread count)")
    ap.add_argument("--ov-settings", action="store_true",
                    help="also time LIORNet's network under OpenVINO settings and compile with/without CACHE_DIR (last thread count)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--scans", type=int, default=5, help=argparse.SUPPRESS)
    ap.add_argument("--worker-threads", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.worker, args.scans, args.worker_threads)
        return 0
    import torch

    scan = _scan()
    load_before = _uptime()
    print(f"# bench_learned: wads-mini {FRAME} (de-duplicated), {len(scan)} points; torch {torch.__version__}; "
          f"{args.rounds} interleaved rounds, medians")
    from snowbench.provenance import kernel_class, machine_info

    mi = machine_info()
    print(f"# CPU: {mi['cpu_model']} ({mi['isa']}), {mi['cpu_count']} cores; kernels: {kernel_class()}")
    print(f"# load before: {load_before}")
    m = measure(args.rounds, args.threads, scan)
    med = m["median_ms"]
    ths = args.threads
    out_ratios = _print_stage_table(med, m["jobs"], ths)
    over = {}
    if not args.no_over:
        print("\n| oversubscription (separate processes, end to end per scan) | alone | two at once, thread policy | "
              "two at once, every core each | policy / alone |")
        print("|---|---|---|---|---|")
        for name in ("lisnownet", "liornet"):
            o = oversubscription(name, args.over_scans, args.over_repeats)
            over[name] = o
            t = o["threads"]
            print(f"| {name} | {o['alone']:.0f} ms ({t['alone']} thr) | {o['two_policy']:.0f} ms ({t['two_policy']} thr) | "
                  f"{o['two_all_cores']:.0f} ms ({t['two_all_cores']} thr) | {o['two_policy'] / o['alone']:.2f}x |")
    blocks = lior_blocks(scan, args.rounds, ths[-1]) if args.blocks else {}
    if blocks:
        print(f"\n| LIORNet torch network per block, {ths[-1]} threads | ms | share |\n|---|---|---|")
        for k, v in blocks.items():
            print(f"| {k} | {v:.1f} | {v / blocks['whole network']:.0%} |")
    settings = ov_settings(scan, args.rounds, ths[-1]) if args.ov_settings else {}
    if settings:
        _print_ov_settings(settings, ths[-1])
    load_after = _uptime()
    print(f"\n# load after: {load_after}")
    if args.json:
        Path(args.json).write_text(json.dumps({"median_ms": med, "ratios": out_ratios, "oversubscription": over,
                                               "load_before": load_before, "load_after": load_after, "machine": mi, "lior_blocks": blocks,
                                               "ov_settings": settings,
                                               "points": len(scan), "rounds": args.rounds}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
