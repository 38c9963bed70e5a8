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

from snowbench.errors import ConfigError, InputError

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
def _study_parser() -> argparse.ArgumentParser:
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
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run directory of the evaluation (a new one), trained weights in DIR-weights/ "
                        "(default runs/study-liornet-STUDY-YYYYmmdd-HHMMSS)")
    p.add_argument("--quiet", action="store_true")
    return p


def _split_datasets(args):
    """(training Scans, evaluation dataset spec, number of evaluation scans).

    With ``--train-param``/``--eval-param`` the two sets are the first ``--scans`` and
    ``--eval-scans`` of two parameterisations of ``--dataset``; without, the first ``--scans``
    scans train and the next ``--eval-scans`` (dataset ``scan-range``) are evaluated."""
    import json

    import snowbench
    from snowbench.nn.study import register_scan_range
    from snowbench.params import parse_key_values
    from snowbench.runner import DatasetSpec

    base = parse_key_values(args.dataset_param)
    tp = parse_key_values(args.train_param, option="--train-param")
    ep = parse_key_values(args.eval_param, option="--eval-param")
    if tp or ep:
        tr = snowbench.create_dataset(args.dataset, **{**base, **tp})
        spec = DatasetSpec.of(args.dataset, **{**base, **ep})
        return [tr.load(i) for i in range(min(len(tr), args.scans))], spec, args.eval_scans
    ds = snowbench.create_dataset(args.dataset, **base)
    n = len(ds)
    if args.scans + args.eval_scans > n:
        raise ConfigError(f"dataset {args.dataset!r} has {n} scans, fewer than --scans {args.scans} + --eval-scans {args.eval_scans}")
    register_scan_range()
    spec = DatasetSpec.of("scan-range", dataset=args.dataset, params=json.dumps(base, sort_keys=True, default=str),
                          start=args.scans, stop=args.scans + args.eval_scans)
    return [ds.load(i) for i in range(args.scans)], spec, args.eval_scans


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


class _Study:
    """Trains the study's configurations, saves their weights, and scores them in one harness run."""

    def __init__(self, args, train_scans, weights_dir: Path) -> None:
        self.args, self.train_scans, self.weights_dir = args, train_scans, weights_dir
        self.common = dict(backbone="unetpp", epochs=args.epochs, crop_width=args.crop_width,
                           crops_per_scan=args.crops_per_scan, batch_size=args.batch_size,
                           base_channels=args.base_channels, lr=args.lr, seed=args.seed, threads=args.threads)
        self.samples: dict = {}

    def samples_for(self, stages: int):
        from liornet.pseudolabels import PseudoLabelConfig
        from liornet.train import prepare_training_samples

        if stages not in self.samples:
            self.samples[stages] = prepare_training_samples(self.train_scans, PseudoLabelConfig(stages=stages))[0]
        return self.samples[stages]

    def weights(self, tag: str, stages: int, **cfg_kw) -> str:
        """Train one configuration on the study's samples; its weights file."""
        from liornet.model import make_arch
        from liornet.train import TrainConfig, train
        from snowbench.nn.checkpoint import save_checkpoint

        cfg = TrainConfig(**cfg_kw, **self.common)
        res = train(None, cfg, samples=self.samples_for(stages), quiet=self.args.quiet, desc=tag)
        path = self.weights_dir / f"{tag}.pt"
        save_checkpoint(path, res.model, arch=make_arch(cfg.backbone, cfg.base_channels, cfg.deep_supervision),
                        epoch=len(res.history), extra=res.extra)
        return str(path)

    def spec(self, weights: str, pp: bool):
        """The ``liornet`` filter the study scores: the reference inference path (the trained
        modules unchanged), post-processing at ``--pp-range-m`` or none."""
        from snowbench.runner import FilterSpec

        kw = {"threads": self.args.threads} if self.args.threads else {}
        return FilterSpec.of("liornet", weights=weights, postprocess=bool(pp), pp_range_m=self.args.pp_range_m,
                             backend="torch-reference", **kw)


