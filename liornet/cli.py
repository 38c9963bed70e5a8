"""LIORNet command-line tools: ``snowbench pseudolabels SCAN`` and ``snowbench study liornet``.

``pseudolabels`` runs Algorithm 1 on one scan, prints the count of every stage (and, where
ground truth exists, each stage's precision and recall against label 110) and saves a figure of
the sequential refinement (bird's-eye views, candidates in red), like the paper's Fig. "pseudo".

``study liornet config`` trains and evaluates the configuration study of Table model_compare
(IDs 1-12: UW none / last 20 % / 100 % x PP x DS; U-Net++; PP at 71.235 m as the table's
caption says) and ``study liornet ablation`` the cumulative ablation of Table ablation (Cond1,
+Cond2, +Cond3, +Cond4, +Cond5 = full, then the full model without post-processing), based on
ID 4 (no UW, PP, DS). Both are sized by ``--scans``, ``--eval-scans``, ``--epochs`` and crop
options so that a small version runs on a CPU in minutes; tables are printed in the paper's
format (per-frame mean +- std, the paper's aggregation) plus pooled F1. Training never reads
labels; evaluation does.

Ablation decision: "Cond k" means the pseudo-labels use Conditions 1..min(k, 4) *and* the loss
uses terms 1..k (lambda_i = 1 for i <= k, else 0); Cond5 is the threshold penalty, which has
no pseudo-label stage.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from snowbench.errors import ConfigError

__all__ = ["pseudolabels_main", "study_main", "load_scan_arg", "CONFIG_STUDY", "ABLATION_STUDY"]

# Table model_compare: (ID, UW, PP, DS)
CONFIG_STUDY = [(i + 1, uw, pp, ds) for i, (uw, pp, ds) in enumerate(
    [(uw, pp, ds) for uw in ("none", "last20", "all") for (pp, ds) in ((False, False), (True, False), (False, True), (True, True))])]
UW_LABEL = {"none": "X", "last20": "20%", "all": "100%"}
# Table ablation: (label, pseudo-label stages, lambdas, PP)
ABLATION_STUDY = [
    ("Cond1 (intensity)", 1, (1, 0, 0, 0, 0), True),
    ("+ Cond2 (reflectivity)", 2, (1, 1, 0, 0, 0), True),
    ("+ Cond3 (edge)", 3, (1, 1, 1, 0, 0), True),
    ("+ Cond4 (sparsity)", 4, (1, 1, 1, 1, 0), True),
    ("+ Cond5 (penalty) = full", 4, (1, 1, 1, 1, 1), True),
    ("full - postprocess", 4, (1, 1, 1, 1, 1), False),
]


# ---- scans from the command line ------------------------------------------------------------
def load_scan_arg(spec: str, *, profile: str = "wads64", intensity_scale: str | None = None, dedup: bool = True,
                  dataset_params: dict | None = None):
    """``SCAN`` = a ``.bin`` path (labels from ``../labels/<stem>.label`` if present) or
    ``dataset:index`` (a registered dataset, built with ``dataset_params``)."""
    from snowbench.datasets._io import build_scan, read_bin, read_label

    import snowbench
    from snowbench.scan import NOT_SNOW, SNOW
    from snowbench.sensors import get_profile

    path = Path(spec)
    if path.suffix == ".bin" or path.is_file():
        prof = get_profile(profile)
        raw = read_bin(path)  # (N, 4) float32
        label = None
        lab_path = path.parent.parent / "labels" / (path.stem + ".label")
        if lab_path.is_file():
            sem = read_label(lab_path, raw.shape[0]) & 0xFFFF
            label = np.where(sem == 110, SNOW, NOT_SNOW).astype(np.int8)
        return build_scan(raw, dedup=dedup, profile=prof, intensity_scale=intensity_scale or prof.intensity_scale,
                          source_id=str(path), label=label)
    name, sep, idx = spec.rpartition(":")
    if not sep or not idx.lstrip("-").isdigit():
        raise ConfigError(f"SCAN {spec!r}: expected a .bin file or DATASET:INDEX (e.g. synthetic-default:0)")
    ds = snowbench.create_dataset(name, **(dataset_params or {}))
    return ds[int(idx)]


def _pr(mask, label):
    from snowbench.metrics import confusion_counts, precision, recall

    c = confusion_counts(mask, label)
    return precision(c), recall(c)


def save_refinement_figure(scan, pl, path, extent_m: float = 25.0) -> Path:
    """Bird's-eye views of the raw scan and of every stage (snow candidates in red)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xyz = np.asarray(scan.xyz)
    near = (np.abs(xyz[:, 0]) < extent_m) & (np.abs(xyz[:, 1]) < extent_m)
    panels = [("raw", None)] + [(k, v) for k, v in pl.stage.items()]
    if scan.label is not None:
        panels.append(("ground truth (110)", scan.label == 1))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.4), squeeze=False)
    for ax, (title, m) in zip(axes[0], panels, strict=False):
        ax.scatter(xyz[near, 0], xyz[near, 1], s=0.05, c="0.6", linewidths=0, rasterized=True)
        if m is not None:
            sel = near & m
            ax.scatter(xyz[sel, 0], xyz[sel, 1], s=0.4, c="red", linewidths=0, rasterized=True)
            title = f"{title}: {int(m.sum())}"
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlim(-extent_m, extent_m)
        ax.set_ylim(-extent_m, extent_m)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"LIORNet pseudo-label refinement, {scan.source_id}", fontsize=10)
    fig.tight_layout()
    from snowbench.results import atomic_path

    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=130)
    finally:
        plt.close(fig)
    return path


