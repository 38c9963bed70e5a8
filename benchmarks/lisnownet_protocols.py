"""The same predictions scored under the three evaluation protocols (snowbench.protocols).

Runs DROR, DSOR and LiSnowNet (defaults; LiSnowNet with 1 torch thread) on wads-mini frames
through ``snowbench.run_benchmark`` once per protocol and prints, per filter, pooled P/R/IoU
and the official per-frame figures (mean ± np.std with ddof = 0, as eval.py prints them):

    nice .venv/bin/python benchmarks/lisnownet_protocols.py --frames 042231-042234

``--weights`` passes a LiSnowNet checkpoint (default: the shipped weights).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import pandas as pd

from snowbench import metrics as M
from snowbench.protocols import official_per_frame
from snowbench.runner import DatasetSpec, FilterSpec, run_benchmark

ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "wads-mini"
PROTOCOLS = {
    "points": {},
    "pixels_nearest + relabel-as-ignored (old 'own protocol')": {"eval_protocol": "pixels_nearest", "lisnownet_relabel": True},
    "lisnownet_official": {"eval_protocol": "lisnownet_official"},
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", default=str(ROOT))
    p.add_argument("--frames", default="042231-042234")
    p.add_argument("--weights", default=None)
    p.add_argument("--json", default=None, help="also write the table as JSON here")
    args = p.parse_args(argv)
    lis = {"threads": 1} | ({"weights": args.weights} if args.weights else {})
    filters = [FilterSpec.of("dror"), FilterSpec.of("dsor"), FilterSpec.of("lisnownet", **lis)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, extra) in enumerate(PROTOCOLS.items()):
            ds = DatasetSpec.of("wads", root=args.root, frames=args.frames, **extra)
            run = run_benchmark(filters, [ds], run_dir=Path(tmp) / f"run{k}", keep_arrays=0, scores=False)
            rec = pd.read_csv(run / "records.csv")
            for f, g in rec.groupby("filter", sort=False):
                counts = [M.Counts(int(r.tp), int(r.fp), int(r.fn), int(r.tn), int(r.ignored)) for r in g.itertuples()]
                pool = M.pooled(counts, ("precision", "recall", "iou"))
                off = official_per_frame(counts)
                rows.append({"protocol": name, "filter": f, "scored": int(sum(c.n_scored for c in counts)),
                             **{f"pooled_{m}": v for m, v in pool.items()},
                             **{f"frame_{m}_mean": off[m]["mean"] for m in ("precision", "recall", "iou")},
                             **{f"frame_{m}_std0": off[m]["std"] for m in ("precision", "recall", "iou")}})
    print("| protocol | filter | elements scored | pooled P | pooled R | pooled IoU | per-frame P (mean ± std, ddof 0) | per-frame R |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['protocol']} | {r['filter']} | {r['scored']:,} | {r['pooled_precision']:.3f} | {r['pooled_recall']:.3f} | "
              f"{r['pooled_iou']:.3f} | {r['frame_precision_mean']:.3f} ± {r['frame_precision_std0']:.3f} | "
              f"{r['frame_recall_mean']:.3f} ± {r['frame_recall_std0']:.3f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
