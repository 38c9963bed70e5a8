"""LIORNet backbones: U-Net and U-Net++ with residual blocks and optional deep supervision.

Paper (Park & Shim, LIORNet, "Pipeline and Architecture"): residual blocks of convolution, batch
normalisation and ReLU; 2x pooling on the contracting path; bilinear upsampling and
convolutional refinement on the expanding path; four skip connections; U-Net++ nested skips
and deep supervision whose predictions "are upsampled to the full resolution and jointly
optimized with the main output"; a final convolution + sigmoid mask head. No code is public.

Decisions
---------
- Residual block: conv3x3-BN-ReLU-conv3x3-BN plus an identity (or 1x1 conv-BN when the width
  changes) shortcut, then ReLU — the standard ResNet basic block, the paper's "conv, BN, ReLU".
- Widths ``base_channels * 2**level`` for the five levels (four poolings = four skip
  connections). Default ``base_channels = 8`` (8/16/32/64/128), LiSnowNet's c0, to keep CPU
  inference on a 64x2048 image cheap (measured times: docs/liornet.md and the README's speed
  section); the paper's width is not given (**unverified**).
- Pooling: 2x2 max pooling. Heights that are not divisible by 16 work: upsampling goes to the
  exact size of the skip tensor.
- Zero padding (crops are used for training, so circular padding in azimuth would be wrong on
  crops).
- Deep supervision: U-Net++ gets one 1x1 head on each of X^{0,1..4} (the original U-Net++
  scheme; these are already full resolution). U-Net gets heads on its decoder stages at 1/8,
  1/4, 1/2 and full resolution, upsampled bilinearly to full resolution. The main output is the
  last head (X^{0,4} / the full-resolution decoder stage); ``forward`` returns logits of every
  head when ``deep_supervision`` is on (last = main), otherwise a list with the main logits;
  ``forward(x, main_only=True)`` computes and returns the main head only (inference).
- The sigmoid of the mask head is applied in the losses (BCE-with-logits for stability) and at
  inference (``predict_proba``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from snowbench.errors import ConfigError

__all__ = ["ResidualBlock", "UNet", "UNetPP", "build_network", "BACKBONES"]

BACKBONES = ("unet", "unetpp")


class ResidualBlock(nn.Module):
    """conv3x3-BN-ReLU-conv3x3-BN + shortcut, ReLU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.short = (nn.Identity() if c_in == c_out else
                      nn.Sequential(nn.Conv2d(c_in, c_out, 1, bias=False), nn.BatchNorm2d(c_out)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.short(x))


def _up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


class UNet(nn.Module):
    """U-Net with residual blocks, four poolings / skips, optional deep supervision."""

    def __init__(self, in_channels: int = 4, base_channels: int = 8, deep_supervision: bool = False) -> None:
        super().__init__()
        ch = [base_channels * 2 ** i for i in range(5)]
        self.deep_supervision = bool(deep_supervision)
        self.enc = nn.ModuleList([ResidualBlock(in_channels if i == 0 else ch[i - 1], ch[i]) for i in range(5)])
        self.dec = nn.ModuleList([ResidualBlock(ch[i] + ch[i + 1], ch[i]) for i in range(4)])  # dec[i] -> level i
        n_heads = 4 if self.deep_supervision else 1
        # heads[j] sits on decoder level 3 - j (j = 3: full resolution, the main head)
        self.heads = nn.ModuleList([nn.Conv2d(ch[3 - j] if self.deep_supervision else ch[0], 1, 1)
                                    for j in range(n_heads)])

    def forward(self, x: torch.Tensor, main_only: bool = False) -> list[torch.Tensor]:
        feats = []
        h = x
        for i, blk in enumerate(self.enc):
            h = blk(h if i == 0 else F.max_pool2d(h, 2, ceil_mode=True))
            feats.append(h)
        d = feats[4]
        outs = []
        for level in (3, 2, 1, 0):
            d = self.dec[level](torch.cat([feats[level], _up(d, feats[level])], dim=1))
            if self.deep_supervision and (level == 0 or not main_only):
                outs.append(_up(self.heads[3 - level](d), x))
        if not self.deep_supervision:
            outs.append(self.heads[0](d))
        return outs  # each (B, 1, H, W) logits; last = main


class UNetPP(nn.Module):
    """U-Net++ (nested dense skips) with residual blocks and optional deep supervision."""

    def __init__(self, in_channels: int = 4, base_channels: int = 8, deep_supervision: bool = False) -> None:
        super().__init__()
        ch = [base_channels * 2 ** i for i in range(5)]
        self.deep_supervision = bool(deep_supervision)
        self.depth = 4
        blocks = {}
        for i in range(5):
            blocks[f"{i}_0"] = ResidualBlock(in_channels if i == 0 else ch[i - 1], ch[i])
        for j in range(1, 5):
            for i in range(0, 5 - j):
                # X^{i,j} = H([X^{i,0..j-1}, up(X^{i+1,j-1})])
                blocks[f"{i}_{j}"] = ResidualBlock(ch[i] * j + ch[i + 1], ch[i])
        self.blocks = nn.ModuleDict(blocks)
        n_heads = 4 if self.deep_supervision else 1
        self.heads = nn.ModuleList([nn.Conv2d(ch[0], 1, 1) for _ in range(n_heads)])

    def forward(self, x: torch.Tensor, main_only: bool = False) -> list[torch.Tensor]:
        X = {}
        h = x
        for i in range(5):
            h = self.blocks[f"{i}_0"](h if i == 0 else F.max_pool2d(h, 2, ceil_mode=True))
            X[(i, 0)] = h
        for j in range(1, 5):
            for i in range(0, 5 - j):
                inp = [X[(i, k)] for k in range(j)] + [_up(X[(i + 1, j - 1)], X[(i, 0)])]
                X[(i, j)] = self.blocks[f"{i}_{j}"](torch.cat(inp, dim=1))
        if self.deep_supervision and not main_only:
            return [self.heads[j - 1](X[(0, j)]) for j in range(1, 5)]
        if self.deep_supervision:  # inference: the main head (X^{0,4}) only
            return [self.heads[3](X[(0, 4)])]
        return [self.heads[0](X[(0, 4)])]


def build_network(backbone: str = "unetpp", in_channels: int = 4, base_channels: int = 8,
                  deep_supervision: bool = True) -> nn.Module:
    """The backbone by name (``"unet"`` or ``"unetpp"``)."""
    if backbone == "unet":
        return UNet(in_channels, base_channels, deep_supervision)
    if backbone == "unetpp":
        return UNetPP(in_channels, base_channels, deep_supervision)
    raise ConfigError(f"unknown LIORNet backbone {backbone!r}; use one of {BACKBONES}")