def pseudolabels_main(argv: list[str] | None = None) -> int:
    """``snowbench pseudolabels SCAN``: LIORNet pseudo-label cascade of one scan (counts, P/R, figure)."""
    from liornet.pseudolabels import PseudoLabelConfig, cascade
    from snowbench.nn.training import parse_key_values

    p = argparse.ArgumentParser(prog="snowbench pseudolabels",
                                description="LIORNet pseudo-labels (Algorithm 1) of one scan, stage by stage.")
    p.add_argument("scan", metavar="SCAN", help="a .bin file (labels beside in ../labels/ if present) or DATASET:INDEX")
    p.add_argument("--dataset-param", action="append", default=[], metavar="KEY=VALUE", help="for DATASET:INDEX")
    p.add_argument("--profile", default="wads64", help="sensor profile of a .bin file (wads64, vlp32c)")
    p.add_argument("--intensity-scale", choices=("raw255", "unit"), help="of a .bin file (default: the profile's)")
    p.add_argument("--no-dedup", action="store_true", help="keep exact duplicate points of a .bin file")
    p.add_argument("--pseudo-param", action="append", default=[], metavar="KEY=VALUE",
                   help="a PseudoLabelConfig constant, repeatable (e.g. range_limit_m=20)")
    p.add_argument("--figure", help="figure path (default: pseudolabels-<scan>.png)")
    p.add_argument("--no-figure", action="store_true")
    args = p.parse_args(argv)
    try:
        scan = load_scan_arg(args.scan, profile=args.profile, intensity_scale=args.intensity_scale,
                             dedup=not args.no_dedup, dataset_params=parse_key_values(args.dataset_param))
        cfg = PseudoLabelConfig.from_dict(parse_key_values(args.pseudo_param, option="--pseudo-param"))
        t0 = time.perf_counter()
        pl = cascade(scan, cfg)
        ms = (time.perf_counter() - t0) * 1000
    except (ValueError, KeyError, TypeError, ImportError) as exc:
        print(f"snowbench pseudolabels: error: {exc}", file=sys.stderr)
        return 2
    gt = scan.label
    print(f"scan {scan.source_id}: {len(scan)} points, {int(pl.eligible.sum())} after preprocessing "
          f"(range <= {cfg.range_limit_m} m, z > {pl.ground_z_m + cfg.ground_margin_m:.2f} m); {ms:.0f} ms")
    head = f"{'stage':<8} {'snow':>8} {'removed':>8}"
    if gt is not None:
        head += f" {'precision':>10} {'recall':>8}"
        print(f"ground truth: {int((gt == 1).sum())} snow points (label 110)")
    print(head)
    prev = int(pl.eligible.sum())
    for name, m in pl.stage.items():
        line = f"{name:<8} {int(m.sum()):>8} {prev - int(m.sum()):>8}"
        if gt is not None:
            pr, rc = _pr(m, gt)
            line += f" {pr:>10.3f} {rc:>8.3f}"
        print(line)
        prev = int(m.sum())
    extra = f"edge points {int(pl.edge.sum()) if pl.edge is not None else 0}, dense {int(pl.dense.sum()) if pl.dense is not None else 0}"
    print(extra)
    if not args.no_figure:
        stem = Path(args.scan).stem if args.scan.endswith(".bin") else args.scan.replace(":", "-").replace("/", "-")
        out = save_refinement_figure(scan, pl, args.figure or f"pseudolabels-{stem}.png")
        print(f"figure: {out}")
    return 0


