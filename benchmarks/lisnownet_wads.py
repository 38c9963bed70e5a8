"""Acceptance run of LiSnowNet on wads-mini: self-supervised training on 042223-042230,
evaluation on the validation frames 042231-042234 (the shipped weights' epoch and tau were
chosen on them, so they are not test frames).

1. Train with ``snowbench train lisnownet --dataset wads`` on frames 042223-042230 only. The
   training command strips labels from every scan as it is loaded; no label reaches training.
2. Evaluate on frames 042231-042234 (labels read only here): P/R/F1/F3/F5/IoU pooled over all
   points ("micro") and per frame (mean +- std, "macro", as LiSnowNet reports), de-duplicated
   points (WADS default protocol), every point scored (collided points included). Every figure
   is scored by :func:`snowbench.run_benchmark`: the run ``OUT/validation`` holds every method
   on the validation frames under three dataset specs (plain labels; ``lisnownet_relabel``;
   ``lisnownet_relabel`` with ``eval_protocol="pixels_nearest"``) and ``OUT/tau-sensitivity``
   the tau sweep, each with its manifest (``snowbench show OUT/validation``); the tables here
   are computed from their per-scan counts with ``snowbench.metrics``; ms/scan is the median of
   the run's recorded latencies on the plain-label frames (no warm-up call).
3. Beside it: the shipped default weights (``filters/weights/lisnownet-wads-mini.pt``), the classical filters with their defaults
   on the same frames, and the published LiSnowNet row (P 0.951, R 0.842, seed paper).
   A tau sweep of the wads-trained model is printed as *sensitivity only* (it is computed on
   the validation frames, so it must not be used to pick tau).

Usage::

    nice .venv/bin/python benchmarks/lisnownet_wads.py --epochs 30 --threads 1
    nice .venv/bin/python benchmarks/lisnownet_wads.py --skip-train     # reuse the checkpoint
    nice .venv/bin/python benchmarks/lisnownet_wads.py --checkpoint filters/weights/lisnownet-wads-mini.pt --out DIR
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ROOT = REPO.parent / "shared" / "data" / "wads-mini"
TRAIN_FRAMES = "042223-042230"
VAL_FRAMES = "042231-042234"
PUBLISHED = {"precision": 0.951, "recall": 0.842}
METRICS = ("precision", "recall", "f1", "f3", "f5", "iou")
SHIPPED = REPO / "filters" / "weights" / "lisnownet-wads-mini.pt"
TAUS = (1e-3, 2e-3, 4e-3, 8e-3, 1.6e-2, 3.2e-2)


def _fmt(v) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.3f}"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(DEFAULT_ROOT))
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--crop-width", type=int, default=256)
    ap.add_argument("--crops-per-scan", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workdir", default=str(REPO / ".cache" / "lisnownet-wads"))
    ap.add_argument("--skip-train", action="store_true", help="reuse WORKDIR/wads-mini.pt")
    ap.add_argument("--checkpoint", default=None, metavar="PT",
                    help="evaluate this checkpoint instead of training (e.g. filters/weights/lisnownet-wads-mini.pt)")
    ap.add_argument("--no-classical", action="store_true")
    ap.add_argument("--classical", nargs="*", default=["dror", "dsor", "lior"])
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="where the runs go: DIR/validation and DIR/tau-sensitivity (default runs/lisnownet-wads-YYYYmmdd-HHMMSS)")
    return ap


def _train_command(args, root: Path, ckpt: Path) -> list[str]:
    return ["--dataset", "wads", "--dataset-param", f"root={root}", "--dataset-param", f"frames={TRAIN_FRAMES}",
            "--epochs", str(args.epochs), "--batch-size", str(args.batch_size), "--crop-width", str(args.crop_width),
            "--crops-per-scan", str(args.crops_per_scan), "--seed", str(args.seed), "--threads", str(args.threads),
            "--quiet", "--out", str(ckpt)]


def _check_checkpoint(ckpt: Path) -> None:
    """The checkpoint read no labels and trained on none of the validation frames."""
    from snowbench.nn.checkpoint import load_checkpoint

    info = load_checkpoint(ckpt)
    assert info.extra.get("labels_read") is False
    train_ids = info.extra.get("scan_ids", [])
    assert not any(any(f in sid for f in ("042231", "042232", "042233", "042234")) for sid in train_ids), train_ids


def _datasets(root: Path) -> dict:
    """The validation frames under the three labelings, one dataset spec each (labels read only here).

    ``points``: every de-duplicated point with its own label; ``relabel``: LiSnowNet's opt-in
    relabel (110 with raw intensity > 1 ignored); ``official``: the relabel plus
    ``eval_protocol="pixels_nearest"`` (only the points that won their pixel in snowbench's
    projection are scored), an approximation of LiSnowNet's evaluation, not the official
    ``eval.py`` (see snowbench.protocols).
    """
    from snowbench.runner import DatasetSpec

    base = {"root": str(root), "frames": VAL_FRAMES}
    return {"points": DatasetSpec.of("wads", **base),
            "relabel": DatasetSpec.of("wads", **base, lisnownet_relabel=True),
            "official": DatasetSpec.of("wads", **base, lisnownet_relabel=True, eval_protocol="pixels_nearest")}


def _available(methods: list) -> list:
    """(title, filter spec) of the methods that can be built and prepared here (others are named and skipped)."""
    from snowbench.runner import FilterSpec

    out = []
    for title, name, params in methods:
        spec = FilterSpec.of(name, **params)
        try:
            spec.build().prepare()
        except Exception as exc:  # a missing optional filter must not stop the acceptance run
            print(f"skipping {title}: {exc}", file=sys.stderr)
            continue
        out.append((title, spec))
    return out


def _run(specs: list, datasets: list, run_dir: Path) -> Path:
    """Score ``specs`` on ``datasets`` with :func:`snowbench.run_benchmark` into ``run_dir`` (in this process)."""
    from snowbench.runner import run_benchmark

    return run_benchmark(list(dict.fromkeys(specs)), datasets, run_dir=run_dir, keep_arrays=0, warmup=0, scores=False,
                         command="benchmarks/lisnownet_wads.py " + " ".join(sys.argv[1:]))


def _tau_sensitivity(spec, dataset, run_dir: Path) -> dict:
    """Pooled figures of ``spec`` with each tau of the sweep, from a run of its own (``run_dir``)."""
    from snowbench.metrics import pooled
    from snowbench.nn.study import frame_counts
    from snowbench.runner import FilterSpec

    specs = [FilterSpec.of(spec.name, **dict(spec.params), tau=tau) for tau in TAUS]
    _run(specs, [dataset], run_dir)
    return {f"{tau:g}": pooled(c, METRICS) for tau, c in zip(TAUS, frame_counts(run_dir, specs, dataset), strict=True)}


def _result(spec, run_dir: Path, datasets: dict) -> dict:
    """One method's figures under the three labelings, read back from the stored run."""
    from snowbench.metrics import per_frame, pooled
    from snowbench.nn.study import filter_key, frame_counts
    from snowbench.results import load_run

    counts = {k: frame_counts(run_dir, [spec], d)[0] for k, d in datasets.items()}
    rec = load_run(run_dir).records
    rec = rec[(rec["filter_key"] == filter_key(spec)) & (rec["dataset_key"] == datasets["points"].key)]
    rec = rec.sort_values("scan_index", kind="stable")
    return {"filter": spec.name, "params": spec.build().get_params(), "pooled": pooled(counts["points"], METRICS),
            "per_frame": per_frame(counts["points"], METRICS),
            "frames": {sid: {k: v for k, v in pooled([c], METRICS).items()} | c.as_dict()
                       for sid, c in zip(rec["scan_id"], counts["points"], strict=True)},
            "pooled_lisnownet_relabel": pooled(counts["relabel"], METRICS),
            "per_frame_lisnownet_relabel": per_frame(counts["relabel"], METRICS),
            "pooled_lisnownet_official": pooled(counts["official"], METRICS),
            "per_frame_lisnownet_official": per_frame(counts["official"], METRICS),
            "ms_median": float(np.median(rec["latency_ms"]))}


