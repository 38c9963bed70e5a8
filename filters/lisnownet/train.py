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

import numpy as np

from snowbench.resume import add_resume_option, resume_source

__all__ = ["build_parser", "train_main", "ALPHA_BY_PROFILE", "shipped_provenance"]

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
    from pathlib import Path

    from snowbench.filters.lisnownet.filter import LiSnowNet, default_tau, snow_rule

    from snowbench import metrics as M
    from snowbench.nn.checkpoint import save_checkpoint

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
        pool = M.pooled(c, ("precision", "recall", "f1", "iou"))
        key = "val" if t == "default" else f"val_tau{t:g}"
        out.update({f"{key}_{m}": round(float(v), 6) for m, v in pool.items()})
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


def train_main(argv: list[str] | None = None) -> int:
    """Entry point of ``snowbench train lisnownet``; returns a process exit code."""
    args = build_parser().parse_args(argv)
    for name, low in (("epochs", 1), ("batch_size", 1), ("crops_per_scan", 1), ("shuffle_buffer", 1), ("synthetic_scans", 0)):
        if getattr(args, name) < low:
            return _fail(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
    if args.crop_width < 0 or args.crop_width % 64:
        return _fail(f"--crop-width must be 0 or a multiple of 64 (wavelet levels of the loss), got {args.crop_width}")
    if args.export_best and not (args.export and args.val_dataset):
        return _fail("--export-best needs --export and --val-dataset")
    if args.dataset is None and args.synthetic_scans == 0:
        return _fail("no training scans: give --dataset NAME and/or --synthetic-scans N")
    from snowbench.results import check_writable

    try:  # before any training: an unwritable --out must not cost an epoch
        check_writable(args.out, "--out")
        if args.export:
            check_writable(args.export, "--export")
    except OSError as exc:
        return _fail(f"cannot write there: {exc}")

    import torch
    from snowbench.filters.lisnownet.filter import FEATURE_CHANNELS
    from snowbench.filters.lisnownet.model import LiSnowNetModel, lisnownet_loss

    import snowbench
    from snowbench.nn.checkpoint import CheckpointError, save_checkpoint
    from snowbench.nn.rangeimage import scan_to_range_image
    from snowbench.nn.training import (
        collate_range_images,
        derive_seed,
        make_adam,
        make_exponential_decay,
        parse_key_values,
        random_crop_width,
        random_point_drop,
        random_sign_flip,
        resume_training,
        run_epochs,
        seed_everything,
        strip_labels,
    )
    from snowbench.seen import provenance_of
    from snowbench.sensors import PROFILES, get_profile

    if args.threads:
        torch.set_num_threads(args.threads)
    seed_everything(args.seed)
    t_start = time.perf_counter()
    sensors = tuple(x.strip() for x in args.synthetic_sensors.split(",") if x.strip())
    unknown = [x for x in sensors if x not in PROFILES]
    if unknown or not sensors:
        return _fail(f"--synthetic-sensors: unknown sensor {unknown[0] if unknown else '(none)'!r}; known: {', '.join(PROFILES)}")
    try:
        val_taus = tuple(float(t) for t in args.val_taus.split(",") if t.strip())
    except ValueError:
        return _fail(f"--val-taus must be comma-separated numbers, got {args.val_taus!r}")

    if args.export_best:
        keys = ("val", *(f"val_tau{t:g}" for t in val_taus), *(("val_sel",) if args.select_min_precision is not None else ()))
        known = [f"{key}_{m}" for key in keys for m in ("precision", "recall", "f1", "iou")]
        if args.export_best not in known:
            return _fail(f"--export-best {args.export_best!r}: not a validation figure; known: {', '.join(known)}")

    # ---- sources -------------------------------------------------------------------------
    ds, n, params, fingerprint, real_ids = None, 0, {}, "", []
    if args.dataset is not None:
        try:
            params = parse_key_values(args.dataset_param)
            if args.split:
                params["split"] = args.split
            ds = snowbench.create_dataset(args.dataset, **params)
            n = len(ds) if args.max_scans is None else min(len(ds), args.max_scans)
            if n < 1:
                return _fail(f"dataset {args.dataset!r} has no scans")
            fingerprint = str(ds.fingerprint())
            real_ids = list(ds.scan_ids())[:n]
            first = strip_labels(ds.load(0))
        except (ValueError, KeyError, TypeError, ImportError, OSError) as exc:
            return _fail(f"dataset {args.dataset!r}: {exc}")
        if first.intensity is None or first.profile is None:
            return _fail(f"LiSnowNet needs intensity and a sensor profile; scan {first.source_id!r} lacks one")
        profiles = [first.profile]
    else:
        profiles = []
    profiles += [get_profile(x) for x in sensors] if args.synthetic_scans else []
    for prof in profiles:
        if prof.n_rings % 16:
            return _fail(f"sensor {prof.name!r} has {prof.n_rings} rings; the network needs a multiple of 16")
        crop = args.crop_width or prof.range_image_width
        if crop > prof.range_image_width or prof.range_image_width % 64:
            return _fail(f"--crop-width {crop} does not fit the {prof.range_image_width}-column range image of {prof.name!r}")

    val_scans, val_info = [], None
    if args.val_dataset is not None:
        try:
            vparams = parse_key_values(args.val_param, option="--val-param")
            vds = snowbench.create_dataset(args.val_dataset, **vparams)
            val_scans = [vds.load(i) for i in range(len(vds))]
        except (ValueError, KeyError, TypeError, ImportError, OSError) as exc:
            return _fail(f"validation dataset {args.val_dataset!r}: {exc}")
        if not val_scans or any(s.label is None for s in val_scans):
            return _fail(f"validation dataset {args.val_dataset!r} has no labelled scans")
        val_info = {"dataset": args.val_dataset, "split": args.val_split, "params": {k: str(v) for k, v in vparams.items()},
                    "scan_ids": list(vds.scan_ids()), "fingerprint": str(vds.fingerprint()),
                    "protocol": "points (every point, label 110 = snow)",
                    "used_for": "; ".join(["per-epoch figure", "never the loss"]
                                          + (["selects the exported epoch (--export-best)"] if args.export_best else [])
                                          + (["calibrates tau (--select-min-precision)"] if args.select_min_precision is not None else []))}
        # Scan ids name the same scan when the two datasets differ only in which scans they select.
        def same_source(a: dict, b: dict) -> bool:
            sel = ("frames", "sequences", "split", "subset")
            return {k: v for k, v in a.items() if k not in sel} == {k: v for k, v in b.items() if k not in sel}

        overlap = (sorted(set(val_info["scan_ids"]) & set(real_ids))
                   if args.dataset == args.val_dataset and same_source(params, vparams) else [])
        if overlap:
            return _fail(f"validation scan {overlap[0]!r} is also a training scan; keep the validation split out of --dataset")

    def alpha_of(profile_name: str) -> float:
        return args.alpha if args.alpha is not None else ALPHA_BY_PROFILE.get(profile_name, _ALPHA_FALLBACK)

    device = args.device
    model = LiSnowNetModel(c0=args.c0).to(device)
    optimizer = make_adam(model, lr=args.lr)
    scheduler = make_exponential_decay(optimizer, args.epochs)
    arch = model.arch()
    command = "snowbench train lisnownet " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    per_epoch = n + args.synthetic_scans
    alphas = sorted({(prof.name, alpha_of(prof.name)) for prof in profiles})
    seen = []
    if ds is not None:
        seen.append({"dataset": args.dataset, "scan_ids": real_ids[:1000], "read": "points", "role": "trained",
                     "what": "self-supervised training scans, labels stripped", "fingerprint": fingerprint})
    if val_info is not None:
        roles = [("validated", f"per-epoch validation P/R on split {args.val_split!r}")]
        if args.export_best:
            roles.append(("selected", f"exported epoch = best {args.export_best} on split {args.val_split!r}"))
        if args.select_min_precision is not None:
            roles.append(("calibrated", f"tau with the best validation recall at precision >= {args.select_min_precision:g}"))
        for role, what in roles:
            seen.append({"dataset": args.val_dataset, "scan_ids": val_info["scan_ids"], "read": "labels", "role": role,
                         "what": what, "fingerprint": val_info["fingerprint"]})
    provenance = {"seen": []}
    if ds is not None:
        provenance = provenance_of(ds, real_ids, read="points", role="trained", name=args.dataset,
                                   what="LiSnowNet weights, self-supervised (labels stripped)")
    provenance["seen"] += [r for r in seen if r["role"] != "trained"]
    extra = {"dataset": args.dataset, "dataset_params": {k: str(v) for k, v in params.items()}, "n_scans": n,
             "dataset_fingerprint": fingerprint, "scan_ids": real_ids[:1000],
             "synthetic_scans_per_epoch": args.synthetic_scans, "synthetic_sensors": list(sensors) if args.synthetic_scans else [],
             "synthetic_randomisation": {k: list(v) if isinstance(v, tuple) else v for k, v in SYNTH_RANDOMISATION.items()}
             if args.synthetic_scans else None,
             "scans_per_epoch": per_epoch, "shuffle_buffer": args.shuffle_buffer,
             "epochs": args.epochs, "batch_size": args.batch_size,
             "crop_width": args.crop_width, "crops_per_scan": args.crops_per_scan,
             "alpha": alphas[0][1] if len(alphas) == 1 else dict(alphas),
             "beta": args.beta, "lr": args.lr, "min_keep": args.min_keep,
             "augment": not args.no_augment, "sensor": profiles[0].name, "command": command,
             "torch_threads": torch.get_num_threads(), "labels_read": False, "validation": val_info,
             "provenance": {"seen": seen}}
    start, history = 0, []
    try:
        resume_from = resume_source(args.resume, args.out)
    except FileNotFoundError as exc:
        return _fail(str(exc))
    if resume_from is not None:
        try:
            start, history, old = resume_training(resume_from, model=model, optimizer=optimizer, scheduler=scheduler,
                                                  expected_arch=arch)
        except CheckpointError as exc:
            return _fail(str(exc))
        for key in ("dataset", "epochs", "batch_size", "crop_width", "crops_per_scan", "alpha", "beta", "n_scans",
                    "synthetic_scans_per_epoch", "synthetic_sensors", "shuffle_buffer"):
            if key in old and old[key] != extra[key]:
                return _fail(f"--resume {resume_from}: it was trained with {key}={old[key]!r}, now {extra[key]!r}; resume with the same settings")
        if start >= args.epochs:
            print(f"{resume_from}: already trained for {start} epoch(s); nothing to do")
    n_batches = (per_epoch * args.crops_per_scan + args.batch_size - 1) // args.batch_size

    def load_item(epoch: int, item: int):
        if item < n:
            return strip_labels(ds.load(item))  # labels dropped the moment a scan is read
        return randomised_synthetic_scan(derive_seed(args.seed, epoch, item - n), sensors)

    def batches(epoch: int, rng: np.random.Generator):
        items = np.arange(per_epoch)
        if per_epoch > args.shuffle_buffer:
            items = rng.permutation(per_epoch)
        buckets: dict[str, list] = {}
        for c0 in range(0, per_epoch, args.shuffle_buffer):
            chunk = items[c0:c0 + args.shuffle_buffer]
            images, names = [], []
            for item in chunk:
                s = load_item(epoch, int(item))
                assert s.label is None, "labels reached the training loop"
                if not args.no_augment:
                    s = random_sign_flip(random_point_drop(s, rng, args.min_keep), rng)
                images.append(torch.from_numpy(scan_to_range_image(s, FEATURE_CHANNELS)[0]))  # (2, H, W) float32
                names.append(s.profile.name)
            order = rng.permutation(len(chunk) * args.crops_per_scan) % len(chunk)
            for i in order:
                img = images[int(i)]
                bucket = buckets.setdefault(names[int(i)], [])
                bucket.append(random_crop_width(img, args.crop_width or img.shape[-1], rng))
                if len(bucket) == args.batch_size:
                    yield names[int(i)], collate_range_images(bucket).to(device)  # (B, 2, H, crop)
                    bucket.clear()
        for name, bucket in buckets.items():
            if bucket:
                yield name, collate_range_images(bucket).to(device)

    def step(batch):
        name, x = batch
        valid, y = model(x)
        return lisnownet_loss(x, y, valid, alpha=alpha_of(name), beta=args.beta)

    best = {"value": max((h.get(args.export_best, -1.0) for h in history), default=-1.0) if args.export_best else None}
    done = list(history)  # records of finished epochs, for the exported file

    def on_epoch_end(epoch: int, record: dict) -> dict:
        rec = {"scans_seen": epoch * per_epoch}
        if val_scans:
            rec.update(_validation_pass(model, val_scans, val_taus, device))
            if args.select_min_precision is not None:
                rec.update(_select_tau(rec, val_taus, args.select_min_precision))
        done.append({**record, **rec})
        if args.export_best:
            if rec[args.export_best] > best["value"]:  # strictly greater: the earliest epoch wins a tie
                best["value"] = rec[args.export_best]
                tau_sel = ({val_scans[0].profile.name: rec["val_sel_tau"]}
                           if rec.get("val_sel_tau") is not None else {})
                save_checkpoint(args.export, model, arch=arch, epoch=epoch, provenance=provenance,
                                extra={**extra, "seed": args.seed, "history": list(done), "tau_by_profile": tau_sel,
                                       "selected_on": {"split": args.val_split, "metric": args.export_best,
                                                       "value": rec[args.export_best], "epoch": epoch}})
        return rec

    history = run_epochs(model=model, optimizer=optimizer, scheduler=scheduler, epochs=args.epochs, batches=batches,
                         step=step, seed=args.seed, n_batches=n_batches, start_epoch=start, history=history,
                         checkpoint_path=args.out, arch=arch, extra=extra, quiet=args.quiet, desc="lisnownet",
                         on_epoch_end=on_epoch_end, provenance=provenance)
    seconds = time.perf_counter() - t_start
    if args.export_best and best["value"] == -1.0:
        print(f"lisnownet: no epoch had a defined {args.export_best}; --export gets the last epoch", file=sys.stderr)
    if args.export and (not args.export_best or best["value"] == -1.0):
        save_checkpoint(args.export, model, arch=arch, epoch=args.epochs,
                        extra={**extra, "seed": args.seed, "history": history, "seconds_this_run": round(seconds, 1)},
                        provenance=provenance)
    if history:
        h = history[-1]
        val = f"; val P {h['val_precision']:.3f} R {h['val_recall']:.3f}" if "val_precision" in h else ""
        print(f"lisnownet: {len(history)} epoch(s) of {per_epoch} scan(s) ({n} from {args.dataset}, "
              f"{args.synthetic_scans} synthetic); last epoch loss {h['loss']:.5f}{val}; {seconds:.1f} s; checkpoint {args.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(train_main())
