"""The network: a per-point two-layer perceptron over the features of :mod:`toylearned.inference`."""

from __future__ import annotations

import torch
from torch import nn


class PointMLP(nn.Module):
    """(N, in_features) float32 -> (N,) snow logits."""

    def __init__(self, in_features: int = 3, hidden: int = 4) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x).squeeze(-1)
