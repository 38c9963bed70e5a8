"""The loss: binary cross-entropy of the snow logits against per-point labels (supervised)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def point_loss(logits: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Mean BCE over the points whose label is 0 or 1 (label -1, ignored, is left out)."""
    keep = label >= 0
    return F.binary_cross_entropy_with_logits(logits[keep], label[keep].to(logits.dtype))
