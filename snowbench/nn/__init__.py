"""Shared PyTorch plumbing for the learned filters (LiSnowNet, LIORNet, plugins such as 3D-OutDet).

Most modules here import torch, so nothing in ``snowbench/__init__`` imports them; learned
filters import them inside their methods (or from modules that only the registry loads). The
package itself imports torch only when one of the checkpoint names below is first used
(``from snowbench.nn import save_checkpoint``), so :mod:`snowbench.nn.study` stays torch-free
for studies of classical filters.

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

__all__ = ["Checkpoint", "CheckpointError", "load_checkpoint", "load_state_into", "save_checkpoint"]


def __getattr__(name: str):
    """The names of :mod:`snowbench.nn.checkpoint`, imported (with torch) on first use."""
    if name in __all__:
        from snowbench.nn import checkpoint

        return getattr(checkpoint, name)
    raise AttributeError(f"module 'snowbench.nn' has no attribute {name!r}")
