"""LiSnowNet inference speed: one 64 x 2048 scan at a time (no division by batch size).

The published 4.98 ms (seed paper) / LiSnowNet ``eval.py`` runtime divides a batch's time by
the batch size and stops the clock without ``torch.cuda.synchronize()``. Here every timing is
one scan, batch 1, with a CUDA sync before the clock stops (inside ``residual_image``).

Timed stages, side by side in one run:

- ``network``: forward pass of one (1, 2, 64, 2048) image (pre-fill included);
- ``filter``: ``LiSnowNet.predict_snow`` end to end (projection, network, back-projection and
  the snow rule for every point).

Usage::

    .venv/bin/python benchmarks/bench_lisnownet.py                  # CPU, torch threads 1 and 2
    .venv/bin/python benchmarks/bench_lisnownet.py --device cuda    # GPU (sync before each stop)
    .venv/bin/python benchmarks/bench_lisnownet.py --threads 1 --repeats 20 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
WADS_FRAME = REPO.parent / "shared" / "data" / "wads-mini" / "sequences" / "36" / "velodyne" / "042231.bin"


def _scan():
    """A real de-duplicated WADS frame when ../shared/data is present, else a toy scan."""
    from snowbench.scan import Scan
    from snowbench.sensors import WADS64

    if WADS_FRAME.is_file():
        pts = np.unique(np.fromfile(WADS_FRAME, dtype=np.float32).reshape(-1, 4), axis=0)  # (N, 4) float32
        scan = Scan(xyz=pts[:, :3], intensity=pts[:, 3], profile=WADS64, source_id=f"wads/36/{WADS_FRAME.stem}")
        return scan, "wads-mini 042231 (de-duplicated)"
    from snowbench.datasets.toy import make_toy_scan

    return make_toy_scan(seed=0, n_surface=100_000, n_snow=5_000), "toy scan (wads-mini absent)"


def _time(fn, repeats: int, warmup: int) -> tuple[list[float], list[float]]:
    """Wall-clock and process-CPU milliseconds per call (CPU time is robust to a shared machine's load)."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return wall, cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, nargs="*", default=None, help="torch thread counts to try (CPU; default 1 and all cores)")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--weights", default=None, help="checkpoint (default: the shipped one)")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)

    import torch
    from snowbench.filters.lisnownet import FEATURE_CHANNELS, LiSnowNet
    from snowbench.filters.lisnownet.model import residual_image

    from snowbench.nn.rangeimage import scan_to_range_image

    scan, what = _scan()
    f = LiSnowNet(weights=args.weights, device=args.device)
    f.prepare()  # weights loaded before any clock starts
    img, _ = scan_to_range_image(scan, FEATURE_CHANNELS)  # (2, 64, 2048) float32
    dev = f._torch_device()
    threads = args.threads or ([1, os.cpu_count() or 1] if dev == "cpu" else [torch.get_num_threads()])
    rows = []
    for t in dict.fromkeys(threads):
        torch.set_num_threads(t)
        net, net_cpu = _time(lambda: residual_image(f.model_, img, dev), args.repeats, args.warmup)
        full, full_cpu = _time(lambda: f.predict_snow(scan), args.repeats, args.warmup)
        rows.append({"device": dev, "torch_threads": torch.get_num_threads(), "points": len(scan),
                     "image": f"{img.shape[1]}x{img.shape[2]}",
                     "network_ms_median": statistics.median(net), "network_ms_min": min(net),
                     "filter_ms_median": statistics.median(full), "filter_ms_min": min(full),
                     "network_cpu_ms_median": statistics.median(net_cpu), "filter_cpu_ms_median": statistics.median(full_cpu),
                     "filter_over_network": statistics.median(full) / statistics.median(net)})
    gpu = torch.cuda.get_device_name(0) if dev.startswith("cuda") else None
    meta = {"scan": what, "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "gpu": gpu, "torch": torch.__version__, "repeats": args.repeats, "batch": 1,
            "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])])}
    print(f"# LiSnowNet inference, one scan at a time: {what}, {len(scan)} points; device {gpu or dev}; "
          f"load average {meta['load_avg_1min']:.2f}")
    print("| device | torch threads | network ms (median / min) | filter end-to-end ms (median / min) | "
          "network / filter process-CPU ms (median) | filter / network |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {gpu or r['device']} | {r['torch_threads']} | {r['network_ms_median']:.1f} / {r['network_ms_min']:.1f} | "
              f"{r['filter_ms_median']:.1f} / {r['filter_ms_min']:.1f} | "
              f"{r['network_cpu_ms_median']:.0f} / {r['filter_cpu_ms_median']:.0f} | {r['filter_over_network']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