# ---- studies ------------------------------------------------------------------------------------
def _split_datasets(args):
    import snowbench
    from snowbench.nn.training import parse_key_values

    base = parse_key_values(args.dataset_param)
    tp = parse_key_values(args.train_param, option="--train-param")
    ep = parse_key_values(args.eval_param, option="--eval-param")
    if tp or ep:
        tr = snowbench.create_dataset(args.dataset, **{**base, **tp})
        ev = snowbench.create_dataset(args.dataset, **{**base, **ep})
        train_idx = range(min(len(tr), args.scans))
        eval_idx = range(min(len(ev), args.eval_scans))
        return [tr.load(i) for i in train_idx], [ev.load(i) for i in eval_idx]
    ds = snowbench.create_dataset(args.dataset, **base)
    n = len(ds)
    if args.scans + args.eval_scans > n:
        raise ConfigError(f"dataset {args.dataset!r} has {n} scans, fewer than --scans {args.scans} + --eval-scans {args.eval_scans}")
    return ([ds.load(i) for i in range(args.scans)],
            [ds.load(i) for i in range(args.scans, args.scans + args.eval_scans)])


def _evaluate(net, scans, pp_flags, pp_range_m):
    """Per-frame counts for each PP flag from one forward pass per scan."""
    from liornet.filter import predict_points
    from liornet.postprocess import postprocess
    from snowbench.metrics import confusion_counts

    out = {pp: [] for pp in pp_flags}
    net.eval()
    for s in scans:
        mask = predict_points(net, s) > 0.5
        for pp in pp_flags:
            m = postprocess(mask, s.range, s.xyz[:, 2], range_limit_m=pp_range_m,
                            ground_z_m=-s.profile.mounting_height_m, ground_margin_m=0.25) if pp else mask
            out[pp].append(confusion_counts(m, s.label))
    return out


def _ms(vals):
    vals = np.asarray([v for v in vals if not np.isnan(v)])
    if vals.size == 0:
        return "–"
    sd = vals.std(ddof=1) if vals.size > 1 else 0.0
    return f"{vals.mean():.3f} ± {sd:.3f}"


def _frame_metrics(counts):
    from snowbench.metrics import f_beta, fnr, fpr, iou, pooled, precision, recall

    cols = {"Precision": [precision(c) for c in counts], "Recall (TPR)": [recall(c) for c in counts],
            "FPR": [fpr(c) for c in counts], "FNR": [fnr(c) for c in counts], "IoU": [iou(c) for c in counts],
            "F1": [f_beta(c, 1.0) for c in counts]}
    return {k: _ms(v) for k, v in cols.items()}, pooled(counts, ("f1",))["f1"]


