"""``snowbench train outdet``: supervised training of 3D-OutDet (labels are read).

The recipe of the official ``train_wads.py`` (sporsho/3D_OutDet 49c1a1a) as far as it states
it: loss = class-weighted cross-entropy + Lovász-softmax (Berman et al., CVPR 2018; classes
present in the scan), class weights ``1 / (frequency + 1e-3)`` from the label counts
("content") of the official ``binary_desnow_wads.yaml``; Adam, lr 1e-3, weight decay 1e-4;
MultiStepLR at epochs 30, 40, 45 (gamma 0.1); 50 epochs; one scan per step, shuffled; with
probability 0.5 a random rotation about z (0-360°), and with probability 0.5 Gaussian noise
(std 0.1, in normalised units) on normalised x, y, z; dropout 0.5 before the last layer; the
saved model is the epoch of highest validation snow IoU (later epochs win ties).

What differs: neighbours are computed once per scan on the unrotated points (the official
code caches them per file after the first computation, on whichever rotation that epoch drew;
exact kNN is rotation-invariant up to float rounding); points labelled ignored (-1) are left
out of the loss (the official data has none); draws come from snowbench's per-epoch seeded
generators, not the official ``configure_randomness(12345)`` stream.

Provenance: the checkpoint records the training scans as ``read="labels", role="trained"`` and,
with ``--export`` (the best validation epoch), the validation scans as ``read="labels",
role="selected"`` (``role="validated"`` for ``--out``, whose last epoch nothing chose).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

from snowbench.errors import ConfigError, InputError

__all__ = ["TrainConfig", "train", "train_main", "class_weights", "lovasz_softmax_flat", "OFFICIAL_SNOW_POINTS",
           "OFFICIAL_ALL_POINTS"]

#: Label counts of the official ``binary_desnow_wads.yaml`` ("content"): label 110 and all labels.
OFFICIAL_SNOW_POINTS = 15_966_358
OFFICIAL_ALL_POINTS = 133_334_764

#: Settings a resumed checkpoint must share with the call that continues it (they shape the
#: schedule or the augmentation; learning rate and weight decay come back with the optimizer
#: state). ``epochs`` may grow: the milestone schedule does not depend on it.
RESUME_KEYS = ("milestones", "gamma", "rotate_p", "jitter_p", "jitter_std")


def class_weights() -> tuple[float, float]:
    """Cross-entropy weights (not snow, snow) = 1 / (class frequency + 1e-3), official."""
    f_snow = OFFICIAL_SNOW_POINTS / OFFICIAL_ALL_POINTS
    return 1.0 / ((1.0 - f_snow) + 1e-3), 1.0 / (f_snow + 1e-3)


@dataclass
class TrainConfig:
    """Hyperparameters (defaults: official ``train_wads.py``)."""

    epochs: int = 50
    lr: float = 1e-3
    weight_decay: float = 1e-4
    milestones: tuple = (30, 40, 45)
    gamma: float = 0.1
    rotate_p: float = 0.5
    jitter_p: float = 0.5
    jitter_std: float = 0.1
    seed: int = 0
    threads: int | None = None

    def __post_init__(self) -> None:
        if int(self.epochs) < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs!r}")
        if not self.lr > 0:
            raise ConfigError(f"lr must be > 0, got {self.lr!r}")
        for name in ("rotate_p", "jitter_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        self.milestones = tuple(int(m) for m in self.milestones)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["milestones"] = list(self.milestones)
        return d


def lovasz_softmax_flat(probas, labels):
    """Lovász-softmax loss over the classes present in ``labels`` (Berman et al., CVPR 2018).

    ``probas`` (P, C) class probabilities, ``labels`` (P,) int64 in 0..C-1."""
    import torch

    losses = []
    for c in range(probas.shape[1]):
        fg = (labels == c).to(probas.dtype)
        if fg.sum() == 0:
            continue
        errors = (fg - probas[:, c]).abs()
        errors_sorted, perm = torch.sort(errors, 0, descending=True)
        gt = fg[perm]
        gts = gt.sum()
        inter = gts - gt.cumsum(0)
        union = gts + (1.0 - gt).cumsum(0)
        jac = 1.0 - inter / union
        if len(gt) > 1:
            jac = torch.cat((jac[:1], jac[1:] - jac[:-1]))
        losses.append(torch.dot(errors_sorted, jac))
    return torch.stack(losses).mean() if losses else probas.sum() * 0.0


def _sample(scan):
    """(xyz float32, intensity raw255, dist + 1, ind, labels int64) of one labelled scan."""
    from .filter import features

    if scan.label is None:
        raise InputError(f"outdet training needs labels, but scan {scan.source_id!r} has none")
    x, dist, ind = features(scan.xyz, scan.intensity_as("raw255"))
    return {"xyz": np.asarray(scan.xyz, np.float32), "i": scan.intensity_as("raw255").astype(np.float32),
            "dist": dist, "ind": ind, "label": np.asarray(scan.label).astype(np.int64), "id": scan.source_id}


def _normalise(xyz, inten):
    from .filter import MEAN, STD

    return ((np.concatenate([xyz, inten[:, None]], 1) - MEAN) / STD).astype(np.float32)


def _evaluate(model, samples) -> dict:
    import torch

    model.eval()
    tp = fp = fn = 0
    with torch.no_grad():
        for s in samples:
            x = torch.from_numpy(_normalise(s["xyz"], s["i"]))
            pred = model(x, torch.from_numpy(s["dist"]), torch.from_numpy(s["ind"])).argmax(1).numpy() == 1
            lab, valid = s["label"] == 1, s["label"] >= 0
            tp += int((pred & lab & valid).sum())
            fp += int((pred & ~lab & valid).sum())
            fn += int((~pred & lab & valid).sum())
    p = tp / (tp + fp) if tp + fp else float("nan")
    r = tp / (tp + fn) if tp + fn else float("nan")
    iou = tp / (tp + fp + fn) if tp + fp + fn else float("nan")
    return {"val_precision": p, "val_recall": r, "val_iou": iou, "val_tp": tp, "val_fp": fp, "val_fn": fn}


def _augmented(s: dict, cfg: TrainConfig, rng) -> np.ndarray:
    """Normalised (N, 4) input of one sample: rotated about z with probability ``rotate_p``, x, y, z
    jittered with probability ``jitter_p`` (draws in this order from ``rng``)."""
    xyz = s["xyz"]
    if rng.random() < cfg.rotate_p:
        a = np.deg2rad(rng.random() * 360.0)
        c, si = np.cos(a), np.sin(a)
        xyz = xyz.copy()
        xy = xyz[:, :2].astype(np.float64)
        xyz[:, 0] = xy[:, 0] * c - xy[:, 1] * si
        xyz[:, 1] = xy[:, 0] * si + xy[:, 1] * c
    x = _normalise(xyz, s["i"])
    if rng.random() < cfg.jitter_p:
        x[:, :3] += rng.normal(0.0, cfg.jitter_std, size=(len(x), 3)).astype(np.float32)
    return x


def _provenances(scans, val_scans, provenance, val_provenance) -> tuple[dict, dict, dict]:
    """(training scans', ``--out``'s, ``--export``'s) provenance: the training scans (labels read),
    plus the validation scans as ``validated`` (every epoch's checkpoint) or ``selected`` (the export)."""
    from snowbench.nn.trainer import add_seen
    from snowbench.seen import is_dataset, provenance_of

    what = "snowbench train outdet (supervised: per-point labels read)"
    prov = provenance if provenance is not None else (provenance_of(scans, read="labels", role="trained", what=what)
                                                      if is_dataset(scans) else {"seen": []})
    vprov_sel = vprov_val = {"seen": []}
    if val_scans is not None:
        base = val_provenance if val_provenance is not None else provenance_of(
            val_scans, read="labels", role="selected", what="validation IoU chose the exported epoch")
        vprov_sel = base
        vprov_val = {"seen": [{**d, "role": "validated", "what": "validation figures reported"} for d in base["seen"]]}
    return prov, {"seen": add_seen(prov, vprov_val["seen"])["seen"]}, {"seen": add_seen(prov, vprov_sel["seen"])["seen"]}


def _scans_of(source):
    from snowbench.seen import is_dataset

    if source is None:
        return []
    return [source.load(i) for i in range(len(source))] if is_dataset(source) else list(source)


def train(scans, cfg: TrainConfig | None = None, *, out=None, resume=False, val_scans=None, export=None,
          provenance: dict | None = None, val_provenance: dict | None = None, command: str = "", quiet: bool = True):
    """Train 3D-OutDet on labelled ``scans`` (a dataset, or a list of Scans with ``provenance=``).

    ``out``: checkpoint after every epoch (resumable; ``resume=True`` or a path continues
    bit-identically on CPU; a checkpoint whose :data:`RESUME_KEYS` settings differ is refused,
    :func:`snowbench.nn.trainer.resume_into`). ``val_scans``: labelled dataset (or Scans with
    ``val_provenance=``) scored after every epoch (``val_iou``, ``val_precision``,
    ``val_recall``). ``export``: the weights of the best validation IoU so far (the last epoch
    without ``val_scans``), written whenever it improves. Returns a
    :class:`snowbench.nn.training.TrainResult`.
    """
    import torch

    from snowbench.nn import save_checkpoint
    from snowbench.nn.trainer import BestEpoch, as_path, resume_into
    from snowbench.nn.training import TrainResult, run_epochs, seed_everything
    from snowbench.resume import resume_path
    from snowbench.seen import is_dataset, require_source_provenance
    from snowbench.threads import resolve_threads, torch_threads

    from .model import ARCH, OutDetNet

    cfg = cfg or TrainConfig()
    t0 = time.perf_counter()
    require_source_provenance(scans, provenance, writes=out is not None or export is not None)
    if val_scans is not None and not is_dataset(val_scans) and val_provenance is None and (out or export):
        raise ConfigError("validation Scans need val_provenance= (they select the exported epoch)")
    resume_from = resume_path(resume, out)
    prov, train_prov, export_prov = _provenances(scans, val_scans, provenance, val_provenance)

    seed_everything(cfg.seed)
    with torch_threads(resolve_threads(cfg.threads)):
        samples = [_sample(s) for s in _scans_of(scans)]
        if not samples:
            raise InputError("outdet training: no training scans")
        vsamples = [_sample(s) for s in _scans_of(val_scans)]
        model = OutDetNet()
        optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=list(cfg.milestones), gamma=cfg.gamma)
        start, history, _ = resume_into(resume_from, out, model=model, optimizer=optimizer, scheduler=scheduler,
                                        arch=ARCH, settings=cfg.to_dict(), keys=RESUME_KEYS, settings_key="recipe")
        criterion = torch.nn.CrossEntropyLoss(weight=torch.tensor(class_weights(), dtype=torch.float32), ignore_index=-1)

        def batches(epoch, rng):
            for k in rng.permutation(len(samples)):
                s = samples[int(k)]
                yield _augmented(s, cfg, rng), s

        def step(batch):
            x, s = batch
            logit = model(torch.from_numpy(x), torch.from_numpy(s["dist"]), torch.from_numpy(s["ind"]))
            lab = torch.from_numpy(s["label"])
            valid = lab >= 0
            loss = criterion(logit, lab) + lovasz_softmax_flat(torch.softmax(logit[valid], 1), lab[valid])
            return loss

        best = BestEpoch("val_iou", history, ties="latest")  # NaN never wins; later epochs win ties

        def on_epoch_end(epoch, rec):
            extra_rec = _evaluate(model, vsamples) if vsamples else {}
            improved = best.offer(extra_rec.get("val_iou")) if vsamples else True
            if export is not None and improved:
                save_checkpoint(export, model, arch=ARCH, epoch=epoch, provenance=export_prov if vsamples else prov,
                                extra={"recipe": cfg.to_dict(), "command": command, "selected_epoch": epoch, **extra_rec})
            model.train()
            return extra_rec

        extra = {"recipe": cfg.to_dict(), "command": command, "n_scans": len(samples), "n_val_scans": len(vsamples)}
        history = run_epochs(model=model, optimizer=optimizer, scheduler=scheduler, epochs=cfg.epochs,
                             batches=batches, step=step, seed=cfg.seed, n_batches=len(samples), start_epoch=start,
                             history=history, checkpoint_path=out, arch=ARCH if out is not None else None,
                             extra=extra, provenance=train_prov, quiet=quiet, desc="outdet",
                             on_epoch_end=on_epoch_end)
    model.eval()
    return TrainResult(model=model, history=history, extra=extra, seconds=time.perf_counter() - t0,
                       out=as_path(out), export=as_path(export))


def build_parser() -> argparse.ArgumentParser:
    from snowbench.resume import add_resume_option

    d = TrainConfig()
    p = argparse.ArgumentParser(prog="snowbench train outdet",
                                description="Supervised training of 3D-OutDet (per-point labels are read).")
    p.add_argument("--dataset", default="wads", help="registry name of a labelled dataset (default wads)")
    p.add_argument("--data-root", default=None, help="dataset root folder (dataset parameter root=)")
    p.add_argument("--dataset-param", action="append", default=[], metavar="KEY=VALUE", help="dataset parameter, repeatable")
    p.add_argument("--split", default="train", help="named split to train on (default train)")
    p.add_argument("--val-split", default="val", help="named split scored after every epoch (default val; '' = none)")
    p.add_argument("--epochs", type=int, default=d.epochs, help=f"epochs (default {d.epochs}, official)")
    p.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate (default {d.lr}, official)")
    p.add_argument("--seed", type=int, default=d.seed, help="run seed (default 0)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: snowbench's thread policy)")
    p.add_argument("--out", required=True, help="checkpoint written after every epoch (resumable)")
    p.add_argument("--export", default=None, help="weights of the best validation IoU (usable as outdet.weights=)")
    add_resume_option(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _fail(msg: str) -> int:
    print(f"snowbench train outdet: error: {msg}", file=sys.stderr)
    return 2


def train_main(argv: list[str] | None = None) -> int:
    """Entry point of ``snowbench train outdet``; returns a process exit code."""
    args = build_parser().parse_args(argv)
    import snowbench
    from snowbench.nn import CheckpointError
    from snowbench.nn.training import parse_key_values
    from snowbench.results import check_writable

    try:
        cfg = TrainConfig(epochs=args.epochs, lr=args.lr, seed=args.seed, threads=args.threads)
        check_writable(args.out, "--out")
        if args.export:
            check_writable(args.export, "--export")
        params = parse_key_values(args.dataset_param)
        if args.data_root:
            params["root"] = args.data_root
        ds = snowbench.create_dataset(args.dataset, **params, split=args.split)
        vds = snowbench.create_dataset(args.dataset, **params, split=args.val_split) if args.val_split else None
    except (ValueError, KeyError, TypeError, ImportError, OSError) as exc:
        return _fail(str(exc))
    if vds is not None and set(vds.scan_ids()) & set(ds.scan_ids()):
        return _fail(f"splits {args.split!r} and {args.val_split!r} share scans; validate on other scans")
    command = "snowbench train outdet " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    try:
        res = train(ds, cfg, out=args.out, resume=args.resume is not None and (args.resume or True),
                    val_scans=vds, export=args.export, command=command, quiet=args.quiet)
    except CheckpointError as exc:
        return _fail(str(exc))
    except (ValueError, KeyError, TypeError, OSError, FileNotFoundError) as exc:
        return _fail(str(exc))
    h = res.history[-1] if res.history else {}
    val = (f"; val P {h['val_precision']:.3f} R {h['val_recall']:.3f} IoU {h['val_iou']:.3f}"
           if "val_iou" in h else "")
    print(f"outdet: {len(res.history)} epoch(s) on {len(ds)} scan(s) of {args.dataset} {args.split}; "
          f"last loss {h.get('loss', float('nan')):.4f}{val}; {res.seconds:.1f} s; checkpoint {args.out}")
    return 0
