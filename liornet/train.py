"""LIORNet self-supervised training (``snowbench train liornet``).

The network learns the pseudo-labels of Algorithm 1 through the five loss terms of Eqs. 1-6;
no ground-truth label is ever read: every scan passes through
:func:`snowbench.nn.training.strip_labels` before anything else touches it.

Plumbing is shared with LiSnowNet (:mod:`snowbench.nn`): seeding, the resumable epoch loop
with a progress bar and a checkpoint after every epoch, Adam with exponential learning-rate
decay (lr 1e-3 -> 1e-4 over the run, as LiSnowNet), random width crops (circular in azimuth)
for CPU speed, and weights-only checkpoints.

Configuration options of the paper (Table model_compare), all flags here:

- ``--backbone unet|unetpp``;
- ``--uw none|last20|all``: uncertainty weighting never, only in the last 20 % of epochs, or
  always (Eq. 6); "none" uses the fixed-weight sum;
- ``--ds / --no-ds``: deep supervision (auxiliary heads, loss averaged over heads);
- post-processing (PP) is an inference option of the filter (``liornet.postprocess``,
  ``liornet.pp_range_m``), not of training;
- ``--no-second-pass-training``: by default every scan also contributes its second-pass image
  (points hidden behind a nearer point on another surface, re-projected; see
  :mod:`liornet.data`), matching what inference feeds the network.

Distillation (``--teacher PATH`` or ``--teacher shipped``; not in the paper, issue 24's smaller
student): the loss is then the binary cross-entropy between each head of the network being
trained and the teacher's snow probability (its main head, computed once per training image
before any crop), averaged over the valid pixels and over heads, in place of Eqs. 1-6. The
images are the same (labels stripped, pseudo-labels computed but unused by the loss); no label
is read here either. The teacher's own provenance is inherited: what it saw, the student saw.

Decisions: one epoch = ``--crops-per-scan`` random crops (``--crop-width`` columns, default
256 of 2048) of every training scan, ``--batch-size`` crops per step; this keeps an epoch on ~10 scans to seconds on
a CPU. The paper trains 100 epochs on full WADS on a GPU; its batch size and crop policy are not
given (**unverified**).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from liornet.model import (  # re-exported (public names)
    ARCH_VERSION,
    LIORNetModule,
    load_model,
    make_arch,
)
from snowbench.errors import ConfigError
from snowbench.resume import add_resume_option, resume_path, resume_source

__all__ = ["TrainConfig", "train", "export_weights", "train_main", "build_parser", "ARCH_VERSION", "make_arch", "LIORNetModule",
           "training_provenance", "recipe_provenance", "teacher_record", "distillation_loss"]

UW_MODES = ("none", "last20", "all")

# Settings a resumed checkpoint must share with the call that continues it (they shape the
# schedule, the batches, the pseudo-labels or the loss; the learning rate comes back with the
# optimizer state); threads and the seed of the remaining epochs may change.
RESUME_KEYS = ("backbone", "base_channels", "deep_supervision", "uw", "epochs", "crop_width", "batch_size",
               "crops_per_scan", "lr_final_factor", "lambdas", "alpha", "beta", "gamma", "t_int", "t_range_m", "teacher",
               "t_ground_m", "second_pass_training", "pseudo")


@dataclass
class TrainConfig:
    backbone: str = "unetpp"
    base_channels: int = 8
    deep_supervision: bool = True
    uw: str = "none"
    epochs: int = 20
    crop_width: int = 256
    batch_size: int = 4
    crops_per_scan: int = 1
    lr: float = 1e-3
    lr_final_factor: float = 0.1
    seed: int = 0
    lambdas: tuple = (1, 1, 1, 1, 1)
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 1.0
    t_int: float = 1.0 / 255.0
    t_range_m: float = 1.0
    t_ground_m: float = 0.05
    second_pass_training: bool = True
    threads: int | None = None
    pseudo: dict = field(default_factory=dict)
    teacher: str | None = None  # distil from these LIORNet weights ("shipped": SHIPPED_WEIGHTS)

    def __post_init__(self) -> None:
        if self.backbone not in ("unet", "unetpp"):
            raise ConfigError(f"backbone must be 'unet' or 'unetpp', got {self.backbone!r}")
        if self.uw not in UW_MODES:
            raise ConfigError(f"uw must be one of {UW_MODES}, got {self.uw!r}")
        if int(self.epochs) < 1 or int(self.batch_size) < 1 or int(self.crop_width) < 8:
            raise ConfigError("epochs and batch_size must be >= 1 and crop_width >= 8")
        self.lambdas = tuple(float(v) for v in self.lambdas)
        if len(self.lambdas) != 5:
            raise ConfigError(f"lambdas needs 5 values (intensity, reflectivity, edge, sparsity, threshold), got {self.lambdas}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["lambdas"] = list(self.lambdas)
        return d

    def uses_uncertainty(self, epoch: int) -> bool:
        if self.uw == "all":
            return True
        if self.uw == "last20":
            return epoch >= int(round(0.8 * int(self.epochs)))
        return False


def _to_tensor_sample(sample: dict):
    import torch

    from liornet.data import MAP_KEYS

    stack = np.concatenate([sample["x"]] + [sample[k] for k in MAP_KEYS], axis=0)  # (4 + 8, H, W)
    return torch.from_numpy(np.ascontiguousarray(stack))


def _split(batch):
    from liornet.data import IN_CHANNELS, MAP_KEYS

    x = batch[:, :IN_CHANNELS]
    maps = {k: batch[:, IN_CHANNELS + i:IN_CHANNELS + i + 1] for i, k in enumerate(MAP_KEYS)}
    return x, maps


def prepare_training_samples(scans, pseudo_cfg, quiet=True, second_pass: bool = True) -> tuple[list, dict]:
    """Strip labels, compute pseudo-labels and tensors; returns (tensors, summary counts).

    With ``second_pass`` every scan also contributes its second-pass image (see
    :mod:`liornet.data`), so training sees the sparse images inference produces."""
    from liornet.data import prepare_sample
    from snowbench.nn.training import strip_labels
    from snowbench.progress import progress

    tensors, totals = [], {}
    for scan in progress(scans, desc="pseudo-labels", quiet=True if quiet else None):
        scan = strip_labels(scan)
        s = prepare_sample(scan, pseudo_cfg, second_pass=second_pass)
        for k, v in s["pseudo"].counts().items():
            totals[k] = totals.get(k, 0) + v
        tensors.append(_to_tensor_sample(s))
        if s.get("second") is not None:
            tensors.append(_to_tensor_sample(s["second"]))
            totals["second_pass_images"] = totals.get("second_pass_images", 0) + 1
    if not tensors:
        raise ConfigError("LIORNet training: no scans to train on")
    totals["images"] = len(tensors)
    totals["scans"] = len(tensors) - totals.get("second_pass_images", 0)
    return tensors, totals


def train(scans=None, cfg: TrainConfig | None = None, *, samples=None, out=None, resume=False,
          quiet: bool = True, extra: dict | None = None, desc: str = "liornet",
          stop_after_epochs: int | None = None, provenance: dict | None = None):
    """Train LIORNet on ``scans`` (a dataset or a list of Scans; labels stripped) or on pre-built
    ``samples`` tensors. A dataset's scans are recorded as the training data (``provenance``
    defaults to :func:`training_provenance` of it); a list of Scans written to ``out`` needs
    ``provenance``.

    ``out``: checkpoint path written after every epoch (atomic). ``resume``: False, True
    (continue from ``out`` when it exists) or a checkpoint path (continue from it; it is copied
    to ``out``, which training goes on writing), the same values as LiSnowNet's ``train``; the
    checkpoint must have this configuration's architecture and its :data:`RESUME_KEYS` settings
    (:func:`snowbench.nn.trainer.resume_into`). ``stop_after_epochs``: run at most this many epochs in this call (time-boxed
    sessions; the schedule still spans ``cfg.epochs``, resume later).
    Returns a :class:`snowbench.nn.training.TrainResult`: the module (``.net``,
    ``.criterion``), the per-epoch history (loss, each term, log sigma) and the record stored in
    the checkpoint. ``provenance`` (``{"seen": [...]}``, see :func:`training_provenance`) is
    stored in every checkpoint; the recipe's own record (``second_pass_training``) is added to
    it here.
    """
    import torch

    from liornet.pseudolabels import PseudoLabelConfig
    from snowbench.nn.trainer import resume_into
    from snowbench.nn.training import (
        TrainResult,
        collate_range_images,
        make_adam,
        make_exponential_decay,
        random_crop_width,
        run_epochs,
        seed_everything,
    )
    from snowbench.seen import is_dataset, require_source_provenance

    cfg = cfg or TrainConfig()
    resume_from = resume_path(resume, out)  # a missing checkpoint is named before any work
    require_source_provenance(scans, provenance, writes=out is not None)
    if is_dataset(scans):
        dataset = scans
        scans = [dataset.load(i) for i in range(len(dataset))]
        if provenance is None:
            provenance = training_provenance(dataset, distilled=bool(cfg.teacher))
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    pseudo_cfg = PseudoLabelConfig.from_dict(cfg.pseudo)
    t0 = time.perf_counter()
    summary = {}
    if samples is None:
        samples, summary = prepare_training_samples(scans, pseudo_cfg, quiet=quiet,
                                                    second_pass=cfg.second_pass_training)
    teacher = None
    if cfg.teacher:
        teacher = teacher_record(cfg.teacher)
        samples = with_teacher_probabilities(samples, teacher["net"])
        provenance = inherit_provenance(provenance, teacher["provenance"])
    seed_everything(cfg.seed)
    arch = make_arch(cfg.backbone, cfg.base_channels, cfg.deep_supervision)
    module = LIORNetModule(arch, cfg.lambdas, cfg.alpha, cfg.beta, cfg.gamma, cfg.t_int, cfg.t_range_m, cfg.t_ground_m)
    opt = make_adam(module, lr=cfg.lr)
    sched = make_exponential_decay(opt, cfg.epochs, cfg.lr_final_factor)
    start, history, _ = resume_into(resume_from, out, model=module, optimizer=opt, scheduler=sched, arch=arch,
                                    settings=cfg.to_dict(), keys=RESUME_KEYS, settings_key="train_config")
    n = len(samples)
    bs = int(cfg.batch_size)

    def batches(epoch, rng):
        order = np.concatenate([rng.permutation(n) for _ in range(int(cfg.crops_per_scan))])
        uw = cfg.uses_uncertainty(epoch)
        for i in range(0, len(order), bs):
            crops = [random_crop_width(samples[j], cfg.crop_width, rng) for j in order[i:i + bs]]
            yield collate_range_images(crops, fill=0.0), uw

    def step(item):
        batch, uw = item
        if teacher is not None:
            x, maps = _split(batch[:, :-1])
            total = distillation_loss(module.net(x), batch[:, -1:], maps["valid"])
            return total, {"distill": float(total.detach())}
        x, maps = _split(batch)
        total, terms = module.criterion(module.net(x), maps, use_uncertainty=uw)
        logs = dict(terms)
        for i, t in enumerate(("intensity", "reflectivity", "edge", "sparsity", "threshold")):
            logs[f"log_sigma_{t}"] = float(module.criterion.log_sigma[i].detach())
        logs["uw"] = float(uw)
        return total, logs

    record = {"train_config": cfg.to_dict(), "pseudo_config": pseudo_cfg.to_dict(),
              "pseudo_label_counts": summary, **(extra or {})}
    if teacher is not None:
        record["teacher"] = {k: v for k, v in teacher.items() if k in ("name", "sha256", "arch")}
    end = cfg.epochs if stop_after_epochs is None else min(cfg.epochs, start + int(stop_after_epochs))
    history = run_epochs(model=module, optimizer=opt, scheduler=sched, epochs=end, batches=batches,
                         step=step, seed=cfg.seed, n_batches=(n * int(cfg.crops_per_scan) + bs - 1) // bs, start_epoch=start,
                         history=history, checkpoint_path=out, arch=arch, extra=record, quiet=quiet, desc=desc,
                         provenance=recipe_provenance(cfg, provenance))
    module.eval()
    return TrainResult(model=module, history=history, extra=record, seconds=time.perf_counter() - t0,
                       out=Path(out) if out is not None else None)


def teacher_record(teacher: str) -> dict:
    """The teacher of a distillation: ``{"path", "name", "sha256", "arch", "provenance", "net"}``
    (``net``: the loaded network, eval mode); ``"shipped"`` is
    :data:`liornet.filter.SHIPPED_WEIGHTS`. A missing or corrupt file is a
    :class:`snowbench.nn.CheckpointError` (or FileNotFoundError) naming it, before any work."""
    from liornet.filter import SHIPPED_WEIGHTS
    from snowbench.nn.backends import file_digest

    path = SHIPPED_WEIGHTS if teacher == "shipped" else Path(teacher)
    if not path.is_file():
        raise FileNotFoundError(f"--teacher {teacher}: no such weights file")
    net, ckpt = load_model(path)
    return {"path": str(path), "name": path.name, "sha256": file_digest(path), "arch": ckpt.arch,
            "provenance": ckpt.provenance or {}, "net": net}


def with_teacher_probabilities(samples: list, net) -> list:
    """Each training tensor (C, H, W) with one more channel: the snow probability of the teacher
    network ``net`` (sigmoid of its main head) on the whole image, computed once, so every crop
    of the image carries the teacher's output at the same pixels."""
    import torch

    from liornet.data import IN_CHANNELS

    out = []
    with torch.inference_mode():
        for t in samples:
            p = torch.sigmoid(net(t[None, :IN_CHANNELS], main_only=True)[-1])[0]  # (1, H, W)
            out.append(torch.cat([t, p.to(t.dtype)], dim=0))
    return out


