"""The trainer skeleton every learned method's ``train.py`` follows (imports torch).

A trainer (LiSnowNet, LIORNet, the 3D-OutDet plugin; docs/learned-methods.md) is, in order:

1. **provenance** -- what the weights have seen (:mod:`snowbench.seen` records), kept in every
   checkpoint; :func:`add_seen` appends the validation/selection roles to it;
2. **resume check** -- :func:`resume_into` restores model, optimizer and scheduler from a
   checkpoint, refuses one whose recorded settings differ from this call's
   (:func:`check_resume_settings`, the one rule of all trainers) and copies it to ``out``;
3. **the epoch loop** -- :func:`snowbench.nn.training.run_epochs` with the method's
   ``batches`` and ``step``;
4. **validation** -- after each epoch (``on_epoch_end``), pooled figures of labelled scans
   (:func:`validation_figures`), never touching the loss or the random streams;
5. **export-best** -- :class:`BestEpoch` keeps the best validation figure so far and says
   when an epoch beats it, so the trainer writes that epoch's weights-only export.

Nothing here knows a network; each step is a function a trainer calls, so a trainer stays a
short list of calls.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

from snowbench.errors import ConfigError

__all__ = ["ResumeSettingsError", "check_resume_settings", "resume_into", "BestEpoch", "validation_figures",
           "add_seen", "as_path", "VALIDATION_METRICS"]

#: The pooled figures a validation pass reports, as ``<prefix>_<metric>``.
VALIDATION_METRICS = ("precision", "recall", "f1", "iou")


class ResumeSettingsError(ConfigError):
    """A checkpoint was trained with other settings than the call that would continue it."""


def check_resume_settings(path, recorded: dict, settings: dict, keys: Iterable[str]) -> None:
    """Refuse to continue ``path`` when one of ``keys`` was recorded with another value.

    ``recorded``: the settings stored in the checkpoint; ``settings``: this call's. A key the
    checkpoint did not record (an older file) is not compared. Raises
    :class:`ResumeSettingsError` naming the file, the key and both values.
    """
    for key in keys:
        if key in recorded and recorded[key] != settings[key]:
            raise ResumeSettingsError(f"resume {path}: it was trained with {key}={recorded[key]!r}, now "
                                      f"{settings[key]!r}; resume with the same settings")


def resume_into(resume_from, out, *, model, optimizer, scheduler, arch: dict, settings: dict | None = None,
                keys: Sequence[str] = (), settings_key: str | None = None) -> tuple[int, list[dict], dict]:
    """Continue training from ``resume_from`` (None: start afresh); returns ``(start_epoch, history, extra)``.

    Restores model, optimizer and scheduler (:func:`~snowbench.nn.training.resume_training`,
    whose :class:`~snowbench.nn.checkpoint.CheckpointError` names an unusable file), compares
    ``keys`` of ``settings`` with the checkpoint's record of them (``extra[settings_key]``, or
    ``extra`` itself when ``settings_key`` is None; :func:`check_resume_settings`), then copies
    the checkpoint to ``out`` (:func:`snowbench.resume.continue_into`), which training goes on
    writing.
    """
    from snowbench.nn.training import resume_training
    from snowbench.resume import continue_into

    if resume_from is None:
        return 0, [], {}
    start, history, old = resume_training(resume_from, model=model, optimizer=optimizer, scheduler=scheduler,
                                          expected_arch=arch)
    recorded = old if settings_key is None else dict(old.get(settings_key) or {})
    check_resume_settings(resume_from, recorded, settings or {}, keys)
    continue_into(resume_from, out)
    return start, history, old


def _defined(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isnan(value)


class BestEpoch:
    """The best value of one validation figure over the epochs (higher is better).

    Starts from the records of epochs already trained (``history``, when resuming); NaN or
    missing figures never win. ``ties="earliest"``: an epoch must beat the best strictly (the
    earliest of equal epochs stays); ``ties="latest"``: an equal figure wins too.
    """

    def __init__(self, metric: str, history: Iterable[dict] = (), *, ties: str = "earliest") -> None:
        if ties not in ("earliest", "latest"):
            raise ConfigError(f"BestEpoch ties must be 'earliest' or 'latest', got {ties!r}")
        self.metric, self.ties = metric, ties
        earlier = [v for h in history if _defined(v := h.get(metric))]
        self.value: float | None = max(earlier) if earlier else None

    def offer(self, value) -> bool:
        """True (and ``value`` becomes the best) when ``value`` beats the best so far."""
        if not _defined(value):
            return False
        better = self.value is None or value > self.value or (self.ties == "latest" and value == self.value)
        if better:
            self.value = float(value)
        return better


def validation_figures(counts: Sequence, prefix: str = "val", metrics: Sequence[str] = VALIDATION_METRICS) -> dict:
    """Pooled ``{prefix}_{metric}`` figures (rounded to 6 digits) of per-scan confusion counts
    (:func:`snowbench.metrics.confusion_counts`), the record a validation pass adds to an epoch."""
    from snowbench import metrics as M

    pool = M.pooled(list(counts), tuple(metrics))
    return {f"{prefix}_{m}": round(float(v), 6) for m, v in pool.items()}


def add_seen(provenance: dict | None, records: Iterable[dict], *, unique: bool = False) -> dict:
    """A copy of ``provenance`` (``{"seen": [...]}``) with ``records`` appended; with ``unique``,
    records already in it are not repeated."""
    prov = dict(provenance or {})
    seen = list(prov.get("seen", []))
    for r in records:
        if not (unique and r in seen):
            seen.append(r)
    prov["seen"] = seen
    return prov


def as_path(path) -> Path | None:
    """``Path(path)``, or None for None (the ``out``/``export`` fields of a TrainResult)."""
    return None if path is None else Path(path)
