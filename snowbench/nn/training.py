"""Generic training plumbing for the learned filters (no model-specific code here).

- :func:`seed_everything`, :func:`derive_seed` -- reproducible runs;
- :func:`make_adam`, :func:`make_exponential_decay` -- Adam with lr decayed by a constant
  factor per epoch so that it ends at ``final_factor`` x the initial rate (LiSnowNet:
  0.1^(1/epochs));
- :func:`run_epochs` -- a resumable epoch loop with a progress bar that checkpoints after every
  epoch; :func:`resume_training` restores it from such a checkpoint;
- :func:`random_crop_width`, :func:`collate_range_images` -- range-image batches;
- :func:`random_point_drop`, :func:`random_sign_flip`, :func:`strip_labels` -- Scan-level
  augmentations and the guarantee that self-supervised training never sees labels;
- :func:`parse_key_values` -- ``--dataset-param key=value`` options.

Determinism: :func:`run_epochs` re-seeds torch and hands a fresh numpy Generator to the batch
builder at the start of *every* epoch, both derived from ``(seed, epoch)``. Training k epochs,
stopping, and resuming from the checkpoint therefore gives the same weights as training
without a break (tested), without saving RNG states.
"""

from __future__ import annotations

import math
import os
import random
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from snowbench.errors import ConfigError, InputError
from snowbench.nn.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from snowbench.params import parse_key_values  # the one KEY=VALUE parser, re-exported for trainers
from snowbench.progress import progress
from snowbench.scan import Scan

__all__ = [
    "TrainResult",
    "seed_everything",
    "derive_seed",
    "make_adam",
    "make_exponential_decay",
    "run_epochs",
    "resume_training",
    "random_crop_width",
    "collate_range_images",
    "random_point_drop",
    "random_sign_flip",
    "strip_labels",
    "parse_key_values",
]


@dataclass
class TrainResult:
    """What a trainer's ``train(scans, cfg, ...)`` returns (LiSnowNet and LIORNet alike).

    ``model``: the trained module (eval mode); ``history``: one record per finished epoch
    (:func:`run_epochs`); ``extra``: the record stored in the checkpoint; ``seconds``: wall time
    of the call; ``out``/``export``: the files written, if any.
    """

    model: Any
    history: list
    extra: dict
    seconds: float
    out: Path | None = None
    export: Path | None = None


# ---- seeding ------------------------------------------------------------------------------
def derive_seed(seed: int, *keys: int) -> int:
    """A 63-bit seed derived from ``seed`` and integer ``keys`` (e.g. the epoch), via SeedSequence."""
    ss = np.random.SeedSequence([int(seed), *[int(k) for k in keys]])
    return int(ss.generate_state(1, dtype=np.uint64)[0] & np.uint64(2**63 - 1))


def seed_everything(seed: int, *, deterministic: bool = True) -> np.random.Generator:
    """Seed Python, numpy and torch; optionally ask torch for deterministic algorithms.

    ``deterministic=True`` calls ``torch.use_deterministic_algorithms(True, warn_only=True)``
    (ops without a deterministic kernel warn instead of failing) and turns off cuDNN
    benchmarking. Returns a numpy Generator seeded with ``seed`` for the caller's own draws.
    """
    seed = int(seed)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
        # cuBLAS needs this for deterministic matmuls on CUDA >= 10.2; harmless on CPU.
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    return np.random.default_rng(seed)


# ---- optimiser -----------------------------------------------------------------------------
def make_adam(model: torch.nn.Module, lr: float = 1e-3, **kwargs) -> torch.optim.Adam:
    """Adam over the trainable parameters of ``model`` (default lr 1e-3, LiSnowNet ``train.py``)."""
    return torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr, **kwargs)


def make_exponential_decay(optimizer: torch.optim.Optimizer, epochs: int,
                           final_factor: float = 0.1) -> torch.optim.lr_scheduler.ExponentialLR:
    """ExponentialLR with gamma = final_factor^(1/epochs), stepped once per epoch.

    After ``epochs`` steps the learning rate is ``final_factor`` x the initial one (LiSnowNet
    uses 0.1^(1/epochs) with ``--lr_decay -1``).
    """
    if int(epochs) < 1:
        raise ConfigError(f"make_exponential_decay(): epochs must be >= 1, got {epochs!r}")
    if not 0.0 < final_factor <= 1.0:
        raise ConfigError(f"make_exponential_decay(): final_factor must be in (0, 1], got {final_factor!r}")
    return torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=final_factor ** (1.0 / int(epochs)))


# ---- the epoch loop ------------------------------------------------------------------------
def _loss_and_logs(out: Any) -> tuple[torch.Tensor, dict]:
    if isinstance(out, torch.Tensor):
        return out, {}
    if isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], torch.Tensor):
        return out[0], dict(out[1])
    raise TypeError("run_epochs(): step must return a loss tensor or (loss tensor, dict of floats)")


