"""Runner overhead per scan (issue 24), before and after the run-path split, side by side in one
process (interleaved rounds; ratios, since the machine's load hits both alike).

    nice .venv/bin/python benchmarks/bench_evaluate.py [--rounds 5] [--out-dir results/runs]

- counts: the scan's confusion counts and its five range-bin rows, as the runner computed them
  before (``confusion_counts`` on the view, then a boolean selection and ``confusion_counts``
  per bin) and now (one ``np.bincount`` per scan, :func:`snowbench.evaluate.binned_counts`), on
  every wads-mini frame with a fixed pseudo-random mask; both are checked equal;
- storage: one unit's part files (a packed mask, a scene of xyz + range + label, a 20,000-point
  score sample, the part record) written with an fsync per file (before) and without (now,
  :meth:`snowbench.store.RunStore.write_part`), in a temporary folder under ``--out-dir``
  (the filesystem runs are written to).
"""

from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
WADS = REPO.parent / "shared" / "data" / "wads-mini"


def counts_before(view):
    from snowbench.metrics import confusion_counts
    from snowbench.results import RANGE_BINS

    rec = confusion_counts(view.pred, view.label).as_dict()
    rec["n_label_snow"] = int(np.count_nonzero(view.label == 1))
    rows = []
    for lo, hi, name in RANGE_BINS:
        sel = (view.range_m >= lo) & (view.range_m < hi)
        row = {"bin": name, "n_points": int(sel.sum()), "n_pred_snow": int(view.pred[sel].sum())}
        row.update(confusion_counts(view.pred[sel], view.label[sel]).as_dict())
        rows.append(row)
    return rec, rows


def counts_after(view):
    from snowbench.evaluate import binned_counts, range_bin_rows

    bc = binned_counts(view.pred, view.label, view.range_m)
    rec = bc.counts(slice(None))
    rec["n_label_snow"] = int(bc.table[:, 0, :].sum())
    return rec, range_bin_rows(bc)


def write_unit(folder: Path, scan, mask, durable: bool) -> None:
    from snowbench.results import atomic_save_npz, write_json

    g = np.random.default_rng(0)
    n = min(len(scan), 20000)
    atomic_save_npz(folder / "arrays" / "f" / "0.npz", durable=durable, mask_packed=np.packbits(mask), n=np.int64(len(mask)))
    atomic_save_npz(folder / "arrays" / "0.npz", durable=durable, xyz=np.asarray(scan.xyz), range=scan.range,
                    label=np.asarray(scan.label))
    atomic_save_npz(folder / "parts" / "scores" / "u.npz", durable=durable, score=g.random(n, dtype=np.float32),
                    label=np.asarray(scan.label)[:n], scan_index=np.zeros(n, np.int32), weight=np.ones(n, np.float32))
    write_json(folder / "parts" / "u.json", {"unit_id": "u", "records": [{"n": int(len(scan))}] * 12}, durable=durable)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out-dir", default="results/runs")
    args = ap.parse_args()
    if not WADS.is_dir():
        print(f"needs the wads-mini frames at {WADS}")
        return 1
    from snowbench.registry import datasets

    ds = datasets.create("wads", root=str(WADS))
    g = np.random.default_rng(1)
    views = []
    for i in range(len(ds)):
        scan = ds.load(i)
        mask = g.random(len(scan)) < 0.1
        views.append((scan, mask, ds.scored_view(scan, mask, None)))
    for _, _, v in views:
        assert counts_before(v) == counts_after(v), "the two count paths differ"
    Path(args.out_dir).mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench-evaluate-", dir=args.out_dir))
    ms = {"counts before": [], "counts after": [], "storage fsync per file": [], "storage no fsync": []}
    try:
        for _ in range(args.rounds):
            for name, fn in (("counts before", counts_before), ("counts after", counts_after)):
                t = time.perf_counter()
                for _, _, v in views:
                    fn(v)
                ms[name].append((time.perf_counter() - t) * 1e3 / len(views))
            for name, durable in (("storage fsync per file", True), ("storage no fsync", False)):
                t = time.perf_counter()
                for k, (scan, mask, _) in enumerate(views):
                    write_unit(tmp / f"{name[:9]}{k}", scan, mask, durable)
                ms[name].append((time.perf_counter() - t) * 1e3 / len(views))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    from snowbench.provenance import machine_info

    m = machine_info()
    print(f"{m['cpu_model'] or platform.machine()} ({m['isa']}, {m['cpu_count']} cores); "
          f"{len(views)} wads-mini frames, {args.rounds} interleaved rounds; median ms per scan (per unit for storage)")
    for name, v in ms.items():
        print(f"  {name:24s} {np.median(v):8.2f} ms")
    print(f"  counts after / before     {np.median(ms['counts after']) / np.median(ms['counts before']):.2f}x")
    print(f"  storage no fsync / fsync  {np.median(ms['storage no fsync']) / np.median(ms['storage fsync per file']):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
