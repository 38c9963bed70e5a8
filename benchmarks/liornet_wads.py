"""LIORNet acceptance on wads-mini: train on frames 042223-042230 (labels never read), evaluate
on the validation frames 042231-042234, report P/R/F1/F3/F5/IoU pooled and per frame beside the paper's numbers, the
pseudo-labels alone, and the classical filters on the same frames; CPU inference ms per scan.

Every accuracy figure is scored by :func:`snowbench.run_benchmark`: one run (``--run-dir``) of
every row's filter on the validation frames, with its manifest (``snowbench show RUN_DIR``); the
pseudo-labels row is the filter ``liornet-pseudolabels``, which this script registers in its own
process. The tables here are computed from the run's per-scan counts with ``snowbench.metrics``;
the timing lines are this script's own measurement, not the run's.

Usage (from the repository root; the data lives in ../shared/data)::

    nice .venv/bin/python benchmarks/liornet_wads.py --epochs 100 --out results/liornet-wads.pt
    nice .venv/bin/python benchmarks/liornet_wads.py --checkpoint results/liornet-wads.pt  # evaluate only
    nice .venv/bin/python benchmarks/liornet_wads.py --checkpoint liornet/weights/liornet-unetpp-synthetic.pt --run-dir DIR

Hyperparameters: pseudo-label constants from physics (liornet/pseudolabels.py), fixed loss
weights, threshold 0.5; two recipe defaults (``collision="second_pass"``,
``second_pass_training=True``) were chosen after earlier runs of this script were scored on the
evaluation frames, so those are validation frames (docs/liornet.md). The post-processing range is
reported for the theoretical 71.235 m (primary), the paper's 20 m, and a label-free estimate
(99th percentile of the range of pseudo-labelled snow on the *training* frames).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import snowbench  # noqa: E402
from snowbench.metrics import per_frame, pooled  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "wads-mini"
TRAIN_FRAMES = "042223-042230"
EVAL_FRAMES = "042231-042234"
METRICS = ("precision", "recall", "f1", "f3", "f5", "iou")
PAPER = {"LIORNet U-Net++ w/ PP (paper, 20 m PP)": dict(precision=0.672, recall=0.920, f1=0.777, f3=0.895, f5=0.913),
         "LIORNet U-Net++ (paper, no PP)": dict(precision=0.473, recall=0.961, f1=0.632, f3=0.875, f5=0.907),
         "LIOR (paper)": dict(precision=0.827, recall=0.908, f1=0.866, f3=0.899, f5=0.905),
         "DROR (paper)": dict(precision=0.764, recall=0.745, f1=0.754, f3=0.747, f5=0.746)}


def fmt(v):
    return "  –  " if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.3f}"


def row(name, counts):
    p = pooled(counts, METRICS)
    f = per_frame(counts, METRICS)
    return name, p, f


def print_table(rows, title):
    print(f"\n### {title}\n")
    print("| method | " + " | ".join(f"{m} pooled" for m in METRICS) + " | P per-frame | R per-frame | F1 per-frame |")
    print("|---|" + "---|" * (len(METRICS) + 3))
    for name, p, f in rows:
        pf = (f"{f['precision']['mean']:.3f} ± {f['precision']['std']:.3f}", f"{f['recall']['mean']:.3f} ± {f['recall']['std']:.3f}",
              f"{f['f1']['mean']:.3f} ± {f['f1']['std']:.3f}") if f else ("–", "–", "–")
        print(f"| {name} | " + " | ".join(fmt(p.get(m)) for m in METRICS) + " | " + " | ".join(pf) + " |")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", help="evaluate this checkpoint instead of training")
    ap.add_argument("--out", default=str(ROOT / "results" / "liornet-wads.pt"))
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--crops-per-scan", type=int, default=4)
    ap.add_argument("--crop-width", type=int, default=128)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-classical", action="store_true")
    ap.add_argument("--timing-repeats", type=int, default=5)
    ap.add_argument("--json", help="write all numbers here")
    ap.add_argument("--run-dir", default=None, metavar="DIR",
                    help="run directory of the evaluation (default runs/liornet-wads-YYYYmmdd-HHMMSS)")
    return ap


def _train(args, argv, train_scans, train_ds, out: dict) -> str:
    """Train (or take ``--checkpoint``); the checkpoint path."""
    from liornet.train import TrainConfig, train, training_provenance

    if args.checkpoint is not None:
        return args.checkpoint
    cfg = TrainConfig(backbone="unetpp", deep_supervision=True, uw="none", epochs=args.epochs,
                      crop_width=args.crop_width, batch_size=args.batch_size, crops_per_scan=args.crops_per_scan, lr=args.lr,
                      seed=args.seed, threads=args.threads)
    res = train(train_scans, cfg, out=args.out, resume=True, quiet=False,
                extra={"command": "benchmarks/liornet_wads.py " + " ".join(argv or sys.argv[1:]),
                       "dataset": {"name": "wads", "frames": TRAIN_FRAMES}},
                provenance=training_provenance(train_ds))
    out["train_seconds"] = res.seconds
    out["train_history_last"] = res.history[-1]
    return args.out


def _variants(pp_auto: float) -> dict:
    return {
        "LIORNet U-Net++ DS, PP 71.235 m (primary)": dict(postprocess=True, pp_range_m=71.235),
        "LIORNet U-Net++ DS, PP 20 m (paper's table)": dict(postprocess=True, pp_range_m=20.0),
        f"LIORNet U-Net++ DS, PP {pp_auto:.1f} m (label-free p99)": dict(postprocess=True, pp_range_m=pp_auto),
        "LIORNet U-Net++ DS, no PP": dict(postprocess=False),
        "LIORNet U-Net++ DS, PP 71.235 m, collided points take the pixel's decision": dict(
            postprocess=True, pp_range_m=71.235, collision="pixel"),
        "LIORNet U-Net++ DS, no PP, collided points take the pixel's decision": dict(postprocess=False, collision="pixel"),
    }


def _pseudo_label_filter():
    """Register ``liornet-pseudolabels`` (LIORNet's pseudo-labels, Algorithm 1 Cond1-4, as a filter) in this process."""
    from liornet.pseudolabels import cascade
    from snowbench.base import FilterCard, SnowFilter
    from snowbench.registry import filters

    class PseudoLabels(SnowFilter):
        """LIORNet's pseudo-labels alone (Algorithm 1, Conditions 1-4; liornet/pseudolabels.py), no network."""

        card = FilterCard(name="liornet-pseudolabels", title="LIORNet pseudo-labels (Algorithm 1)", family="classical",
                          citation="seed paper (LIORNet), Algorithm 1", notes="the training targets of LIORNet, scored alone")

        def __init__(self) -> None:
            pass

        def _predict(self, scan):
            return cascade(scan).final

    if "liornet-pseudolabels" not in filters:
        filters.register("liornet-pseudolabels", PseudoLabels)


def _row_specs(args, ckpt, variants: dict) -> list:
    """(row title, filter spec) of every LIORNet variant, the pseudo-labels and the classical filters."""
    from snowbench.runner import FilterSpec

    _pseudo_label_filter()
    rows = [(name, FilterSpec.of("liornet", weights=str(ckpt), threads=args.threads, **kw)) for name, kw in variants.items()]
    rows.append(("pseudo-labels alone (Algorithm 1, Cond1-4)", FilterSpec.of("liornet-pseudolabels")))
    if not args.no_classical:
        rows += [(f"{fname} (defaults)", FilterSpec.of(fname)) for fname in ("dror", "dsor", "lior", "dlior", "ddior", "lisnownet")]
    out = []
    for title, spec in rows:
        try:
            spec.build().prepare()
        except Exception as exc:  # a filter still being written must not stop the report
            print(f"note: {spec.name} unavailable: {type(exc).__name__}: {exc}")
            continue
        out.append((title, spec))
    return out


def _accuracy_rows(args, ckpt, eval_spec, variants: dict, run_dir: Path) -> tuple[list, dict]:
    """Table rows of every LIORNet variant, the pseudo-labels and the classical filters, scored by one
    :func:`snowbench.run_benchmark` run into ``run_dir``; per-frame rows of each variant."""
    from snowbench.nn.study import frame_counts
    from snowbench.runner import run_benchmark

    specs = _row_specs(args, ckpt, variants)
    run_benchmark(list(dict.fromkeys(s for _, s in specs)), [eval_spec], run_dir=run_dir, keep_arrays=0, warmup=0,
                  scores=False, command="benchmarks/liornet_wads.py " + " ".join(sys.argv[1:]))
    rows, per_frame_rows = [], {}
    for (name, _), counts in zip(specs, frame_counts(run_dir, [s for _, s in specs]), strict=True):
        rows.append(row(name, counts))
        if name in variants:
            per_frame_rows[name] = [{m: round(float(pooled([c], [m])[m]), 4) for m in METRICS} for c in counts]
    return rows, per_frame_rows


def _median_ms(call, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append((time.perf_counter() - t0) * 1000)
    return float(np.median(times))


def _timing(args, ckpt, s) -> dict:
    """CPU inference timing: one 64x2048 scan at a time, after warm-up; whole predict_snow call,
    the network forward alone, and LIOR / D-LIOR in the same run."""
    import torch as _t

    from liornet.data import prepare_sample
    from liornet.filter import LIORNetFilter
    from snowbench.projection import project_scan

    f = LIORNetFilter(weights=ckpt, threads=args.threads)
    f.prepare()
    f.predict_snow(s)
    predict = _median_ms(lambda: f.predict_snow(s), args.timing_repeats)
    proj = project_scan(s)
    x = _t.from_numpy(prepare_sample(s, with_labels=False, projection=proj)["x"])[None]
    with _t.inference_mode():
        net = _median_ms(lambda: f.net_(x), args.timing_repeats)
    classical_t = {}
    for fname in ("lior", "dlior"):
        try:
            flt = snowbench.create_filter(fname)
            flt.predict_snow(s)
            classical_t[fname] = _median_ms(lambda flt=flt: flt.predict_snow(s), args.timing_repeats)
        except Exception as exc:  # noqa: BLE001
            print(f"note: {fname} timing unavailable: {exc}")
    print(f"\nCPU inference per {x.shape[2]}x{x.shape[3]} scan ({args.threads} threads, median of {args.timing_repeats}): "
          f"predict_snow {predict:.0f} ms, network forward {net:.0f} ms; same run: "
          + ", ".join(f"{k} {v:.0f} ms (LIORNet/{k} = {predict / v:.1f}x)" for k, v in classical_t.items()))
    return {"predict_snow_median": predict, "network_only_median": net, "classical_same_run": classical_t,
            "image": list(x.shape), "threads": args.threads, "repeats": args.timing_repeats}


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if not DATA.is_dir():
        print(f"skip: {DATA} not found (the wads-mini sample scans)")
        return 0
    import torch

    torch.set_num_threads(args.threads)
    from liornet.pseudolabels import cascade
    from snowbench.nn.training import strip_labels

    train_ds = snowbench.create_dataset("wads", root=str(DATA), frames=TRAIN_FRAMES)
    eval_ds = snowbench.create_dataset("wads", root=str(DATA), frames=EVAL_FRAMES)
    out = {"machine": {"cpu": platform.processor() or platform.machine(), "threads": args.threads,
                       "torch": torch.__version__, "nproc": os.cpu_count()}}

    # Label-free PP range estimate from the training frames' pseudo-labels.
    train_scans = [strip_labels(train_ds.load(i)) for i in range(len(train_ds))]
    pl_ranges = np.concatenate([s.range[cascade(s).final] for s in train_scans])
    pp_auto = float(np.percentile(pl_ranges, 99))
    out["pp_auto_m"] = pp_auto
    ckpt = _train(args, argv, train_scans, train_ds, out)
    out["checkpoint"] = str(ckpt)

    from snowbench.runner import DatasetSpec

    variants = _variants(pp_auto)
    run_dir = Path(args.run_dir or f"runs/liornet-wads-{time.strftime('%Y%m%d-%H%M%S')}")
    eval_spec = DatasetSpec.of("wads", root=str(DATA), frames=EVAL_FRAMES)
    rows, per_frame_rows = _accuracy_rows(args, ckpt, eval_spec, variants, run_dir)
    out["run_dir"] = str(run_dir)
    print_table(rows, f"wads-mini seq 36, validation frames {EVAL_FRAMES} (de-duplicated, 110 = snow), trained on {TRAIN_FRAMES}")
    print("\nPaper (WADS, per-frame mean):")
    for k, v in PAPER.items():
        print(f"  {k}: " + ", ".join(f"{m} {x:.3f}" for m, x in v.items()))
    print("\nPer-frame, primary variant:")
    for sid, r in zip(eval_ds.scan_ids(), per_frame_rows[list(variants)[0]], strict=True):
        print(f"  {sid}: " + ", ".join(f"{m} {v:.3f}" for m, v in r.items()))
    print(f"\nrun: {run_dir} (snowbench show {run_dir})")
    out["timing_ms"] = _timing(args, ckpt, eval_ds.load(0))
    out["rows"] = [{"method": n, "pooled": p, "per_frame": fr} for n, p, fr in rows]
    out["per_frame_primary"] = per_frame_rows[list(variants)[0]]
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
