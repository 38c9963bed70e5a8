"""The 3D-OutDet network (imports torch; loaded only when the filter or trainer needs it).

Re-implemented from the paper (Raisuddin et al., IEEE IV 2024) and the official
``modules/_out_det.py`` of sporsho/3D_OutDet (commit 49c1a1a), configured as its WADS
evaluation builds it: ``OutDet(num_classes=2, kernel_size=3, depth=1, dilate=1)``. Parameter
names and shapes follow the official state dict, so the published files load unchanged.

One residual block over the K = 9 nearest points of every point (itself included, rank 0):

- ``conv1``: for each point, the 4 normalised input channels of its 9 neighbours plus a
  learned per-rank weight ``dw`` times the neighbour's ``distance + 1`` (5 channels x 9 ranks),
  contracted with a (5, 32, 9) weight, plus a bias; BatchNorm, LeakyReLU(0.2);
- ``conv2``: the 32 features of the 9 neighbours contracted with a (32, 32, 9) weight (no
  bias); BatchNorm;
- plus a 1x1 projection of the input (4 -> 32, no bias), LeakyReLU(0.2);
- dropout (p = 0.5, training only) and a linear layer to 2 logits (class 1 = snow).

Each neighbour rank has its own weights, so the order of the neighbours matters; the filter
orders equidistant neighbours by index (:func:`snowbench.neighbors.knn_self`).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["OutDetNet", "ARCH", "N_NEIGHBORS", "N_FEATURES"]

#: Neighbours per point, the point itself included (official ``K * K`` with ``--K 3``).
N_NEIGHBORS = 9
#: Input channels: x, y, z, intensity (normalised).
N_FEATURES = 4
_HIDDEN = 32
#: The architecture stored in the plugin's own checkpoints.
ARCH = {"name": "outdet", "num_classes": 2, "kernel_size": 3, "depth": 1, "dilate": 1, "hidden": _HIDDEN}


class _NeighbourConv(nn.Module):
    """Per-rank linear map of a point's neighbour features: (N, K, C) -> (N, out)."""

    def __init__(self, in_channels: int, out_channels: int, k: int, *, bias: bool, distance_channel: bool):
        super().__init__()
        c = in_channels + (1 if distance_channel else 0)
        if distance_channel:
            self.dw = nn.Parameter(torch.ones(k))  # per-rank weight of distance + 1 (official init: ones)
        self.weight = nn.Parameter(torch.empty(c, out_channels, k))  # (C, out, K), the official layout
        nn.init.xavier_normal_(self.weight)
        if bias:
            self.b = nn.Parameter(torch.randn(out_channels))  # official init: standard normal
        self.distance_channel = distance_channel
        self.has_bias = bias

    def forward(self, gathered: torch.Tensor, dist: torch.Tensor | None = None) -> torch.Tensor:
        if self.distance_channel:
            gathered = torch.cat((gathered, (self.dw * dist).unsqueeze(-1)), dim=-1)  # (N, K, C+1)
        out = torch.einsum("nkc,cok->no", gathered, self.weight)  # (N, out)
        return out + self.b if self.has_bias else out

    def flat_weight(self) -> torch.Tensor:
        """The weight as one (K*C, out) matrix matching ``gathered.reshape(N, K*C)``."""
        c, o, k = self.weight.shape
        return self.weight.permute(2, 0, 1).reshape(k * c, o)


class _Block(nn.Module):
    def __init__(self, in_channels: int = N_FEATURES, channels: int = _HIDDEN, k: int = N_NEIGHBORS):
        super().__init__()
        self.conv1 = _NeighbourConv(in_channels, channels, k, bias=True, distance_channel=True)
        self.bn1 = nn.BatchNorm1d(channels)
        self.conv2 = _NeighbourConv(channels, channels, k, bias=False, distance_channel=False)
        self.bn2 = nn.BatchNorm1d(channels)
        self.downsample = nn.Conv1d(in_channels, channels, kernel_size=1, bias=False)
        self.act = nn.LeakyReLU(negative_slope=0.2)

    def forward(self, x: torch.Tensor, dist: torch.Tensor, ind: torch.Tensor) -> torch.Tensor:
        out = self.act(self.bn1(self.conv1(x[ind], dist)))
        out = self.bn2(self.conv2(out[ind]))
        skip = self.downsample(x.unsqueeze(-1)).squeeze(-1)  # (N, channels)
        return self.act(out + skip)


class OutDetNet(nn.Module):
    """3D-OutDet with the WADS configuration (see the module docstring).

    ``forward(x, dist, ind)``: ``x`` (N, 4) normalised x, y, z, intensity; ``dist`` (N, 9)
    neighbour distances + 1; ``ind`` (N, 9) int64 neighbour indices. Returns (N, 2) logits.
    """

    def __init__(self, num_classes: int = 2):
        super().__init__()
        self.convs = nn.ModuleList([_Block()])
        self.drop = nn.Dropout(p=0.5)
        self.fc = nn.Linear(_HIDDEN, num_classes, bias=True)

    def forward(self, x: torch.Tensor, dist: torch.Tensor, ind: torch.Tensor) -> torch.Tensor:
        return self.fc(self.drop(self.convs[0](x, dist, ind)))