def distillation_loss(outputs, teacher_prob, valid):
    """Binary cross-entropy of every head's logits against the teacher's probability, averaged
    over the valid pixels, then over heads."""
    import torch
    import torch.nn.functional as F

    if isinstance(outputs, torch.Tensor):
        outputs = [outputs]
    losses = []
    for o in outputs:
        bce = F.binary_cross_entropy_with_logits(o, teacher_prob, reduction="none")
        losses.append((bce * valid).sum() / valid.sum().clamp_min(1.0))
    return torch.stack(losses).mean()


def inherit_provenance(own: dict | None, other: dict) -> dict:
    """``own`` plus every seen-data record of the provenance ``other`` (a teacher's, a recipe's)
    not already in it."""
    prov = dict(own or {})
    seen = list(prov.get("seen", []))
    for rec in other.get("seen", []):
        if rec not in seen:
            seen.append(rec)
    prov["seen"] = seen
    return prov


def training_provenance(dataset, scan_ids=None, name: str | None = None, distilled: bool = False) -> dict:
    """Provenance of weights trained on ``scan_ids`` (default: all) of ``dataset``: their
    points, labels stripped, plus what the dataset's generator was calibrated from.
    ``distilled``: trained on a teacher's outputs on those points (``--teacher``), not on the
    pseudo-labels (the teacher's own records are added by :func:`train`)."""
    from snowbench.seen import provenance_of

    what = ("LIORNet student weights, distilled from a teacher's outputs (ground-truth labels stripped)" if distilled
            else "LIORNet weights, self-supervised on pseudo-labels (ground-truth labels stripped)")
    return provenance_of(dataset, scan_ids, read="points", role="trained", name=name, what=what)