def _epoch_steps(bar, optimizer, step, nan_message: str) -> tuple[list[float], dict[str, list[float]]]:
    """One epoch's optimizer steps over the batches of ``bar``; (batch losses, logged values)."""
    losses: list[float] = []
    logs: dict[str, list[float]] = {}
    for b, batch in enumerate(bar):
        optimizer.zero_grad(set_to_none=True)
        loss, blogs = _loss_and_logs(step(batch))
        if not torch.isfinite(loss):
            raise FloatingPointError(nan_message.format(loss.item(), b + 1))
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        for k, v in blogs.items():
            logs.setdefault(k, []).append(float(v))
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(loss=f"{losses[-1]:.4g}")
    return losses, logs


def run_epochs(
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    epochs: int,
    batches: Callable[[int, np.random.Generator], Iterable[Any]],
    step: Callable[[Any], Any],
    seed: int,
    n_batches: int | None = None,
    start_epoch: int = 0,
    history: list[dict] | None = None,
    checkpoint_path: str | Path | None = None,
    arch: dict | None = None,
    extra: dict | None = None,
    provenance: dict | None = None,
    quiet: bool = False,
    desc: str = "train",
    on_epoch_end: Callable[[int, dict], dict] | None = None,
) -> list[dict]:
    """Train ``model`` from epoch ``start_epoch`` to ``epochs`` (exclusive), checkpointing each epoch.

    Parameters
    ----------
    batches : callable (epoch, rng) -> iterable of batches
        Builds the epoch's batches; ``rng`` is a numpy Generator seeded from ``(seed, epoch)``,
        so augmentations and shuffling depend only on the seed and the epoch.
    step : callable batch -> loss or (loss, logs)
        Forward pass returning a scalar loss tensor (and optionally a dict of floats to log);
        :func:`run_epochs` does ``zero_grad``/``backward``/``optimizer.step``.
    seed : int
        Run seed; torch is re-seeded with ``derive_seed(seed, epoch)`` before every epoch
        (dropout masks, random init inside the step).
    n_batches : int, optional
        Length of an epoch, for the progress bar.
    start_epoch, history
        Where to continue from (see :func:`resume_training`).
    checkpoint_path, arch, extra
        When ``checkpoint_path`` is given, after every epoch a checkpoint with ``arch``, the
        optimizer and scheduler states, ``epoch`` = epochs completed and
        ``extra | {"seed", "history"}`` is written atomically, with ``provenance`` (what the
        model is trained on, see :mod:`snowbench.seen`).
    quiet : bool
        Silence the progress bar (it is also silent off a TTY and when ``CI`` is set).
    on_epoch_end : callable (epoch, record) -> dict, optional
        Called after each epoch's optimizer and scheduler steps (e.g. a validation pass) with
        the epoch number (1-based) and its record so far; the returned dict is merged into the
        record before the checkpoint is written. It cannot change
        the next epoch's randomness (torch and the batch RNG are re-seeded per epoch).

    Returns
    -------
    list of dict
        One record per completed epoch (``epoch``, ``loss`` = mean batch loss, ``lr`` used,
        ``seconds``, the means of any logged values), including the records in ``history``.

    Raises
    ------
    ValueError
        When ``checkpoint_path`` is given without ``arch``.
    FloatingPointError
        When a batch loss is NaN or infinite (the message names epoch and batch).
    """
    history = list(history or [])
    if checkpoint_path is not None and arch is None:
        raise ConfigError("run_epochs(): arch is required when checkpoint_path is given")
    for epoch in range(int(start_epoch), int(epochs)):
        t0 = time.perf_counter()
        rng = np.random.default_rng([int(seed), epoch])
        torch.manual_seed(derive_seed(seed, epoch))
        model.train()
        lr = float(optimizer.param_groups[0]["lr"])
        bar = progress(batches(epoch, rng), total=n_batches, desc=f"{desc} {epoch + 1}/{epochs}",
                       quiet=True if quiet else None)
        losses, logs = _epoch_steps(bar, optimizer, step, f"{desc}: loss is {{}} at epoch {epoch + 1}, batch {{}}")
        if scheduler is not None:
            scheduler.step()
        rec = {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else math.nan, "lr": lr,
               "batches": len(losses), "seconds": round(time.perf_counter() - t0, 3)}
        rec.update({k: float(np.mean(v)) for k, v in logs.items()})
        if on_epoch_end is not None:
            rec.update(on_epoch_end(epoch + 1, dict(rec)))
        history.append(rec)
        if checkpoint_path is not None:
            save_checkpoint(checkpoint_path, model, arch=arch, optimizer=optimizer, scheduler=scheduler,
                            epoch=epoch + 1, extra={**(extra or {}), "seed": int(seed), "history": history},
                            provenance=provenance)
    return history


