"""The trainer, written as the skeleton of :mod:`snowbench.nn.trainer` prescribes:
provenance -> resume check -> epoch loop -> validation -> export-best."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

#: Settings a resumed checkpoint must share with the call that continues it.
RESUME_KEYS = ("epochs", "hidden")


@dataclass
class TrainConfig:
    epochs: int = 3
    lr: float = 0.05
    hidden: int = 4
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def _validate(net, scans) -> dict:
    from snowbench.metrics import confusion_counts
    from snowbench.nn.trainer import validation_figures
    from toylearned.inference import probabilities

    return validation_figures([confusion_counts(probabilities(net, s) > 0.5, s.label) for s in scans])


def train(dataset, cfg: TrainConfig | None = None, *, out=None, resume=False, val_dataset=None, export=None,
          stop_after_epochs: int | None = None):
    """Train on the labelled ``dataset``; returns a :class:`snowbench.nn.training.TrainResult`."""
    import torch

    from snowbench.nn.checkpoint import save_checkpoint
    from snowbench.nn.trainer import BestEpoch, add_seen, as_path, resume_into
    from snowbench.nn.training import TrainResult, make_adam, make_exponential_decay, run_epochs, seed_everything
    from snowbench.resume import resume_path
    from snowbench.seen import provenance_of
    from toylearned.inference import features
    from toylearned.losses import point_loss
    from toylearned.model import build_network, make_arch

    cfg = cfg or TrainConfig()
    t0 = time.perf_counter()
    resume_from = resume_path(resume, out)
    # 1. provenance: what the weights see (labels: supervised), plus the scans that choose the export
    provenance = provenance_of(dataset, read="labels", role="trained", what="toylearned weights (supervised)")
    val_scans = [val_dataset.load(i) for i in range(len(val_dataset))] if val_dataset is not None else []
    if val_dataset is not None:
        provenance = add_seen(provenance, provenance_of(val_dataset, read="labels", role="selected",
                                                        what="validation F1 chose the exported epoch")["seen"])
    seed_everything(cfg.seed)
    arch = make_arch(cfg.hidden)
    net = build_network(arch)
    optimizer = make_adam(net, lr=cfg.lr)
    scheduler = make_exponential_decay(optimizer, cfg.epochs)
    extra = {"train_config": cfg.to_dict()}
    # 2. resume check: same architecture and RESUME_KEYS settings, or a one-line refusal
    start, history, _ = resume_into(resume_from, out, model=net, optimizer=optimizer, scheduler=scheduler, arch=arch,
                                    settings=cfg.to_dict(), keys=RESUME_KEYS, settings_key="train_config")
    samples = [dataset.load(i) for i in range(len(dataset))]

    def batches(epoch, rng):  # 3. the epoch loop's batches: one scan per step, shuffled per epoch
        for k in rng.permutation(len(samples)):
            s = samples[int(k)]
            yield torch.from_numpy(features(s)), torch.from_numpy(s.label.astype("int64"))

    def step(batch):
        x, y = batch
        return point_loss(net(x), y)

    best = BestEpoch("val_f1", history)  # 5. export-best: the earliest epoch of the highest validation F1

    def on_epoch_end(epoch, record):
        rec = _validate(net, val_scans) if val_scans else {}  # 4. validation: figures only
        net.train()
        if export is not None and val_scans and best.offer(rec["val_f1"]):
            save_checkpoint(export, net, arch=arch, epoch=epoch, provenance=provenance, extra={**extra, **rec})
        return rec

    end = cfg.epochs if stop_after_epochs is None else min(cfg.epochs, start + int(stop_after_epochs))
    history = run_epochs(model=net, optimizer=optimizer, scheduler=scheduler, epochs=end, batches=batches, step=step,
                         seed=cfg.seed, n_batches=len(samples), start_epoch=start, history=history, checkpoint_path=out,
                         arch=arch, extra=extra, provenance=provenance, desc="toylearned", on_epoch_end=on_epoch_end)
    net.eval()
    return TrainResult(model=net, history=history, extra=extra, seconds=time.perf_counter() - t0, out=as_path(out), export=as_path(export))