def recipe_provenance(cfg: TrainConfig, provenance: dict | None) -> dict:
    """``provenance`` plus the record of a recipe default chosen on wads-mini validation labels."""
    from snowbench.seen import WADS_MINI_VAL, SeenData

    recs = [SeenData("wads", WADS_MINI_VAL, "labels", "selected",
                     "second_pass_training=True recipe, chosen after two seeds' false positives on these "
                     "validation frames were traced to collided points").to_dict()] if cfg.second_pass_training else []
    return inherit_provenance(provenance, {"seen": recs})


def shipped_provenance() -> dict:
    """What ``liornet/weights/liornet-unetpp-synthetic.pt`` was trained on, as recorded in it:
    the points of all 24 synthetic-default scans (labels stripped), transitively the label
    statistics of the 12 wads-mini frames the generator was calibrated from, and the
    second-pass-training recipe chosen on the validation frames 042231-042234."""
    from snowbench.datasets.synthetic import DEFAULT_SET_FINGERPRINT, DefaultSyntheticDataset

    from snowbench.seen import SeenData, dataset_seen_data, expand_transitive

    ids = tuple(DefaultSyntheticDataset().scan_ids())
    direct = SeenData("synthetic-default", ids, "points", "trained",
                      "shipped LIORNet weights, self-supervised on pseudo-labels (ground-truth labels stripped)",
                      DEFAULT_SET_FINGERPRINT)
    prov = {"seen": [r.to_dict() for r in expand_transitive([direct], dataset_seen_data)]}
    return recipe_provenance(TrainConfig(second_pass_training=True), prov)


