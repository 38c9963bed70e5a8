"""Acceptance run of LiSnowNet on wads-mini: self-supervised training on 042223-042230,
evaluation on the validation frames 042231-042234 (the shipped weights' epoch and tau were
chosen on them, so they are not test frames).

1. Train with ``snowbench train lisnownet --dataset wads`` on frames 042223-042230 only. The
   training command strips labels from every scan as it is loaded; no label reaches training.
2. Evaluate on frames 042231-042234 (labels read only here): P/R/F1/F3/F5/IoU pooled over all
   points ("micro") and per frame (mean +- std, "macro", as LiSnowNet reports), de-duplicated
   points (WADS default protocol), every point scored (collided points included).
3. Beside it: the shipped default weights (``filters/weights/lisnownet-wads-mini.pt``), the classical filters with their defaults
   on the same frames, and the published LiSnowNet row (P 0.951, R 0.842, seed paper).
   A tau sweep of the wads-trained model is printed as *sensitivity only* (it is computed on
   the validation frames, so it must not be used to pick tau).

Usage::

    nice .venv/bin/python benchmarks/lisnownet_wads.py --epochs 30 --threads 1
    nice .venv/bin/python benchmarks/lisnownet_wads.py --skip-train     # reuse the checkpoint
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
    ap.add_argument("--no-classical", action="store_true")
    ap.add_argument("--classical", nargs="*", default=["dror", "dsor", "lior"])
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


def _validation_labels(root: Path):
    """(validation Scans, LiSnowNet-relabelled labels, relabelled labels with collided points ignored)."""
    import snowbench
    from snowbench.projection import project_scan

    val = snowbench.create_dataset("wads", root=str(root), frames=VAL_FRAMES)
    val_relabel = snowbench.create_dataset("wads", root=str(root), frames=VAL_FRAMES, lisnownet_relabel=True)
    scans = [val.load(i) for i in range(len(val))]
    relabels = [val_relabel.load(i).label for i in range(len(val_relabel))]
    # Approximation of LiSnowNet's evaluation (eval_protocol='pixels_nearest' + relabel-as-ignored): only the points
    # that won their pixel in snowbench's projection are scored. Not the official eval.py (see snowbench.protocols).
    official = []
    for s, rl in zip(scans, relabels, strict=True):
        lab = np.array(rl, copy=True)
        lab[project_scan(s).collided()] = -1
        official.append(lab)
    return scans, relabels, official


def _tau_sensitivity(f, scans) -> dict:
    from snowbench.filters.lisnownet import snow_rule

    from snowbench.metrics import confusion_counts, pooled

    sweep = {}
    score = [f.score_snow(s) for s in scans]
    for tau in (1e-3, 2e-3, 4e-3, 8e-3, 1.6e-2, 3.2e-2):
        cs = [confusion_counts(snow_rule(sc, s.xyz[:, 2], s.intensity_as("unit"), s.range, tau=tau), s.label)
              for sc, s in zip(score, scans, strict=True)]
        sweep[f"{tau:g}"] = pooled(cs, METRICS)
    return sweep


def _score(f, name: str, scans, relabels, official) -> dict:
    """Counts of one prepared filter on the validation scans under the three labelings."""
    from snowbench.metrics import confusion_counts, per_frame, pooled

    counts, counts_rel, counts_off, ms = [], [], [], []
    for s, rl, ol in zip(scans, relabels, official, strict=True):
        t = time.perf_counter()
        m = f.predict_snow(s)
        ms.append((time.perf_counter() - t) * 1e3)
        counts.append(confusion_counts(m, s.label))
        counts_rel.append(confusion_counts(m, rl))
        counts_off.append(confusion_counts(m, ol))
    return {"filter": name, "params": f.get_params(), "pooled": pooled(counts, METRICS),
            "per_frame": per_frame(counts, METRICS),
            "frames": {s.source_id: {k: v for k, v in pooled([c], METRICS).items()} | c.as_dict()
                       for s, c in zip(scans, counts, strict=True)},
            "pooled_lisnownet_relabel": pooled(counts_rel, METRICS),
            "per_frame_lisnownet_relabel": per_frame(counts_rel, METRICS),
            "pooled_lisnownet_official": pooled(counts_off, METRICS),
            "per_frame_lisnownet_official": per_frame(counts_off, METRICS),
            "ms_median": float(np.median(ms))}


def _evaluate(methods, scans, relabels, official) -> dict:
    import snowbench

    results = {}
    for title, name, params in methods:
        try:
            f = snowbench.create_filter(name, **params)
            f.prepare()
        except Exception as exc:  # a missing optional filter must not stop the acceptance run
            print(f"skipping {title}: {exc}", file=sys.stderr)
            continue
        results[title] = _score(f, name, scans, relabels, official)
        if name == "lisnownet" and "weights" in params:
            results[title]["tau_sensitivity_pooled"] = _tau_sensitivity(f, scans)
    return results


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
    ckpt = work / "wads-mini.pt"
    train_cmd = _train_command(args, root, ckpt)
    t0 = time.perf_counter()
    if not args.skip_train and train_main(train_cmd) != 0:
        return 1
    train_s = time.perf_counter() - t0
    _check_checkpoint(ckpt)
    scans, relabels, official = _validation_labels(root)
    methods = [("LiSnowNet (trained on wads-mini 042223-042230, self-supervised)", "lisnownet", {"weights": str(ckpt)}),
               ("LiSnowNet (shipped default weights, lisnownet-wads-mini.pt)", "lisnownet", {})]
    if not args.no_classical:
        methods += [(name.upper() + " (defaults)", name, {}) for name in args.classical]
    results = _evaluate(methods, scans, relabels, official)
    lines = [f"wads-mini sequence 36: train {TRAIN_FRAMES} (labels never read), validation {VAL_FRAMES} "
             f"({len(scans)} frames, {sum(len(s) for s in scans)} de-duplicated points, every point scored)",
             f"training: {args.epochs} epochs, batch {args.batch_size}, {args.crops_per_scan} crops of {args.crop_width} "
             f"columns per scan, seed {args.seed}, "
             f"{args.threads} torch thread(s), {train_s:.0f} s" + (" (skipped, reused checkpoint)" if args.skip_train else ""),
             ""]
    text = "\n".join(lines + _main_table(results) + _protocol_tables(results) + _frame_tables(results))
    print(text)
    (work / "report.md").write_text(text + "\n")
    (work / "report.json").write_text(json.dumps({"train_command": "snowbench train lisnownet " + " ".join(train_cmd),
                                                  "train_seconds": train_s, "cpu_count": os.cpu_count(),
                                                  "results": results}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