def _config_rows(study: _Study) -> list:
    """[(row cells, filter spec)] of Table model_compare, the weights of each (UW, DS) trained once."""
    weights = {(uw, ds): study.weights(f"uw-{uw}_ds-{ds}", 4, uw=uw, deep_supervision=ds)
               for uw in ("none", "last20", "all") for ds in (False, True)}
    return [((str(i), UW_LABEL[uw], "O" if pp else "X", "O" if ds else "X"), study.spec(weights[(uw, ds)], pp))
            for i, uw, pp, ds in CONFIG_STUDY]


def _ablation_rows(study: _Study) -> list:
    """[(row cells, filter spec)] of Table ablation; "full - postprocess" reuses the full model's weights."""
    rows, full = [], None
    for label, stages, lambdas, pp in ABLATION_STUDY:
        if label.startswith("full - postprocess") and full is not None:
            w = full
        else:
            w = study.weights(f"ablation-{len(rows) + 1}", stages, uw="none", deep_supervision=True, lambdas=lambdas)
            full = w if label.endswith("= full") else full
        rows.append(((label,), study.spec(w, pp)))
    return rows


def _print_table(kind: str, rows: list, counts: list) -> None:
    if kind == "config":
        cols, head = ("Precision", "Recall (TPR)", "FPR", "FNR", "IoU"), "| ID | UW | PP | DS | "
    else:
        cols, head = ("Precision", "Recall (TPR)", "F1", "IoU"), "| Configuration | "
    print("\n" + head + " | ".join(cols) + " | F1 pooled |")
    print("|---" * (head.count("|") - 1) + "|" + "---|" * (len(cols) + 1))
    for (cells, _), c in zip(rows, counts, strict=True):
        m, f1 = _frame_metrics(c)
        print("| " + " | ".join(cells) + " | " + " | ".join(m[k] for k in cols) + f" | {f1:.3f} |")


def study_main(argv: list[str] | None = None) -> int:
    """``snowbench study liornet {config,ablation}``: the paper's studies, small on a CPU.

    The trained weights are scored by :func:`snowbench.run_benchmark` (one run, every
    configuration a ``liornet`` filter spec), so the tables come with a run directory and its
    manifest; the tables are then computed from the run's per-scan counts."""
    from snowbench.nn.study import evaluate, frame_counts

    args = _study_parser().parse_args(argv)
    run_dir = Path(args.out or f"runs/study-liornet-{args.study}-{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        if run_dir.exists():  # checked before any training
            raise ConfigError(f"--out {run_dir} exists; the study writes a new run there, choose another")
        train_scans, eval_spec, n_eval = _split_datasets(args)
        if not eval_spec.build().has_labels:
            raise InputError("the evaluation scans have no labels")
    except (ValueError, KeyError, TypeError, ImportError) as exc:
        print(f"snowbench study liornet: error: {exc}", file=sys.stderr)
        return 2
    t_start = time.perf_counter()
    print(f"study {args.study}: train {len(train_scans)} scans, evaluate {n_eval} scans of {args.dataset}, "
          f"{args.epochs} epochs, crops {args.crops_per_scan}x{args.crop_width} columns, PP {args.pp_range_m} m")
    study = _Study(args, train_scans, run_dir.with_name(run_dir.name + "-weights"))
    rows = _config_rows(study) if args.study == "config" else _ablation_rows(study)
    specs = list(dict.fromkeys(spec for _, spec in rows))
    command = "snowbench study liornet " + " ".join(argv if argv is not None else sys.argv[1:])
    evaluate(specs, eval_spec, run_dir=run_dir, max_scans=n_eval, command=command)
    _print_table(args.study, rows, frame_counts(run_dir, [spec for _, spec in rows]))
    print(f"\n(per-frame mean ± sample std over {n_eval} scans; {time.perf_counter() - t_start:.0f} s)")
    print(f"run: {run_dir} (snowbench show {run_dir}; weights in {study.weights_dir})")
    return 0
