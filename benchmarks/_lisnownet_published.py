"""A LiSnowNet forward of the published shape, for timing only (random weights, eval mode).

Rebuilt from the published layer list (Yu et al. 2022; official umautobots/lisnownet
``tools/models.py``, docs/sources.md#lisnownet) in the way the official code computes it: two padding
copies per convolution (circular in azimuth, then reflect in elevation), the Haar transform as
a matrix product over a (4, C*H*W) reshape, the pre-fill with masked assignments, ReLU in
place, BatchNorm as separate layers and Dropout2d modules (identity in eval). Input
(1, 2, 64, 2048), 1,462,450 parameters (checked by :func:`build`). It is the "official
forward" the learned-filter benchmark compares with; it is not the official code and is never
used for decisions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

PUBLISHED_PARAMETERS = 1_462_450

_HAAR = 0.5 * torch.tensor([[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, -1.0, -1.0],
                            [1.0, -1.0, 1.0, -1.0], [1.0, -1.0, -1.0, 1.0]])[None]  # (1, 4, 4)


def _pad(x, p):
    x = F.pad(x, [p, p, 0, 0], mode="circular")
    return F.pad(x, [0, 0, p, p], mode="reflect")


def _dwt(x):
    n, c, h, w = x.shape
    x = x.reshape(n, c, h // 2, 2, w // 2, 2).permute(0, 3, 5, 1, 2, 4)
    return torch.matmul(_HAAR, x.reshape(n, 4, c * (h // 2) * (w // 2))).reshape(n, 4 * c, h // 2, w // 2)


def _idwt(y):
    n, c, h, w = y.shape
    x = torch.matmul(_HAAR, y.reshape(n, 4, (c // 4) * h * w))
    return x.reshape(n, 2, 2, c // 4, h, w).permute(0, 3, 4, 1, 5, 2).reshape(n, c // 4, 2 * h, 2 * w)


class _Lambda(nn.Module):
    def __init__(self, fn):
        super().__init__()
        self.fn = fn

    def forward(self, x):
        return self.fn(x)


class _ConvBN(nn.Module):
    def __init__(self, ci, co, k):
        super().__init__()
        self.p = k // 2
        self.conv = nn.Conv2d(ci, co, k, bias=False)
        self.bn = nn.BatchNorm2d(co)

    def forward(self, x):
        return self.bn(self.conv(_pad(x, self.p)))


class _Res(nn.Module):
    def __init__(self, ci, co):
        super().__init__()
        self.act = nn.ReLU(inplace=True)
        self.main = nn.Sequential(_ConvBN(ci, co, 3), self.act, nn.Dropout2d(), _ConvBN(co, co, 3))
        self.short = nn.Identity() if ci == co else _ConvBN(ci, co, 1)

    def forward(self, x):
        return self.act(self.main(x) + self.short(x))


def _fill(x, valid):
    n, c, h, w = x.shape
    y = F.max_pool2d(_pad(x, 1), 3, stride=1)
    y[valid] = x[valid]
    known = (y >= 0).any(1, keepdim=True).expand_as(y).to(y.dtype)
    mu = ((y * known).sum(3) / known.sum(3)).reshape(n, c, h, 1).tile(1, 1, 1, w)
    s2 = (((y - mu) ** 2 * known).sum(3) / known.sum(3)).reshape(n, c, h, 1).tile(1, 1, 1, w)
    unknown = known == 0
    y[unknown] = (mu + s2.sqrt())[unknown]
    lap = 0.125 * torch.tensor([[1.0, 1.0, 1.0], [1.0, -8.0, 1.0], [1.0, 1.0, 1.0]]).reshape(1, 1, 3, 3).tile(c, 1, 1, 1)
    y = F.avg_pool2d(_pad(y + F.conv2d(_pad(y, 1), lap, groups=c).relu(), 2), 5, stride=1)
    y[valid] = x[valid]
    return y


class PublishedShapeLiSnowNet(nn.Module):
    def __init__(self, c0: int = 8) -> None:
        super().__init__()
        dwt, idwt = _Lambda(_dwt), _Lambda(_idwt)
        self.enc = nn.ModuleList([nn.Sequential(_Res(3, c0), _Res(c0, c0))] + [
            nn.Sequential(dwt, _Res(4 * c0 * 2 ** (k - 1), c0 * 2 ** k), _Res(c0 * 2 ** k, c0 * 2 ** k)) for k in range(1, 5)])
        self.dec4 = nn.Sequential(_ConvBN(16 * c0, 32 * c0, 1), idwt)
        self.dec = nn.ModuleList([nn.Sequential(_Res(c0 * 2 ** k, c0 * 2 ** k), _Res(c0 * 2 ** k, 4 * c0 * 2 ** (k - 1)), idwt)
                                  for k in (3, 2, 1)])
        self.dec0 = nn.Sequential(_Res(c0, c0), _Res(c0, c0), nn.Conv2d(c0, 2, 1))

    def forward(self, x):
        valid = (x >= 0).any(1, keepdim=True).expand_as(x)
        x = _fill(x, valid)
        f = [self.enc[0](torch.cat([x, valid[:, :1].to(x.dtype)], 1))]
        for k in range(1, 5):
            f.append(self.enc[k](f[-1]))
        y = self.dec4(f[4])
        for blk, skip in zip(self.dec, (f[3], f[2], f[1]), strict=True):
            y = blk(y + skip)
        return valid, self.dec0(y + f[0]) + x


def build() -> PublishedShapeLiSnowNet:
    """The model in eval mode; raises if its parameter count is not the published model's."""
    torch.manual_seed(0)
    m = PublishedShapeLiSnowNet().eval()
    n = sum(p.numel() for p in m.parameters())
    if n != PUBLISHED_PARAMETERS:
        raise AssertionError(f"published-shape LiSnowNet has {n} parameters, expected {PUBLISHED_PARAMETERS}")
    return m