def study_main(argv: list[str] | None = None) -> int:
    """``snowbench study liornet {config,ablation}``: the paper's studies, small on a CPU."""
    p = argparse.ArgumentParser(prog="snowbench study liornet",
                                description="LIORNet configuration study (Table model_compare) and cumulative ablation (Table ablation).",
                                epilog="example: snowbench study liornet ablation --dataset wads "
                                       "--dataset-param root=../shared/data/wads-mini --train-param frames=042223-042230 "
                                       "--eval-param frames=042231-042234 --scans 8 --eval-scans 4 --epochs 10")
    p.add_argument("study", choices=("config", "ablation"))
    p.add_argument("--dataset", default="synthetic-default")
    p.add_argument("--dataset-param", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--train-param", action="append", default=[], metavar="KEY=VALUE",
                   help="extra dataset parameter for the training scans (e.g. frames=...)")
    p.add_argument("--eval-param", action="append", default=[], metavar="KEY=VALUE",
                   help="extra dataset parameter for the evaluation scans")
    p.add_argument("--scans", type=int, default=4, help="training scans")
    p.add_argument("--eval-scans", type=int, default=2, help="evaluation scans (labelled)")
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--crop-width", type=int, default=128)
    p.add_argument("--crops-per-scan", type=int, default=2)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--base-channels", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--pp-range-m", type=float, default=71.235)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int)
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    try:
        train_scans, eval_scans = _split_datasets(args)
    except (ValueError, KeyError, TypeError, ImportError) as exc:
        print(f"snowbench study liornet: error: {exc}", file=sys.stderr)
        return 2
    if any(s.label is None for s in eval_scans):
        print("snowbench study liornet: error: the evaluation scans have no labels", file=sys.stderr)
        return 2
    from liornet.pseudolabels import PseudoLabelConfig
    from liornet.train import TrainConfig, prepare_training_samples, train

    common = dict(backbone="unetpp", epochs=args.epochs, crop_width=args.crop_width, crops_per_scan=args.crops_per_scan,
                  batch_size=args.batch_size, base_channels=args.base_channels, lr=args.lr, seed=args.seed,
                  threads=args.threads)
    t_start = time.perf_counter()
    print(f"study {args.study}: train {len(train_scans)} scans, evaluate {len(eval_scans)} scans of {args.dataset}, "
          f"{args.epochs} epochs, crops {args.crops_per_scan}x{args.crop_width} columns, PP {args.pp_range_m} m")
    cache = {}

    def samples_for(stages):
        if stages not in cache:
            cache[stages] = prepare_training_samples(train_scans, PseudoLabelConfig(stages=stages))[0]
        return cache[stages]

    if args.study == "config":
        cols = ("Precision", "Recall (TPR)", "FPR", "FNR", "IoU")
        print("\n| ID | UW | PP | DS | " + " | ".join(cols) + " | F1 pooled |")
        print("|---|---|---|---|" + "---|" * (len(cols) + 1))
        results = {}
        for uw in ("none", "last20", "all"):
            for ds in (False, True):
                res = train(None, TrainConfig(uw=uw, deep_supervision=ds, **common), samples=samples_for(4),
                            quiet=args.quiet, desc=f"uw={uw} ds={ds}")
                results[(uw, ds)] = _evaluate(res.model.net, eval_scans, (False, True), args.pp_range_m)
        for i, uw, pp, ds in CONFIG_STUDY:
            m, f1 = _frame_metrics(results[(uw, ds)][pp])
            print(f"| {i} | {UW_LABEL[uw]} | {'O' if pp else 'X'} | {'O' if ds else 'X'} | "
                  + " | ".join(m[c] for c in cols) + f" | {f1:.3f} |")
    else:
        cols = ("Precision", "Recall (TPR)", "F1", "IoU")
        print("\n| Configuration | " + " | ".join(cols) + " | F1 pooled |")
        print("|---|" + "---|" * (len(cols) + 1))
        full = None
        for label, stages, lambdas, pp in ABLATION_STUDY:
            if label.startswith("full - postprocess") and full is not None:
                counts = full[False]
            else:
                res = train(None, TrainConfig(uw="none", deep_supervision=True, lambdas=lambdas, **common),
                            samples=samples_for(stages), quiet=args.quiet, desc=label)
                ev = _evaluate(res.model.net, eval_scans, (False, True), args.pp_range_m)
                counts = ev[pp]
                if label.endswith("= full"):
                    full = ev
            m, f1 = _frame_metrics(counts)
            print(f"| {label} | " + " | ".join(m[c] for c in cols) + f" | {f1:.3f} |")
    print(f"\n(per-frame mean ± sample std over {len(eval_scans)} scans; {time.perf_counter() - t_start:.0f} s)")
    return 0
