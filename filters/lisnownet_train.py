"""``snowbench train lisnownet``: self-supervised training of LiSnowNet (no labels are read).

Follows the official ``train.py`` of umautobots/lisnownet: Adam (lr 1e-3), learning rate decayed
by 0.1^(1/epochs) per epoch, loss w1 [beta L_DWT + (1 - beta) L_FFT] + (1 - w1) L_res with
alpha 5.5 (WADS) / 5.0 (CADC), beta 0.5, and per-scan augmentations: random point drop
(keep rate ~ U(0.9, 1)) and random sign flips of x and y. Differences, for this CPU-only setting:

- random crops of ``--crop-width`` columns (circular in azimuth) instead of full 2048-column
  images (the official run trains full images on GPUs, batch 8 for WADS);
- pixel collisions keep the nearest point (the official training keeps a random one);
- ``--max-scans`` caps the number of training scans.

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
                                description="Self-supervised training of LiSnowNet on a registered dataset (labels are never read).")
    p.add_argument("--dataset", required=True, help="dataset registry name (e.g. synthetic-default, wads)")
    p.add_argument("--dataset-param", action="append", default=[], metavar="KEY=VALUE",
                   help="dataset parameter, repeatable (e.g. root=../shared/data/wads-mini)")
    p.add_argument("--split", default=None, help="named split of the dataset (dataset parameter split=, e.g. wads: train, val)")
    p.add_argument("--epochs", type=int, default=20, help="number of epochs (default 20, official)")
    p.add_argument("--out", required=True, help="checkpoint written after every epoch (resumable)")
    p.add_argument("--export", default=None, help="also write a weights-only checkpoint here at the end (to ship)")
    p.add_argument("--batch-size", type=int, default=8, help="images per step (default 8, official WADS)")
    p.add_argument("--crop-width", type=int, default=512,
                   help="random azimuth crop in columns, a multiple of 64; 0 = full width (default 512)")
    p.add_argument("--crops-per-scan", type=int, default=1,
                   help="random crops taken from each scan per epoch (default 1; more steps for small datasets)")
    p.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    p.add_argument("--resume", default=None, metavar="CKPT", help="continue from a checkpoint written by --out")
    p.add_argument("--max-scans", type=int, default=None, help="use at most this many scans of the dataset")
    p.add_argument("--lr", type=float, default=1e-3, help="initial learning rate (default 1e-3, official)")
    p.add_argument("--alpha", type=float, default=None,
                   help="loss alpha; default from the sensor: 5.5 wads64, 5.0 vlp32c, else 5.5 (unverified)")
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


def train_main(argv: list[str] | None = None) -> int:
    """Entry point of ``snowbench train lisnownet``; returns a process exit code."""
    args = build_parser().parse_args(argv)
    if args.epochs < 1:
        return _fail(f"--epochs must be >= 1, got {args.epochs}")
    if args.batch_size < 1:
        return _fail(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.crops_per_scan < 1:
        return _fail(f"--crops-per-scan must be >= 1, got {args.crops_per_scan}")
    if args.crop_width < 0 or args.crop_width % 64:
        return _fail(f"--crop-width must be 0 or a multiple of 64 (wavelet levels of the loss), got {args.crop_width}")

    import torch
    from snowbench.filters.lisnownet import FEATURE_CHANNELS
    from snowbench.filters.lisnownet_model import LiSnowNetModel, lisnownet_loss

    import snowbench
    from snowbench.nn.checkpoint import CheckpointError, save_checkpoint
    from snowbench.nn.rangeimage import scan_to_range_image
    from snowbench.nn.training import (
        collate_range_images,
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

    if args.threads:
        torch.set_num_threads(args.threads)
    seed_everything(args.seed)
    t_start = time.perf_counter()
    try:
        params = parse_key_values(args.dataset_param)
        if args.split:
            params["split"] = args.split
        ds = snowbench.create_dataset(args.dataset, **params)
        n = len(ds)
        if args.max_scans is not None:
            n = min(n, args.max_scans)
        if n < 1:
            return _fail(f"dataset {args.dataset!r} has no scans")
        # Labels are dropped the moment a scan is loaded: training only ever sees unlabelled scans.
        scans = [strip_labels(ds.load(i)) for i in range(n)]
        fingerprint = str(ds.fingerprint())
        provenance = provenance_of(ds, ds.scan_ids()[:n], read="points", role="trained", name=args.dataset,
                                   what="LiSnowNet weights, self-supervised (labels stripped)")
    except (ValueError, KeyError, TypeError, ImportError, OSError) as exc:
        return _fail(f"dataset {args.dataset!r}: {exc}")
    assert all(s.label is None and "semantic" not in s.meta for s in scans), "labels reached the training loop"
    bad = [s.source_id for s in scans if s.intensity is None or s.profile is None]
    if bad:
        return _fail(f"LiSnowNet needs intensity and a sensor profile; scan {bad[0]!r} lacks one")
    profile = scans[0].profile
    alpha = args.alpha if args.alpha is not None else ALPHA_BY_PROFILE.get(profile.name, _ALPHA_FALLBACK)
    height = profile.n_rings
    if height % 16:
        return _fail(f"sensor {profile.name!r} has {height} rings; the network needs a multiple of 16")
    width = profile.range_image_width
    crop = args.crop_width or width
    if crop > width or width % 64:
        return _fail(f"--crop-width {crop} does not fit the {width}-column range image of {profile.name!r}")

    device = args.device
    model = LiSnowNetModel(c0=args.c0).to(device)
    optimizer = make_adam(model, lr=args.lr)
    scheduler = make_exponential_decay(optimizer, args.epochs)
    arch = model.arch()
    command = "snowbench train lisnownet " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    extra = {"dataset": args.dataset, "dataset_params": {k: str(v) for k, v in params.items()}, "n_scans": n,
             "dataset_fingerprint": fingerprint,
             "scan_ids": [s.source_id for s in scans][:1000], "epochs": args.epochs, "batch_size": args.batch_size,
             "crop_width": crop, "crops_per_scan": args.crops_per_scan, "alpha": alpha, "beta": args.beta, "lr": args.lr, "min_keep": args.min_keep,
             "augment": not args.no_augment, "sensor": profile.name, "command": command,
             "torch_threads": torch.get_num_threads(), "labels_read": False}
    start, history = 0, []
    if args.resume:
        try:
            start, history, old = resume_training(args.resume, model=model, optimizer=optimizer, scheduler=scheduler,
                                                  expected_arch=arch)
        except CheckpointError as exc:
            return _fail(str(exc))
        for key in ("dataset", "epochs", "batch_size", "crop_width", "crops_per_scan", "alpha", "beta", "n_scans"):
            if key in old and old[key] != extra[key]:
                return _fail(f"--resume {args.resume}: it was trained with {key}={old[key]!r}, now {extra[key]!r}; resume with the same settings")
        if start >= args.epochs:
            print(f"{args.resume}: already trained for {start} epoch(s); nothing to do")
    n_batches = (n * args.crops_per_scan + args.batch_size - 1) // args.batch_size

    def batches(epoch: int, rng: np.random.Generator):
        # One augmented projection per scan and epoch, then --crops-per-scan random crops of each.
        images = []
        for s in scans:
            if not args.no_augment:
                s = random_sign_flip(random_point_drop(s, rng, args.min_keep), rng)
            images.append(torch.from_numpy(scan_to_range_image(s, FEATURE_CHANNELS)[0]))  # (2, H, W) float32
        order = rng.permutation(n * args.crops_per_scan) % n
        for b0 in range(0, len(order), args.batch_size):
            crops = [random_crop_width(images[int(i)], crop, rng) for i in order[b0:b0 + args.batch_size]]
            yield collate_range_images(crops).to(device)  # (B, 2, H, crop)

    def step(x):
        valid, y = model(x)
        return lisnownet_loss(x, y, valid, alpha=alpha, beta=args.beta)

    history = run_epochs(model=model, optimizer=optimizer, scheduler=scheduler, epochs=args.epochs, batches=batches,
                         step=step, seed=args.seed, n_batches=n_batches, start_epoch=start, history=history,
                         checkpoint_path=args.out, arch=arch, extra=extra, quiet=args.quiet, desc="lisnownet",
                         provenance=provenance)
    seconds = time.perf_counter() - t_start
    if args.export:
        save_checkpoint(args.export, model, arch=arch, epoch=args.epochs,
                        extra={**extra, "seed": args.seed, "history": history, "seconds_this_run": round(seconds, 1)},
                        provenance=provenance)
    if history:
        h = history[-1]
        print(f"lisnownet: {len(history)} epoch(s) on {n} scan(s) of {args.dataset}; last epoch loss {h['loss']:.5f} "
              f"(dwt {h.get('dwt', float('nan')):.4f}, fft {h.get('fft', float('nan')):.4f}, res {h.get('res', float('nan')):.4f}); "
              f"{seconds:.1f} s; checkpoint {args.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(train_main())
