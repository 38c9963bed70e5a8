"""Shared PyTorch plumbing for the learned filters (LiSnowNet, LIORNet, plugins such as 3D-OutDet).

Importing this package imports torch, so nothing in ``snowbench/__init__`` imports it; learned
filters import it inside their methods (or from modules that only the registry loads).

Modules
-------
- :mod:`snowbench.nn.checkpoint` -- atomic checkpoint files, read with
  ``torch.load(weights_only=True)``, one-line :class:`CheckpointError` naming the file.
- :mod:`snowbench.nn.training` -- seeding, a resumable epoch loop with a progress bar, Adam with
  exponential learning-rate decay, random width crops and batch collation of range images,
  point-cloud augmentations, ``key=value`` dataset parameters, label stripping.
- :mod:`snowbench.nn.trainer` -- the trainer skeleton every learned method follows: resume
  check (:func:`~snowbench.nn.trainer.resume_into`), export-best
  (:class:`~snowbench.nn.trainer.BestEpoch`), validation figures, provenance records
  (docs/learned-methods.md);
- :mod:`snowbench.nn.study` -- studies scored through :func:`snowbench.run_benchmark`
  (a run directory and manifest for every figure), the ``scan-range`` dataset;
- :mod:`snowbench.nn.rangeimage` -- Scan -> range-image tensors (channels chosen by the caller)
  and per-point back-projection of pixel outputs, on top of :mod:`snowbench.projection`.
"""

from snowbench.nn.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    load_state_into,
    save_checkpoint,
)

__all__ = ["Checkpoint", "CheckpointError", "load_checkpoint", "load_state_into", "save_checkpoint"]
