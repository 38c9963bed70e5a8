"""``snowbench train lisnownet``: self-supervised training of LiSnowNet (no labels are read).

Follows the official ``train.py`` of umautobots/lisnownet: Adam (lr 1e-3), learning rate decayed
by 0.1^(1/epochs) per epoch, loss w1 [beta L_DWT + (1 - beta) L_FFT] + (1 - w1) L_res with
alpha 5.5 (WADS) / 5.0 (CADC), beta 0.5, and per-scan augmentations: random point drop
(keep rate ~ U(0.9, 1)) and random sign flips of x and y. Differences, for this CPU-only setting:

- random crops of ``--crop-width`` columns (circular in azimuth) instead of full 2048-column
  images (the official run trains full images on GPUs, batch 8 for WADS);
- pixel collisions keep the nearest point (the official training keeps a random one);
- ``--max-scans`` caps the number of training scans.

Training scans are *streamed*: an epoch is every scan of ``--dataset`` (any registered dataset:
wads, cadc, kitti, pointfiles, synthetic; its labels are never read) plus
``--synthetic-scans`` scans generated on the fly by the physical generator with domain
randomisation (:func:`randomised_synthetic_scan`: scene layout, snowfall rate, sensor noise,
intensity distribution, sensor profile), new ones every epoch, seeded by (seed, epoch, index).
Scans are read one at a time into a buffer of ``--shuffle-buffer`` scans whose crops are
shuffled together; crops of different sensors (ring counts) never share a batch.

Validation (``--val-dataset``): after every epoch the model, in eval mode, decides every point
of the validation scans with the filter's rule; pooled P/R/F1/IoU are stored in the epoch's
record and in the checkpoint (``extra["validation"]`` names the dataset, split and scan ids).
Validation reads labels but never touches the loss, the optimizer or the RNG streams.

Labels: each scan is stripped of its labels right after loading (:func:`strip_labels`), and the
command asserts that no scan reaching the training loop carries any.

Example::

    snowbench train lisnownet --dataset synthetic-default --epochs 20 --out ckpt.pt
    snowbench train lisnownet --dataset wads --dataset-param root=../shared/data/wads-mini \\
        --epochs 4 --crop-width 512 --out wads.pt
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from snowbench.errors import ConfigError, InputError
from snowbench.resume import add_resume_option, resume_path, resume_source

__all__ = ["TrainConfig", "Validation", "train", "build_parser", "config_from_args", "train_main", "ALPHA_BY_PROFILE", "shipped_provenance"]

# Settings a resumed checkpoint must share with the call that continues it (they shape the
# learning-rate schedule, the batches or the loss); others (threads, validation) may change.
RESUME_KEYS = ("dataset", "epochs", "batch_size", "crop_width", "crops_per_scan", "alpha", "beta", "n_scans",
               "synthetic_scans_per_epoch", "synthetic_sensors", "shuffle_buffer")

# alpha per sensor profile (official logs/wads_alpha=5.5, logs/cadc_alpha=5.0); other sensors 5.5 (unverified).
ALPHA_BY_PROFILE = {"wads64": 5.5, "vlp32c": 5.0}
_ALPHA_FALLBACK = 5.5


def shipped_provenance() -> dict:
    """What ``filters/weights/lisnownet-synthetic.pt`` was trained on, as recorded in it: the
    points of all 24 synthetic-default scans (labels stripped), transitively the label statistics
    of the 12 wads-mini frames the generator was calibrated from, and the recipe choice made
    after the earlier weights had been scored on wads-mini 042231-042234."""
    from snowbench.datasets.synthetic import DEFAULT_SET_FINGERPRINT, DefaultSyntheticDataset

    from snowbench.seen import WADS_MINI_VAL, SeenData, dataset_seen_data, expand_transitive

    direct = SeenData("synthetic-default", tuple(DefaultSyntheticDataset().scan_ids()), "points", "trained",
                      "shipped LiSnowNet weights, self-supervised (labels stripped)", DEFAULT_SET_FINGERPRINT)
    recipe = SeenData("wads", WADS_MINI_VAL, "labels", "selected",
                      "720-step recipe of the shipped weights, replacing a 480-step one after those weights had "
                      "been scored on these frames (whether the scores drove the change is not recorded)")
    return {"seen": [r.to_dict() for r in expand_transitive([direct, recipe], dataset_seen_data)]}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="snowbench train lisnownet",
                                description="Self-supervised training of LiSnowNet (labels of training scans are never read).")
    p.add_argument("--dataset", default=None,
                   help="registry name of a dataset of real (or any) training scans, streamed, labels stripped (e.g. wads, cadc)")
    p.add_argument("--dataset-param", action="append", default=[], metavar="KEY=VALUE",
                   help="dataset parameter, repeatable (e.g. root=../shared/data/wads-mini)")
    p.add_argument("--synthetic-scans", type=int, default=0,
                   help="domain-randomised synthetic scans generated on the fly per epoch (new ones every epoch; default 0)")
    p.add_argument("--synthetic-sensors", default="wads64",
                   help="comma-separated sensor profiles drawn for synthetic scans (default wads64; e.g. wads64,vlp32c)")
    p.add_argument("--shuffle-buffer", type=int, default=32,
                   help="scans read ahead whose crops are shuffled together (default 32)")
    p.add_argument("--val-dataset", default=None, help="labelled dataset for the per-epoch validation figure")
    p.add_argument("--val-param", action="append", default=[], metavar="KEY=VALUE", help="validation dataset parameter, repeatable")
    p.add_argument("--val-split", default="val", help="name recorded for the validation scans (default val)")
    p.add_argument("--val-taus", default="",
                   help="extra comma-separated tau values also scored on the validation scans (insight only)")
    p.add_argument("--split", default=None, help="named split of the dataset (dataset parameter split=, e.g. wads: train, val)")
    p.add_argument("--epochs", type=int, default=20, help="number of epochs (default 20, official)")
    p.add_argument("--out", required=True, help="checkpoint written after every epoch (resumable)")
    p.add_argument("--export", default=None, help="also write a weights-only checkpoint here at the end (to ship)")
    p.add_argument("--export-best", default=None, metavar="VAL_METRIC",
                   help="with --export and --val-dataset: export the epoch with the highest validation figure "
                        "(e.g. val_f1, val_recall) instead of the last epoch")
    p.add_argument("--select-min-precision", type=float, default=None, metavar="P",
                   help="per epoch, also pick the tau (default and --val-taus) with the highest validation recall "
                        "at precision >= P (figures val_sel_*); an exported epoch then carries that tau "
                        "(tau_by_profile), used by the filter when tau=None")
    p.add_argument("--batch-size", type=int, default=8, help="images per step (default 8, official WADS)")
    p.add_argument("--crop-width", type=int, default=512,
                   help="random azimuth crop in columns, a multiple of 64; 0 = full width (default 512)")
    p.add_argument("--crops-per-scan", type=int, default=1,
                   help="random crops taken from each scan per epoch (default 1; more steps for small datasets)")
    p.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    add_resume_option(p)
    p.add_argument("--max-scans", type=int, default=None, help="use at most this many scans of --dataset")
    p.add_argument("--lr", type=float, default=1e-3, help="initial learning rate (default 1e-3, official)")
    p.add_argument("--alpha", type=float, default=None,
                   help="loss alpha; default per batch from its sensor: 5.5 wads64, 5.0 vlp32c, else 5.5 (unverified)")
    p.add_argument("--beta", type=float, default=0.5, help="weight of L_DWT vs L_FFT (default 0.5, official)")
    p.add_argument("--min-keep", type=float, default=0.9, help="point-drop augmentation: lowest keep rate (default 0.9)")
    p.add_argument("--no-augment", action="store_true", help="disable point drop and sign flips")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--c0", type=int, default=8, help="base channel count (default 8, the published model)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _fail(msg: str) -> int:
    print(f"snowbench train lisnownet: error: {msg}", file=sys.stderr)
    return 2


# Domain randomisation of the synthetic generator (ranges around its wads-like constants;
# chosen by hand to span plausible sensors and weather, not tuned on any labels).
SYNTH_RANDOMISATION = {
    "snowfall_mmh": ("log-uniform", 0.2, 5.0),
    "intensity_gain_factor": ("log-uniform", 0.5, 2.0),
    "intensity_noise_rel": ("uniform", 0.05, 0.25),
    "intensity_noise_abs": ("uniform", 0.1, 0.8),
    "range_noise_m": ("uniform", 0.005, 0.04),
    "rho_particle": ("uniform", 0.10, 0.30),
    "p_threshold_factor": ("log-uniform", 0.5, 2.0),
    "scene": "street layout drawn from the scan seed (synth_scene.make_street_scene)",
}


def _draw(rng: np.random.Generator, spec) -> float:
    kind, lo, hi = spec
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if kind == "log-uniform" else float(rng.uniform(lo, hi))


def randomised_synthetic_scan(seed: int, sensors: tuple[str, ...]):
    """One domain-randomised synthetic scan (de-duplicated, labels stripped) from ``seed`` alone."""
    from dataclasses import replace

    from snowbench.datasets.synthetic import SynthConfig, generate_scan

    from snowbench.nn.training import strip_labels
    from snowbench.sensors import get_profile

    rng = np.random.default_rng([int(seed), 7])
    sensor = sensors[int(rng.integers(len(sensors)))]
    base = SynthConfig()
    r = {k: _draw(rng, v) for k, v in SYNTH_RANDOMISATION.items() if isinstance(v, tuple)}
    cfg = replace(base, name="wads-like-randomised", intensity_gain=base.intensity_gain * r["intensity_gain_factor"],
                  intensity_noise_rel=r["intensity_noise_rel"], intensity_noise_abs=r["intensity_noise_abs"],
                  range_noise_m=r["range_noise_m"], rho_particle=r["rho_particle"],
                  p_threshold=base.p_threshold * r["p_threshold_factor"])
    scan = generate_scan(int(seed) & (2**62 - 1), r["snowfall_mmh"], get_profile(sensor), dedup=True, config=cfg,
                         source_id=f"synthetic-randomised/{sensor}/{int(seed)}")
    return strip_labels(scan)


def _validation_pass(model, scans, taus, device) -> dict:
    """Pooled point-wise P/R/F1/IoU of the model on labelled scans (eval mode, no gradients)."""
    import tempfile

    from snowbench.filters.lisnownet.filter import LiSnowNet, default_tau, snow_rule

    from snowbench import metrics as M
    from snowbench.nn.checkpoint import save_checkpoint
    from snowbench.nn.trainer import validation_figures

    was_training = model.training
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "val.pt"
        save_checkpoint(path, model, arch=model.arch())
        f = LiSnowNet(weights=str(path), device=str(device))
        counts = {t: [] for t in ("default", *taus)}
        for s in scans:
            mask, score = f.predict_with_score(s)
            counts["default"].append(M.confusion_counts(mask, s.label))
            for t in taus:
                m = snow_rule(score, s.xyz[:, 2], s.intensity_as("unit"), s.range, tau=t)
                counts[t].append(M.confusion_counts(m, s.label))
    model.train(was_training)
    out = {}
    for t, c in counts.items():
        out.update(validation_figures(c, "val" if t == "default" else f"val_tau{t:g}"))
    out["val_tau"] = default_tau(scans[0].profile) if scans else None
    return out


def _select_tau(rec: dict, taus: tuple[float, ...], min_precision: float) -> dict:
    """The tau (default or one of ``taus``) with the highest validation recall at precision >= ``min_precision``.

    Ties go to the larger tau. Returns ``val_sel_*`` figures (``val_sel_tau`` None when no tau
    reaches the precision).
    """
    cands = [(rec["val_tau"], "val")] + [(t, f"val_tau{t:g}") for t in taus]
    ok = [(rec[f"{k}_recall"], t, k) for t, k in cands if rec[f"{k}_precision"] >= min_precision]
    if not ok:
        return {"val_sel_tau": None, "val_sel_precision": float("nan"), "val_sel_recall": float("nan"),
                "val_sel_f1": float("nan"), "val_sel_iou": float("nan")}
    _, t, k = max(ok)
    return {"val_sel_tau": t, **{f"val_sel_{m}": rec[f"{k}_{m}"] for m in ("precision", "recall", "f1", "iou")}}


@dataclass
class TrainConfig:
    """Hyperparameters of one LiSnowNet training run, stored unchanged (``to_dict``) in the checkpoint.

    Defaults are the official ``train.py`` values where it has one (epochs 20, batch 8 for
    WADS, lr 1e-3, beta 0.5) and this CPU setting's choices otherwise (crops, buffer, synthetic
    mix). ``alpha=None`` takes it per batch from the sensor (:data:`ALPHA_BY_PROFILE`).
    ``synthetic_scans`` domain-randomised scans (``synthetic_sensors``) are generated on the fly
    per epoch, seeded by (seed, epoch, index).
    """

    epochs: int = 20
    batch_size: int = 8
    crop_width: int = 512  # columns, a multiple of 64 (wavelet levels of the loss); 0 = full width
    crops_per_scan: int = 1
    shuffle_buffer: int = 32  # scans read ahead whose crops are shuffled together
    synthetic_scans: int = 0
    synthetic_sensors: tuple = ("wads64",)
    seed: int = 0
    lr: float = 1e-3
    alpha: float | None = None
    beta: float = 0.5
    min_keep: float = 0.9  # point-drop augmentation: lowest keep rate
    augment: bool = True  # point drop and sign flips
    c0: int = 8  # base channel count of the published model
    threads: int | None = None  # torch CPU threads (None: torch's choice)
    device: str = "cpu"

    def __post_init__(self) -> None:
        self._check_counts()
        self._check_rates()
        self._check_sensors()

    def _number(self, name: str, kind=int):
        value = getattr(self, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and value != int(value)):
            raise ConfigError(f"{name} must be {'an integer' if kind is int else 'a number'}, got {value!r}")
        return kind(value)

    def _check_counts(self) -> None:
        for name, low in (("epochs", 1), ("batch_size", 1), ("crops_per_scan", 1), ("shuffle_buffer", 1),
                          ("synthetic_scans", 0), ("c0", 1), ("seed", 0), ("crop_width", 0)):
            if self._number(name) < low:
                raise ConfigError(f"{name} must be >= {low}, got {getattr(self, name)}")
        if self.threads is not None and self._number("threads") < 1:
            raise ConfigError(f"threads must be >= 1 (or None: torch's choice), got {self.threads}")

    def _check_rates(self) -> None:
        if not self._number("lr", float) > 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        if not 0.0 <= self._number("beta", float) <= 1.0:
            raise ConfigError(f"beta must be in [0, 1] (weight of L_DWT against L_FFT), got {self.beta}")
        if self.alpha is not None and not self._number("alpha", float) > 0:
            raise ConfigError(f"alpha must be > 0 (or None: per sensor), got {self.alpha}")
        if not (str(self.device) == "cpu" or str(self.device).startswith("cuda")):
            raise ConfigError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")
        if int(self.crop_width) % 64:
            raise ConfigError(f"crop_width must be 0 or a multiple of 64 (wavelet levels of the loss), got {self.crop_width}")
        if not 0.0 < self._number("min_keep", float) <= 1.0:
            raise ConfigError(f"min_keep must be in (0, 1], got {self.min_keep}")

    def _check_sensors(self) -> None:
        from snowbench.sensors import PROFILES

        if isinstance(self.synthetic_sensors, str):
            self.synthetic_sensors = tuple(x.strip() for x in self.synthetic_sensors.split(",") if x.strip())
        self.synthetic_sensors = tuple(self.synthetic_sensors)
        unknown = [x for x in self.synthetic_sensors if x not in PROFILES]
        if unknown or not self.synthetic_sensors:
            raise ConfigError(f"synthetic_sensors: unknown sensor {unknown[0] if unknown else '(none)'!r}; "
                             f"known: {', '.join(PROFILES)}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["synthetic_sensors"] = list(self.synthetic_sensors)
        return d

    def alpha_of(self, profile_name: str) -> float:
        """The loss alpha for a batch of ``profile_name`` scans."""
        return self.alpha if self.alpha is not None else ALPHA_BY_PROFILE.get(profile_name, _ALPHA_FALLBACK)


class _FirstScans:
    """The first ``n`` scans of a dataset, for ``--max-scans`` (same fingerprint and ids)."""

    def __init__(self, dataset, n: int):
        self.dataset, self.n = dataset, int(n)
        self.card = getattr(dataset, "card", None)

    def __len__(self) -> int:
        return self.n

    def load(self, i: int):
        if not 0 <= i < self.n:
            raise IndexError(i)
        return self.dataset.load(i)

    def scan_ids(self) -> list:
        return list(self.dataset.scan_ids())[:self.n]

    def fingerprint(self):
        return self.dataset.fingerprint()


def _scan_source(scans):
    """(load, n, ids, fingerprint) of a dataset (:func:`snowbench.seen.is_dataset`) or a sequence of Scans."""
    from snowbench.seen import is_dataset

    if scans is None:
        return None, 0, [], ""
    if is_dataset(scans):
        fp = str(scans.fingerprint()) if hasattr(scans, "fingerprint") else ""
        return scans.load, len(scans), list(scans.scan_ids()), fp
    seq = list(scans)
    return seq.__getitem__, len(seq), [str(s.source_id) for s in seq], ""


@dataclass
class _Plan:
    """What :func:`train` has checked before any training: the scan sources and their records."""

    load: object
    n: int
    real_ids: list
    fingerprint: str
    name: str | None
    sensors: tuple
    profiles: list
    val_list: list
    val_info: dict | None
    val_taus: tuple


def _check_runtime(cfg: TrainConfig) -> None:
    """Device available; torch threads set."""
    import torch

    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {cfg.device!r}: CUDA is not available here (torch {torch.__version__}); use device='cpu'")
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))


def _check_export_best(export_best, export, val_scans, val_taus, select_min_precision) -> None:
    if not export_best:
        return
    keys = ("val", *(f"val_tau{t:g}" for t in val_taus), *(("val_sel",) if select_min_precision is not None else ()))
    known = [f"{key}_{m}" for key in keys for m in ("precision", "recall", "f1", "iou")]
    if not (export and val_scans is not None):
        raise ConfigError("export_best needs export and validation scans")
    if export_best not in known:
        raise ConfigError(f"export_best {export_best!r}: not a validation figure; known: {', '.join(known)}")


def _training_profiles(load, n: int, name: str | None, cfg: TrainConfig) -> list:
    """Sensor profiles of the training scans (the first real scan's, the synthetic ones), checked."""
    from snowbench.nn.training import strip_labels
    from snowbench.sensors import get_profile

    profiles = []
    if n:
        try:
            first = strip_labels(load(0))
        except (OSError, ValueError) as exc:
            raise InputError(f"training scans{f' of {name!r}' if name else ''}: {exc}") from exc
        if first.intensity is None or first.profile is None:
            raise InputError(f"LiSnowNet needs intensity and a sensor profile; scan {first.source_id!r} lacks one")
        profiles.append(first.profile)
    profiles += [get_profile(x) for x in cfg.synthetic_sensors] if cfg.synthetic_scans else []
    for prof in profiles:
        if prof.n_rings % 16:
            raise ConfigError(f"sensor {prof.name!r} has {prof.n_rings} rings; the network needs a multiple of 16")
        crop = cfg.crop_width or prof.range_image_width
        if crop > prof.range_image_width or prof.range_image_width % 64:
            raise ConfigError(f"crop_width {crop} does not fit the {prof.range_image_width}-column range image of {prof.name!r}")
    return profiles


def _load_validation(val_scans, val_name, val_split, val_params, export_best, select_min_precision):
    """(labelled validation Scans, their record) or ([], None) without ``val_scans``."""
    if val_scans is None:
        return [], None
    what = f"validation scans{f' of {val_name!r}' if val_name else ''}"
    try:
        vload, vn, vids, vfp = _scan_source(val_scans)
        val_list = [vload(i) for i in range(vn)]
    except (OSError, ValueError) as exc:
        raise InputError(f"{what}: {exc}") from exc
    if not val_list or any(s.label is None for s in val_list):
        raise InputError(f"{what}: needs labelled scans, and some (or all) have no labels")
    used = (["per-epoch figure", "never the loss"] + (["selects the exported epoch (--export-best)"] if export_best else [])
            + (["calibrates tau (--select-min-precision)"] if select_min_precision is not None else []))
    return val_list, {"dataset": val_name, "split": val_split, "params": {k: str(v) for k, v in (val_params or {}).items()},
                      "scan_ids": vids, "fingerprint": vfp, "protocol": "points (every point, label 110 = snow)",
                      "used_for": "; ".join(used)}


def _plan(scans, cfg: TrainConfig, *, val_scans, val_split, val_taus, select_min_precision, export, export_best,
          name, val_name, val_params, provenance, writes: bool) -> _Plan:
    """Every check of :func:`train` that needs no model: sources, options, sensors, validation scans."""
    from snowbench.seen import is_dataset, require_source_provenance

    _check_runtime(cfg)
    load, n, real_ids, fingerprint = _scan_source(scans)
    name = name or getattr(getattr(scans, "card", None), "name", None)
    require_source_provenance(scans, provenance, writes=writes)
    if val_scans is not None:
        if not is_dataset(val_scans):
            raise ConfigError("val_scans must be a dataset (len, load(i), scan_ids()): its scan ids are recorded as the "
                             "scans that validated or selected the weights")
        val_name = val_name or getattr(getattr(val_scans, "card", None), "name", None)
    if n == 0 and cfg.synthetic_scans == 0:
        raise InputError("no training scans: give a dataset and/or synthetic scans")
    val_taus = tuple(float(t) for t in val_taus)
    _check_export_best(export_best, export, val_scans, val_taus, select_min_precision)
    profiles = _training_profiles(load, n, name, cfg)
    val_list, val_info = _load_validation(val_scans, val_name, val_split, val_params, export_best, select_min_precision)
    return _Plan(load, n, real_ids, fingerprint, name, tuple(cfg.synthetic_sensors), profiles, val_list, val_info, val_taus)


def _seen_records(plan: _Plan, val_split, export_best, select_min_precision) -> list:
    """The ``seen`` records of this run: training scans (points) and validation scans (labels) by role."""
    seen = []
    if plan.n:
        seen.append({"dataset": plan.name, "scan_ids": plan.real_ids[:1000], "read": "points", "role": "trained",
                     "what": "self-supervised training scans, labels stripped", "fingerprint": plan.fingerprint})
    if plan.val_info is None:
        return seen
    roles = [("validated", f"per-epoch validation P/R on split {val_split!r}")]
    if export_best:
        roles.append(("selected", f"exported epoch = best {export_best} on split {val_split!r}"))
    if select_min_precision is not None:
        roles.append(("calibrated", f"tau with the best validation recall at precision >= {select_min_precision:g}"))
    return seen + [{"dataset": plan.val_info["dataset"], "scan_ids": plan.val_info["scan_ids"], "read": "labels",
                    "role": role, "what": what, "fingerprint": plan.val_info["fingerprint"]} for role, what in roles]


def _run_provenance(provenance, scans, plan: _Plan, seen: list) -> dict:
    """``provenance`` (default: the training dataset's record) plus the validation roles."""
    from snowbench.nn.trainer import add_seen
    from snowbench.seen import is_dataset, provenance_of

    if provenance is None:
        provenance = {"seen": []}
        if plan.n and is_dataset(scans):
            provenance = provenance_of(scans, plan.real_ids, read="points", role="trained", name=plan.name,
                                       what="LiSnowNet weights, self-supervised (labels stripped)")
    return add_seen(provenance, [r for r in seen if r["role"] != "trained"])


def _extra_record(cfg: TrainConfig, plan: _Plan, seen: list, params, command) -> dict:
    """The record stored in every checkpoint (settings compared on resume: :data:`RESUME_KEYS`)."""
    import torch

    synth = bool(cfg.synthetic_scans)
    alphas = sorted({(prof.name, cfg.alpha_of(prof.name)) for prof in plan.profiles})
    return {"dataset": plan.name, "dataset_params": {k: str(v) for k, v in (params or {}).items()}, "n_scans": plan.n,
            "dataset_fingerprint": plan.fingerprint, "scan_ids": plan.real_ids[:1000],
            "synthetic_scans_per_epoch": cfg.synthetic_scans, "synthetic_sensors": list(plan.sensors) if synth else [],
            "synthetic_randomisation": {k: list(v) if isinstance(v, tuple) else v for k, v in SYNTH_RANDOMISATION.items()}
            if synth else None,
            "scans_per_epoch": plan.n + cfg.synthetic_scans, "shuffle_buffer": cfg.shuffle_buffer,
            "epochs": cfg.epochs, "batch_size": cfg.batch_size,
            "crop_width": cfg.crop_width, "crops_per_scan": cfg.crops_per_scan,
            "alpha": alphas[0][1] if len(alphas) == 1 else dict(alphas),
            "beta": cfg.beta, "lr": cfg.lr, "min_keep": cfg.min_keep,
            "augment": cfg.augment, "sensor": plan.profiles[0].name, "command": command,
            "torch_threads": torch.get_num_threads(), "labels_read": False, "validation": plan.val_info,
            "provenance": {"seen": seen}, "train_config": cfg.to_dict()}


class _Batches:
    """``batches(epoch, rng)`` of :func:`~snowbench.nn.training.run_epochs`: scans streamed through a
    shuffle buffer, augmented, random crops bucketed by sensor into batches."""

    def __init__(self, cfg: TrainConfig, plan: _Plan, device) -> None:
        self.cfg, self.plan, self.device = cfg, plan, device
        self.per_epoch = plan.n + cfg.synthetic_scans

    def load_item(self, epoch: int, item: int):
        from snowbench.nn.training import derive_seed, strip_labels

        if item < self.plan.n:
            return strip_labels(self.plan.load(item))  # labels dropped the moment a scan is read
        return randomised_synthetic_scan(derive_seed(self.cfg.seed, epoch, item - self.plan.n), self.plan.sensors)

    def images(self, epoch: int, chunk, rng) -> tuple[list, list]:
        """(2, H, W) float32 range images and sensor names of one buffer of scans."""
        import torch
        from snowbench.filters.lisnownet.filter import FEATURE_CHANNELS

        from snowbench.nn.rangeimage import scan_to_range_image
        from snowbench.nn.training import random_point_drop, random_sign_flip

        images, names = [], []
        for item in chunk:
            s = self.load_item(epoch, int(item))
            assert s.label is None, "labels reached the training loop"
            if self.cfg.augment:
                s = random_sign_flip(random_point_drop(s, rng, self.cfg.min_keep), rng)
            images.append(torch.from_numpy(scan_to_range_image(s, FEATURE_CHANNELS)[0]))  # (2, H, W) float32
            names.append(s.profile.name)
        return images, names

    def __call__(self, epoch: int, rng: np.random.Generator):
        from snowbench.nn.training import collate_range_images, random_crop_width

        cfg, per_epoch = self.cfg, self.per_epoch
        items = rng.permutation(per_epoch) if per_epoch > cfg.shuffle_buffer else np.arange(per_epoch)
        buckets: dict[str, list] = {}
        for c0 in range(0, per_epoch, cfg.shuffle_buffer):
            chunk = items[c0:c0 + cfg.shuffle_buffer]
            images, names = self.images(epoch, chunk, rng)
            for i in rng.permutation(len(chunk) * cfg.crops_per_scan) % len(chunk):
                img = images[int(i)]
                bucket = buckets.setdefault(names[int(i)], [])
                bucket.append(random_crop_width(img, cfg.crop_width or img.shape[-1], rng))
                if len(bucket) == cfg.batch_size:
                    yield names[int(i)], collate_range_images(bucket).to(self.device)  # (B, 2, H, crop)
                    bucket.clear()
        for bname, bucket in buckets.items():
            if bucket:
                yield bname, collate_range_images(bucket).to(self.device)


class _EpochEnd:
    """``on_epoch_end`` of :func:`~snowbench.nn.training.run_epochs`: validation figures, and the
    weights-only export of each epoch that beats the best ``export_best`` figure so far."""

    def __init__(self, model, plan: _Plan, *, history, export, export_best, select_min_precision, val_split,
                 save_kwargs: dict, per_epoch: int) -> None:
        from snowbench.nn.trainer import BestEpoch

        self.model, self.plan, self.export, self.export_best = model, plan, export, export_best
        self.select_min_precision, self.val_split = select_min_precision, val_split
        self.save_kwargs, self.per_epoch = save_kwargs, per_epoch
        self.best = BestEpoch(export_best, history) if export_best else None
        self.done = list(history)  # records of finished epochs, for the exported file

    def __call__(self, epoch: int, record: dict) -> dict:
        rec = {"scans_seen": epoch * self.per_epoch}
        if self.plan.val_list:
            rec.update(_validation_pass(self.model, self.plan.val_list, self.plan.val_taus, self.save_kwargs["device"]))
            if self.select_min_precision is not None:
                rec.update(_select_tau(rec, self.plan.val_taus, self.select_min_precision))
        self.done.append({**record, **rec})
        if self.best is not None and self.best.offer(rec[self.export_best]):  # the earliest epoch wins a tie
            self._export(epoch, rec)
        return rec

    def _export(self, epoch: int, rec: dict) -> None:
        from snowbench.nn.checkpoint import save_checkpoint

        kw = self.save_kwargs
        tau_sel = {self.plan.val_list[0].profile.name: rec["val_sel_tau"]} if rec.get("val_sel_tau") is not None else {}
        save_checkpoint(self.export, self.model, arch=kw["arch"], epoch=epoch, provenance=kw["provenance"],
                        extra={**kw["extra"], "seed": kw["seed"], "history": list(self.done), "tau_by_profile": tau_sel,
                               "selected_on": {"split": self.val_split, "metric": self.export_best,
                                               "value": rec[self.export_best], "epoch": epoch}})


def _export_last(res_extra: dict, *, model, arch, cfg, history, seconds, provenance, export, best) -> None:
    """The weights-only export of the last epoch, unless an ``export_best`` epoch was exported."""
    from snowbench.nn.checkpoint import save_checkpoint

    if best is not None and best.value is None:
        print(f"lisnownet: no epoch had a defined {best.metric}; the export gets the last epoch", file=sys.stderr)
    if export and (best is None or best.value is None):
        save_checkpoint(export, model, arch=arch, epoch=cfg.epochs,
                        extra={**res_extra, "seed": cfg.seed, "history": history, "seconds_this_run": round(seconds, 1)},
                        provenance=provenance)


@dataclass
class Validation:
    """Labelled scans scored after every epoch (never the loss) and what their figures decide.

    ``scans``: a dataset (its scan ids are recorded as the scans that validated or selected the
    weights); ``name``/``params``/``split`` name it in the record; each tau of ``taus`` is also
    scored (``val_tau<t>_*``); ``select_min_precision``: per epoch, also pick the tau with the
    highest validation recall at that precision (``val_sel_*``).
    """

    scans: object
    split: str = "val"
    taus: tuple = ()
    select_min_precision: float | None = None
    name: str | None = None
    params: dict | None = None


#: :func:`train`'s keywords of earlier versions, each a field of :class:`Validation`.
VALIDATION_KEYWORDS = {"val_scans": "scans", "val_split": "split", "val_taus": "taus",
                       "select_min_precision": "select_min_precision", "val_name": "name", "val_params": "params"}


def _validation_of(validation: Validation | None, keywords: dict) -> Validation | None:
    """``validation``, or the one the :data:`VALIDATION_KEYWORDS` keywords describe (None without ``val_scans``)."""
    unknown = sorted(set(keywords) - set(VALIDATION_KEYWORDS))
    if unknown:
        raise TypeError(f"train() got an unexpected keyword argument {unknown[0]!r}")
    if keywords and validation is not None:
        raise TypeError("train(): give validation= or the val_* keywords, not both")
    if validation is not None or keywords.get("val_scans") is None:
        return validation
    return Validation(**{VALIDATION_KEYWORDS[k]: v for k, v in keywords.items()})


def train(scans=None, cfg: TrainConfig | None = None, *, out=None, resume=False, export=None,
          export_best: str | None = None, validation: Validation | None = None, name: str | None = None,
          params: dict | None = None, provenance: dict | None = None, command: str | None = None,
          quiet: bool = True, desc: str = "lisnownet", **val_keywords):
    """Train LiSnowNet self-supervised on ``scans`` (labels stripped) plus ``cfg.synthetic_scans``
    on-the-fly synthetic scans per epoch; the function behind ``snowbench train lisnownet``.

    ``scans``: a dataset (``len`` and ``load(i)``, streamed one scan at a time; its
    ``scan_ids()``/``fingerprint()`` are recorded) or a sequence of Scans, or None for synthetic
    scans only; ``name``/``params`` name it in the record. ``out``: checkpoint written after every
    epoch (atomic). ``resume``: False, True (continue from ``out`` when it exists) or a checkpoint
    path (continue from it; it is copied to ``out``, which training goes on writing); a checkpoint
    whose :data:`RESUME_KEYS` settings differ is refused. ``validation`` (:class:`Validation`):
    pooled P/R/F1/IoU per epoch with the filter's rule; never the loss (the keywords of earlier
    versions, ``val_scans=``, ``val_split=``, ... :data:`VALIDATION_KEYWORDS`, still work).
    ``export``: weights-only file written at
    the end, or, with ``export_best`` (a validation figure, e.g. ``val_f1``), the best epoch.
    ``provenance`` defaults to the training scans' record (:func:`snowbench.seen.provenance_of`
    for a dataset); validation roles are added. Returns a :class:`snowbench.nn.training.TrainResult`.

    A list of Scans does not say which dataset scans they are: with it, a call that writes a
    checkpoint (``out``/``export``) needs ``provenance``; validation scans must be a dataset.

    Raises ValueError (bad data or option, one line), FileNotFoundError (a ``resume`` path that
    is not a file), CheckpointError (an unusable ``resume`` checkpoint), FloatingPointError (a
    NaN loss).
    """
    from snowbench.filters.lisnownet.losses import lisnownet_loss
    from snowbench.filters.lisnownet.networks import LiSnowNetModel

    from snowbench.nn.trainer import as_path, resume_into
    from snowbench.nn.training import TrainResult, make_adam, make_exponential_decay, run_epochs, seed_everything

    cfg = cfg or TrainConfig()
    t_start = time.perf_counter()
    v = _validation_of(validation, val_keywords) or Validation(None)
    val_scans, val_split, val_taus, select_min_precision = v.scans, v.split, v.taus, v.select_min_precision
    val_name, val_params = v.name, v.params
    resume_from = resume_path(resume, out)  # a missing checkpoint is named before any work
    plan = _plan(scans, cfg, val_scans=val_scans, val_split=val_split, val_taus=val_taus,
                 select_min_precision=select_min_precision, export=export, export_best=export_best, name=name,
                 val_name=val_name, val_params=val_params, provenance=provenance, writes=out is not None or export is not None)
    seed_everything(cfg.seed)
    model = LiSnowNetModel(c0=cfg.c0).to(cfg.device)
    optimizer = make_adam(model, lr=cfg.lr)
    scheduler = make_exponential_decay(optimizer, cfg.epochs)
    arch = model.arch()
    seen = _seen_records(plan, val_split, export_best, select_min_precision)
    provenance = _run_provenance(provenance, scans, plan, seen)
    extra = _extra_record(cfg, plan, seen, params, command)
    start, history, _ = resume_into(resume_from, out, model=model, optimizer=optimizer, scheduler=scheduler, arch=arch,
                                    settings=extra, keys=RESUME_KEYS)
    if resume_from is not None and start >= cfg.epochs and not quiet:
        print(f"{resume_from}: already trained for {start} epoch(s); nothing to do")
    batches = _Batches(cfg, plan, cfg.device)
    n_batches = (batches.per_epoch * cfg.crops_per_scan + cfg.batch_size - 1) // cfg.batch_size

    def step(batch):
        bname, x = batch
        valid, y = model(x)
        return lisnownet_loss(x, y, valid, alpha=cfg.alpha_of(bname), beta=cfg.beta)

    end = _EpochEnd(model, plan, history=history, export=export, export_best=export_best,
                    select_min_precision=select_min_precision, val_split=val_split, per_epoch=batches.per_epoch,
                    save_kwargs={"arch": arch, "provenance": provenance, "extra": extra, "seed": cfg.seed, "device": cfg.device})
    history = run_epochs(model=model, optimizer=optimizer, scheduler=scheduler, epochs=cfg.epochs, batches=batches,
                         step=step, seed=cfg.seed, n_batches=n_batches, start_epoch=start, history=history,
                         checkpoint_path=out, arch=arch, extra=extra, quiet=quiet, desc=desc,
                         on_epoch_end=end, provenance=provenance)
    seconds = time.perf_counter() - t_start
    _export_last(extra, model=model, arch=arch, cfg=cfg, history=history, seconds=seconds, provenance=provenance,
                 export=export, best=end.best)
    model.eval()
    return TrainResult(model=model, history=history, extra=extra, seconds=seconds, out=as_path(out), export=as_path(export))


def config_from_args(args) -> TrainConfig:
    """The :class:`TrainConfig` of parsed ``snowbench train lisnownet`` flags."""
    return TrainConfig(epochs=args.epochs, batch_size=args.batch_size, crop_width=args.crop_width,
                       crops_per_scan=args.crops_per_scan, shuffle_buffer=args.shuffle_buffer,
                       synthetic_scans=args.synthetic_scans, synthetic_sensors=args.synthetic_sensors, seed=args.seed,
                       lr=args.lr, alpha=args.alpha, beta=args.beta, min_keep=args.min_keep, augment=not args.no_augment,
                       c0=args.c0, threads=args.threads, device=args.device)


def _as_flags(message: str) -> str:
    """A :func:`train` / :class:`TrainConfig` message with its leading option named as the flag."""
    head, _, rest = message.partition(" ")
    flags = set(TrainConfig.__dataclass_fields__) | {"export_best", "resume"}
    word = head.rstrip(":")
    return f"--{word.replace('_', '-')}{head[len(word):]} {rest}" if word in flags else message


class _UsageError(Exception):
    """A one-line message of ``snowbench train lisnownet`` (exit 2)."""


def _check_args(args) -> tuple[float, ...]:
    """Flag combinations and output paths, before any data is read; returns the ``--val-taus``."""
    from snowbench.results import check_writable

    if args.export_best and not (args.export and args.val_dataset):
        raise _UsageError("--export-best needs --export and --val-dataset")
    if args.dataset is None and args.synthetic_scans == 0:
        raise _UsageError("no training scans: give --dataset NAME and/or --synthetic-scans N")
    try:
        val_taus = tuple(float(t) for t in args.val_taus.split(",") if t.strip())
    except ValueError:
        raise _UsageError(f"--val-taus must be comma-separated numbers, got {args.val_taus!r}") from None
    try:  # before any training: an unwritable --out must not cost an epoch
        check_writable(args.out, "--out")
        if args.export:
            check_writable(args.export, "--export")
    except OSError as exc:
        raise _UsageError(f"cannot write there: {exc}") from None
    return val_taus


def _training_source(args) -> tuple[object, dict, list]:
    """(dataset or its first ``--max-scans`` scans, its parameters, scan ids) of ``--dataset``."""
    import snowbench
    from snowbench.nn.training import parse_key_values

    if args.dataset is None:
        return None, {}, []
    try:
        params = parse_key_values(args.dataset_param)
        if args.split:
            params["split"] = args.split
        ds = snowbench.create_dataset(args.dataset, **params)
        n = len(ds) if args.max_scans is None else min(len(ds), args.max_scans)
        if n < 1:
            raise _UsageError(f"dataset {args.dataset!r} has no scans")
        source = ds if n == len(ds) else _FirstScans(ds, n)
        return source, params, list(source.scan_ids())
    except (ValueError, KeyError, TypeError, ImportError, OSError) as exc:
        raise _UsageError(f"dataset {args.dataset!r}: {exc}") from None


def _same_source(a: dict, b: dict) -> bool:
    """Scan ids name the same scan when two datasets' parameters differ only in which scans they select."""
    sel = ("frames", "sequences", "split", "subset")
    return {k: v for k, v in a.items() if k not in sel} == {k: v for k, v in b.items() if k not in sel}


def _validation_source(args, params: dict, real_ids: list) -> tuple[object, dict]:
    """(dataset, parameters) of ``--val-dataset``, refused when it shares a scan with the training scans."""
    import snowbench
    from snowbench.nn.training import parse_key_values

    if args.val_dataset is None:
        return None, {}
    try:
        vparams = parse_key_values(args.val_param, option="--val-param")
        val_ds = snowbench.create_dataset(args.val_dataset, **vparams)
    except (ValueError, KeyError, TypeError, ImportError, OSError) as exc:
        raise _UsageError(f"validation dataset {args.val_dataset!r}: {exc}") from None
    overlap = (sorted(set(val_ds.scan_ids()) & set(real_ids))
               if real_ids and args.dataset == args.val_dataset and _same_source(params, vparams) else [])
    if overlap:
        raise _UsageError(f"validation scan {overlap[0]!r} is also a training scan; keep the validation split out of --dataset")
    return val_ds, vparams


def _print_summary(args, res) -> None:
    if res.history:
        h = res.history[-1]
        val = f"; val P {h['val_precision']:.3f} R {h['val_recall']:.3f}" if "val_precision" in h else ""
        print(f"lisnownet: {len(res.history)} epoch(s) of {res.extra['scans_per_epoch']} scan(s) "
              f"({res.extra['n_scans']} from {args.dataset}, {args.synthetic_scans} synthetic); last epoch loss "
              f"{h['loss']:.5f}{val}; {res.seconds:.1f} s; checkpoint {args.out}")


def train_main(argv: list[str] | None = None) -> int:
    """Entry point of ``snowbench train lisnownet``; returns a process exit code."""
    from snowbench.nn.checkpoint import CheckpointError

    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ValueError as exc:
        return _fail(_as_flags(str(exc)))
    try:
        val_taus = _check_args(args)
        source, params, real_ids = _training_source(args)
        val_ds, vparams = _validation_source(args, params, real_ids if source is not None else [])
        resume_from = resume_source(args.resume, args.out)
    except _UsageError as exc:
        return _fail(str(exc))
    except FileNotFoundError as exc:
        return _fail(str(exc))
    command = "snowbench train lisnownet " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    try:
        validation = None if val_ds is None else Validation(val_ds, split=args.val_split, taus=val_taus,
                                                            select_min_precision=args.select_min_precision,
                                                            name=args.val_dataset, params=vparams)
        res = train(source, cfg, out=args.out, resume=resume_from if resume_from is not None else False,
                    export=args.export, export_best=args.export_best, validation=validation,
                    name=args.dataset, params=params, command=command, quiet=args.quiet)
    except CheckpointError as exc:
        return _fail(str(exc))
    except (ValueError, KeyError, TypeError, OSError) as exc:
        return _fail(_as_flags(str(exc)))
    _print_summary(args, res)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(train_main())