def resume_training(path, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any,
                    expected_arch: dict | None = None) -> tuple[int, list[dict], dict]:
    """Restore model, optimizer and scheduler from a checkpoint written by :func:`run_epochs`.

    Returns ``(start_epoch, history, extra)``. Raises :class:`CheckpointError` (naming the file)
    when the file is unreadable, of another architecture, or lacks the optimizer state.
    """
    ckpt = load_checkpoint(path, expected_arch, model=model)
    if ckpt.optimizer is None:
        raise CheckpointError(f"checkpoint {ckpt.path}: holds no optimizer state, cannot resume training from it")
    try:
        optimizer.load_state_dict(ckpt.optimizer)
        if scheduler is not None and ckpt.scheduler is not None:
            scheduler.load_state_dict(ckpt.scheduler)
    except (ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {ckpt.path}: optimizer state does not fit ({exc})") from None
    extra = dict(ckpt.extra)
    return ckpt.epoch, list(extra.get("history", [])), extra


# ---- range-image batches -------------------------------------------------------------------
def random_crop_width(image: torch.Tensor, width: int, rng: np.random.Generator, *, circular: bool = True) -> torch.Tensor:
    """A random window of ``width`` columns of a range image ``(..., H, W)``.

    With ``circular=True`` (default) the window may wrap around column W-1 -> 0: azimuth is
    periodic, so every column is equally likely to be cropped. ``width >= W`` returns the image
    unchanged. The offset is drawn from ``rng`` (numpy Generator).
    """
    w_full = image.shape[-1]
    width = int(width)
    if width < 1:
        raise ConfigError(f"random_crop_width(): width must be >= 1, got {width}")
    if width >= w_full:
        return image
    if circular:
        start = int(rng.integers(0, w_full))
        idx = (torch.arange(width) + start) % w_full
        return image.index_select(-1, idx.to(image.device))
    start = int(rng.integers(0, w_full - width + 1))
    return image[..., start:start + width]


def collate_range_images(images: Sequence[torch.Tensor], *, fill: float = -1.0) -> torch.Tensor:
    """Stack ``(C, H, W_i)`` images into ``(B, C, H, max W_i)``, padding on the right with ``fill``.

    ``fill`` should be the "empty pixel" value of the images (-1 for LiSnowNet-style inputs), so
    padding reads as missing returns. All images must share C and H.
    """
    if len(images) == 0:
        raise InputError("collate_range_images(): no images")
    shapes = {tuple(im.shape[:-1]) for im in images}
    if any(im.ndim != 3 for im in images) or len(shapes) != 1:
        raise InputError(f"collate_range_images(): images must be (C, H, W) with equal C and H, got {[tuple(i.shape) for i in images]}")
    w = max(int(im.shape[-1]) for im in images)
    out = images[0].new_full((len(images), *images[0].shape[:-1], w), fill)  # (B, C, H, W)
    for i, im in enumerate(images):
        out[i, ..., : im.shape[-1]] = im
    return out


# ---- Scan-level augmentation ---------------------------------------------------------------
def random_point_drop(scan: Scan, rng: np.random.Generator, min_keep: float = 0.9) -> Scan:
    """Keep each point with probability p, p ~ U(min_keep, 1) drawn once per scan (LiSnowNet: 0.9).

    Order of the kept points is preserved.
    """
    if not 0.0 < min_keep <= 1.0:
        raise ConfigError(f"random_point_drop(): min_keep must be in (0, 1], got {min_keep!r}")
    keep_rate = min_keep + (1.0 - min_keep) * rng.random()
    keep = rng.random(len(scan)) < keep_rate  # (N,) bool
    return scan.subset(keep)


def random_sign_flip(scan: Scan, rng: np.random.Generator) -> Scan:
    """Multiply x and y each by an independent random sign (LiSnowNet's mirror augmentation).

    z, ring and intensities are unchanged, so the flipped scan is still a valid sweep of the
    same sensor (rows stay, columns mirror).
    """
    sx, sy = (1.0 if rng.random() >= 0.5 else -1.0), (1.0 if rng.random() >= 0.5 else -1.0)
    xyz = np.array(scan.xyz, dtype=np.float32)  # (N, 3) float32 copy (scan arrays are read-only)
    xyz[:, 0] *= sx
    xyz[:, 1] *= sy
    return scan.with_(xyz=xyz)


#: ``scan.meta`` keys that carry ground truth (readers put per-point semantic ids there).
LABEL_META_KEYS = ("semantic", "label", "labels", "instance", "raw_label")


def strip_labels(scan: Scan) -> Scan:
    """The scan without ground truth (``label`` and the label-bearing ``meta`` keys,
    :data:`LABEL_META_KEYS`): what self-supervised training is allowed to see."""
    meta = {k: v for k, v in scan.meta.items() if k not in LABEL_META_KEYS}
    out = scan.with_(label=None, meta=meta)
    assert out.label is None and not set(LABEL_META_KEYS) & set(out.meta)
    return out



# ---- CLI helpers ---------------------------------------------------------------------------
