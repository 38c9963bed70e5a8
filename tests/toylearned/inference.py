"""Inference: per-point features and snow probabilities of one scan."""

from __future__ import annotations

import numpy as np


def features(scan) -> np.ndarray:
    """(N, 3) float32: height z (m), intensity on the unit scale, log(1 + range in m)."""
    return np.column_stack([scan.xyz[:, 2], scan.intensity_as("unit"), np.log1p(scan.range)]).astype(np.float32)


def probabilities(net, scan) -> np.ndarray:
    """(N,) float32 snow probability of every point, the network in eval mode."""
    import torch

    net.eval()
    with torch.inference_mode():
        return torch.sigmoid(net(torch.from_numpy(features(scan)))).numpy().astype(np.float32)