def export_weights(src, dst) -> Path:
    """Copy a training checkpoint without optimizer/scheduler state (what gets shipped): same
    architecture record, weights and ``extra`` (recipe, history), a third of the size."""
    from snowbench.nn.checkpoint import save_checkpoint

    net, ckpt = load_model(src)  # validates the file and its architecture
    module = LIORNetModule(ckpt.arch)
    module.load_state_dict(ckpt.state_dict)
    return save_checkpoint(dst, module, arch=ckpt.arch, epoch=ckpt.epoch, extra=ckpt.extra, provenance=ckpt.provenance)


# ---- command line ---------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="snowbench train liornet",
        description="Self-supervised LIORNet training on pseudo-labels (no ground truth is read).",
        epilog="example: snowbench train liornet --dataset synthetic-default --epochs 20 --out liornet.pt")
    p.add_argument("--config", help="YAML file with any of the options below (flags override it)")
    p.add_argument("--dataset", help="registered dataset name (e.g. synthetic-default, wads)")
    p.add_argument("--dataset-param", action="append", default=[], metavar="KEY=VALUE",
                   help="dataset constructor parameter (repeatable)")
    p.add_argument("--split", help="named split of the dataset (dataset parameter split=, e.g. wads: train, val)")
    p.add_argument("--scans", type=int, help="use only the first N scans of the dataset")
    p.add_argument("--backbone", choices=("unet", "unetpp"))
    p.add_argument("--base-channels", type=int)
    p.add_argument("--uw", choices=UW_MODES, help="uncertainty weighting: none, last20 (last 20%% of epochs), all")
    p.add_argument("--ds", dest="deep_supervision", action="store_true", default=None, help="deep supervision on")
    p.add_argument("--no-ds", dest="deep_supervision", action="store_false", help="deep supervision off")
    p.add_argument("--epochs", type=int)
    p.add_argument("--crop-width", type=int, help="random crop width in columns (CPU speed)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--crops-per-scan", type=int, help="random crops drawn from each scan per epoch")
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--lambdas", help="five comma-separated ablation weights (intensity,reflectivity,edge,sparsity,threshold)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--no-second-pass-training", dest="second_pass_training", action="store_false", default=None,
                   help="train on first-pass range images only")
    p.add_argument("--pseudo-param", action="append", default=[], metavar="KEY=VALUE",
                   help="pseudo-label constant (see liornet.pseudolabels.PseudoLabelConfig), repeatable")
    p.add_argument("--teacher", help="distil from these LIORNet weights ('shipped': the shipped weights) "
                   "instead of training on the pseudo-label losses")
    p.add_argument("--out", default="liornet.pt", help="checkpoint path (written after every epoch)")
    add_resume_option(p)
    p.add_argument("--stop-after-epochs", type=int, help="run at most N epochs now (continue later with --resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def config_from_args(args) -> tuple[TrainConfig, dict]:
    """Merge ``--config`` YAML and flags into a TrainConfig; returns (cfg, dataset spec)."""
    from snowbench.nn.training import parse_key_values

    data: dict = {}
    if args.config:
        import yaml

        path = Path(args.config)
        if not path.is_file():
            raise ConfigError(f"--config {path}: file not found")
        loaded = yaml.safe_load(path.read_text()) or {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"--config {path}: expected a mapping of options")
        data.update({k.replace("-", "_"): v for k, v in loaded.items()})
    for key in ("backbone", "base_channels", "uw", "deep_supervision", "epochs", "crop_width",
                "batch_size", "crops_per_scan", "lr", "seed", "threads", "second_pass_training", "teacher"):
        v = getattr(args, key)
        if v is not None:
            data[key] = v
    if args.lambdas:
        data["lambdas"] = [float(v) for v in args.lambdas.split(",")]
    pseudo = dict(data.pop("pseudo", {}) or {})
    pseudo.update(parse_key_values(args.pseudo_param, option="--pseudo-param"))
    ds = {"name": args.dataset or data.pop("dataset", None),
          "params": {**(data.pop("dataset_params", {}) or {}), **parse_key_values(args.dataset_param),
                     **({"split": args.split} if args.split else {})},
          "scans": args.scans if args.scans is not None else data.pop("scans", None)}
    data.pop("dataset", None)
    data.pop("scans", None)
    known = set(TrainConfig.__dataclass_fields__)
    inference = sorted(set(data) & {"pp", "pp_range_m", "postprocess"})
    if inference:
        raise ConfigError(f"{inference} set post-processing, an inference option: give it to the filter "
                         "(--set liornet.postprocess=true --set liornet.pp_range_m=71.235), not to training")
    bad = sorted(set(data) - known)
    if bad:
        raise ConfigError(f"unknown LIORNet training option(s) {bad}; known: {sorted(known)}")
    return TrainConfig(**data, pseudo=pseudo), ds


def load_scans(ds: dict) -> list:
    """(scans without labels, dataset): labels and label-bearing meta are stripped on load."""
    import snowbench
    from snowbench.nn.training import strip_labels

    if not ds["name"]:
        raise ConfigError("snowbench train liornet: --dataset is required (e.g. --dataset synthetic-default)")
    dataset = snowbench.create_dataset(ds["name"], **ds["params"])
    n = len(dataset) if ds["scans"] is None else min(int(ds["scans"]), len(dataset))
    return [strip_labels(dataset.load(i)) for i in range(n)], dataset


def train_main(argv: list[str] | None = None) -> int:
    """Entry point of ``snowbench train liornet``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from snowbench.results import check_writable

    try:  # before any training: an unwritable --out must not cost an epoch
        check_writable(args.out, "--out")
    except OSError as exc:
        print(f"snowbench train liornet: error: cannot write there: {exc}", file=sys.stderr)
        return 1
    try:
        cfg, ds = config_from_args(args)
        if cfg.teacher:  # a missing or corrupt teacher is named before the scans are loaded
            teacher_record(cfg.teacher)
        scans, dataset = load_scans(ds)
    except (ValueError, KeyError, TypeError, ImportError, FileNotFoundError) as exc:
        print(f"snowbench train liornet: error: {exc}", file=sys.stderr)
        return 2
    record = {"command": "snowbench train liornet " + " ".join(argv if argv is not None else sys.argv[1:]),
              "dataset": {"name": ds["name"], "params": ds["params"], "scans": len(scans),
                          "repr": repr(dataset), "fingerprint": dataset.fingerprint()}}
    try:
        resume_from = resume_source(args.resume, args.out)
    except FileNotFoundError as exc:
        print(f"snowbench train liornet: error: {exc}", file=sys.stderr)
        return 2
    from snowbench.nn.checkpoint import CheckpointError

    try:
        res = train(scans, cfg, out=args.out, resume=resume_from if resume_from is not None else False,
                    quiet=args.quiet, extra=record,
                    stop_after_epochs=args.stop_after_epochs,
                    provenance=training_provenance(dataset, dataset.scan_ids()[:len(scans)], name=ds["name"],
                                                   distilled=bool(cfg.teacher)))
    except (CheckpointError, ValueError) as exc:
        print(f"snowbench train liornet: error: {exc}", file=sys.stderr)
        return 2
    last = res.history[-1] if res.history else {}
    print(json.dumps({"out": str(args.out), "epochs": len(res.history), "seconds": round(res.seconds, 1),
                      "final_loss": last.get("loss"), "pseudo_label_counts": res.extra.get("pseudo_label_counts")}))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(train_main())