def _evaluate(methods, root: Path, out: Path) -> tuple[dict, dict]:
    """Score every method through the harness: ``out/validation`` (every method, three labelings) and
    ``out/tau-sensitivity`` (the tau sweep of the wads-trained model); the results and the point totals."""
    from snowbench.results import load_run

    datasets = _datasets(root)
    runs = _available(methods)
    run_dir = _run([spec for _, spec in runs], list(datasets.values()), out / "validation")
    results = {title: _result(spec, run_dir, datasets) for title, spec in runs}
    for title, spec in runs:
        if spec.name == "lisnownet" and "weights" in dict(spec.params):
            results[title]["tau_sensitivity_pooled"] = _tau_sensitivity(spec, datasets["points"], out / "tau-sensitivity")
    rec = load_run(run_dir).records
    first = rec[(rec["filter_key"] == rec["filter_key"].iloc[0]) & (rec["dataset_key"] == datasets["points"].key)]
    return results, {"frames": len(first), "points": int(first["n_points"].sum())}


def _main_table(results: dict) -> list[str]:
    lines = ["| method | P | R | F1 | F3 | F5 | IoU | macro P | macro R | macro IoU | ms/scan |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for title, r in results.items():
        p, q = r["pooled"], r["per_frame"]
        lines.append(f"| {title} | " + " | ".join(_fmt(p[m]) for m in METRICS) + " | "
                     + " | ".join(f"{q[m]['mean']:.3f} ± {q[m]['std']:.3f}" for m in ("precision", "recall", "iou"))
                     + f" | {r['ms_median']:.0f} |")
    lines.append(f"| LiSnowNet, published (seed paper; WADS test sequences, LiSnowNet protocol) | {PUBLISHED['precision']} | "
                 f"{PUBLISHED['recall']} | 0.893 | – | – | – | – | – | – | 4.98 (GPU, batch-divided) |")
    return lines


def _protocol_tables(results: dict) -> list[str]:
    lines = ["", "Same predictions scored with LiSnowNet's opt-in relabel protocol (110 with raw intensity > 1 ignored):", "",
             "| method | P | R | F1 | IoU | macro P | macro R |", "|---|---|---|---|---|---|---|"]
    for title, r in results.items():
        p, q = r["pooled_lisnownet_relabel"], r["per_frame_lisnownet_relabel"]
        lines.append(f"| {title} | {_fmt(p['precision'])} | {_fmt(p['recall'])} | {_fmt(p['f1'])} | {_fmt(p['iou'])} | "
                     f"{q['precision']['mean']:.3f} | {q['recall']['mean']:.3f} |")
    lines += ["", "pixels_nearest + relabel-as-ignored (an approximation of LiSnowNet's evaluation, not the official "
              "eval.py; only points that won their pixel in snowbench's projection scored):", "",
              "| method | P | R | F1 | IoU | macro P | macro R | macro IoU |", "|---|---|---|---|---|---|---|---|"]
    for title, r in results.items():
        p, q = r["pooled_lisnownet_official"], r["per_frame_lisnownet_official"]
        lines.append(f"| {title} | {_fmt(p['precision'])} | {_fmt(p['recall'])} | {_fmt(p['f1'])} | {_fmt(p['iou'])} | "
                     f"{q['precision']['mean']:.3f} | {q['recall']['mean']:.3f} | {q['iou']['mean']:.3f} |")
    return lines


def _frame_tables(results: dict) -> list[str]:
    lines = []
    for title, r in results.items():
        if r["filter"] != "lisnownet":
            continue
        lines += ["", f"Per frame, {title}:", "", "| frame | P | R | F1 | F3 | F5 | IoU | TP | FP | FN |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for sid, v in r["frames"].items():
            lines.append(f"| {sid} | " + " | ".join(_fmt(v[m]) for m in METRICS) + f" | {v['tp']} | {v['fp']} | {v['fn']} |")
        if "tau_sensitivity_pooled" in r:
            lines += ["", "tau sensitivity (pooled, on the validation frames 042231-042234: for insight only, not for choosing tau):", "",
                      "| tau | P | R | F1 | IoU |", "|---|---|---|---|---|"]
            for tau, v in r["tau_sensitivity_pooled"].items():
                lines.append(f"| {tau} | {_fmt(v['precision'])} | {_fmt(v['recall'])} | {_fmt(v['f1'])} | {_fmt(v['iou'])} |")
    return lines


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    root = Path(args.root)
    if not root.is_dir():
        print(f"lisnownet_wads: wads-mini not found at {root}", file=sys.stderr)
        return 2
    import torch
    from snowbench.filters.lisnownet.train import train_main

    torch.set_num_threads(args.threads)
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    ckpt = Path(args.checkpoint) if args.checkpoint else work / "wads-mini.pt"
    args.skip_train = args.skip_train or args.checkpoint is not None
    train_cmd = _train_command(args, root, ckpt)
    t0 = time.perf_counter()
    if not args.skip_train and train_main(train_cmd) != 0:
        return 1
    train_s = time.perf_counter() - t0
    _check_checkpoint(ckpt)
    title = f"LiSnowNet (checkpoint {ckpt})" if args.checkpoint else "LiSnowNet (trained on wads-mini 042223-042230, self-supervised)"
    methods = [(title, "lisnownet", {"weights": str(ckpt)})]
    if ckpt.resolve() != SHIPPED.resolve():  # the shipped weights are the filter's default: score them once
        methods.append(("LiSnowNet (shipped default weights, lisnownet-wads-mini.pt)", "lisnownet", {}))
    if not args.no_classical:
        methods += [(name.upper() + " (defaults)", name, {}) for name in args.classical]
    out = Path(args.out or f"runs/lisnownet-wads-{time.strftime('%Y%m%d-%H%M%S')}")
    results, totals = _evaluate(methods, root, out)
    lines = [f"wads-mini sequence 36: train {TRAIN_FRAMES} (labels never read), validation {VAL_FRAMES} "
             f"({totals['frames']} frames, {totals['points']} de-duplicated points, every point scored)",
             f"training: none, checkpoint {ckpt} evaluated" if args.checkpoint else
             f"training: {args.epochs} epochs, batch {args.batch_size}, {args.crops_per_scan} crops of {args.crop_width} "
             f"columns per scan, seed {args.seed}, "
             f"{args.threads} torch thread(s), {train_s:.0f} s" + (" (skipped, reused checkpoint)" if args.skip_train else ""),
             f"runs: {out / 'validation'}" + (f", {out / 'tau-sensitivity'}" if (out / "tau-sensitivity").is_dir() else "")
             + " (snowbench show DIR)", ""]
    text = "\n".join(lines + _main_table(results) + _protocol_tables(results) + _frame_tables(results))
    print(text)
    (work / "report.md").write_text(text + "\n")
    (work / "report.json").write_text(json.dumps({"train_command": "snowbench train lisnownet " + " ".join(train_cmd),
                                                  "train_seconds": train_s, "cpu_count": os.cpu_count(), "runs": str(out),
                                                  "results": results}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
