"""The LiSnowNet network in PyTorch (imports torch; loaded only on use).

Paper: M.-Y. Yu, R. Vasudevan, M. Johnson-Roberson, "LiSnowNet: Real-time Snow Removal for
LiDAR Point Clouds", IROS 2022, doi:10.1109/IROS47612.2022.9982248.
Official code: https://github.com/umautobots/lisnownet (``tools/models.py``, ``tools/losses.py``,
``tools/utils.py``, ``train.py``), the authority for the details below. This is an independent
reimplementation written from those facts (docs/sources.md#lisnownet).

Architecture (a modified MWCNN, c0 = 8)
---------------------------------------
input  x: (B, 2, H, W) = cbrt(range), cbrt(intensity/255); empty pixels -1
prefill: parameter-free in-painting of empty pixels (:func:`prefill_empty`), then the validity
         mask is appended -> (B, 3, H, W)
enc0   : ResidualBlock(3 -> c0), ResidualBlock(c0 -> c0)                       (H,    W)
enc1..4: HaarDWT (4x channels, half size), ResidualBlock(4 c_{k-1} -> c_k), ResidualBlock(c_k -> c_k)
         with c_k = c0 * 2^k = 16, 32, 64, 128                                  (H/2^k, W/2^k)
dec4   : ConvBN 1x1 (c4 -> 4 c3), inverse Haar                                  (H/8, W/8)
dec3..1: ResidualBlock(c_k -> c_k), ResidualBlock(c_k -> 4 c_{k-1}), inverse Haar, input = previous + skip f_k
dec0   : ResidualBlock(c0 -> c0) x 2, Conv 1x1 (c0 -> 2, with bias)
output : y = dec0(. + f0) + prefilled x
ResidualBlock(ci, co) = ReLU(ConvBN3x3(ci, co) -> ReLU -> Dropout2d(0.5) -> ConvBN3x3(co, co)
                             + shortcut), shortcut = identity (ci == co) or ConvBN1x1(ci, co).
All convolutions are bias-free and pad circularly in azimuth (width) and by reflection in
elevation (height).

H and W must be multiples of 16 (four Haar levels); the loss further needs (W/2) to be a
multiple of 2^(floor(log2(2H)) - 2) (64 columns for H = 64).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from snowbench.errors import InputError

__all__ = ["haar_dwt", "haar_idwt", "HaarDWT", "HaarIDWT", "pad_circular_reflect", "ConvBN", "ResidualBlock",
           "prefill_empty", "LiSnowNetModel", "model_arch"]

# Orthonormal 2-D Haar basis over the 2x2 block (a, b; c, d) in order (a, b, c, d):
# LL, row difference (top - bottom), column difference (left - right), diagonal.
_HAAR = 0.5 * torch.tensor(
    [[1.0, 1.0, 1.0, 1.0],
     [1.0, 1.0, -1.0, -1.0],
     [1.0, -1.0, 1.0, -1.0],
     [1.0, -1.0, -1.0, 1.0]]
)  # (4, 4) float32, symmetric and orthogonal: its own inverse


# ---- Haar wavelets -----------------------------------------------------------------------
def haar_dwt(x: torch.Tensor) -> torch.Tensor:
    """One level of the 2-D Haar transform: (B, C, H, W) -> (B, 4C, H/2, W/2).

    Output channels are sub-band major: ``[LL(C), LH(C), HL(C), HH(C)]`` (channel s*C + c), the
    layout LiSnowNet's encoder and loss expect (``y[:, :C]`` is the low-pass band). Orthonormal:
    :func:`haar_idwt` inverts it exactly and energy is preserved.
    """
    b, c, h, w = x.shape
    if h % 2 or w % 2:
        raise InputError(f"haar_dwt(): height and width must be even, got {h}x{w}")
    blocks = F.pixel_unshuffle(x, 2).reshape(b, c, 4, h // 2, w // 2)  # (B, C, 4, H/2, W/2), k = 2*i + j
    y = torch.einsum("sk,bckhw->bschw", _HAAR.to(x.dtype).to(x.device), blocks)  # (B, 4, C, H/2, W/2)
    return y.reshape(b, 4 * c, h // 2, w // 2)


def haar_idwt(y: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`haar_dwt`: (B, 4C, H, W) -> (B, C, 2H, 2W)."""
    b, c4, h, w = y.shape
    if c4 % 4:
        raise InputError(f"haar_idwt(): channel count must be a multiple of 4, got {c4}")
    c = c4 // 4
    bands = y.reshape(b, 4, c, h, w)
    blocks = torch.einsum("sk,bschw->bckhw", _HAAR.to(y.dtype).to(y.device), bands)  # (B, C, 4, H, W)
    return F.pixel_shuffle(blocks.reshape(b, 4 * c, h, w), 2)


class HaarDWT(nn.Module):
    """Module form of :func:`haar_dwt` (no parameters)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return haar_dwt(x)


class HaarIDWT(nn.Module):
    """Module form of :func:`haar_idwt` (no parameters)."""

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        return haar_idwt(y)


# ---- padding, convolutions, blocks -------------------------------------------------------
def pad_circular_reflect(x: torch.Tensor, pad_w: int, pad_h: int) -> torch.Tensor:
    """Pad (B, C, H, W): circular by ``pad_w`` in azimuth (a sweep is periodic), reflect by ``pad_h`` in elevation."""
    if pad_w:
        x = F.pad(x, (pad_w, pad_w, 0, 0), mode="circular")
    if pad_h:
        x = F.pad(x, (0, 0, pad_h, pad_h), mode="reflect")
    return x


class ConvBN(nn.Module):
    """Bias-free k x k convolution with circular/reflect padding, then BatchNorm."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        self.pad = kernel_size // 2
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, padding=0, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(self.conv(pad_circular_reflect(x, self.pad, self.pad)))


class ResidualBlock(nn.Module):
    """ReLU(ConvBN3 -> ReLU -> Dropout2d -> ConvBN3  +  identity or ConvBN1 shortcut)."""

    def __init__(self, in_channels: int, out_channels: int, dropout: float = 0.5) -> None:
        super().__init__()
        self.main = nn.Sequential(
            ConvBN(in_channels, out_channels, 3),
            nn.ReLU(),
            nn.Dropout2d(dropout),
            ConvBN(out_channels, out_channels, 3),
        )
        self.shortcut = nn.Identity() if in_channels == out_channels else ConvBN(in_channels, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.main(x) + self.shortcut(x))


# ---- parameter-free pre-fill -------------------------------------------------------------
_LAPLACIAN = 0.125 * torch.tensor([[1.0, 1.0, 1.0], [1.0, -8.0, 1.0], [1.0, 1.0, 1.0]])  # (3, 3)


def _laplacian(x: torch.Tensor) -> torch.Tensor:
    c = x.shape[1]
    k = _LAPLACIAN.to(x.dtype).to(x.device).reshape(1, 1, 3, 3).expand(c, 1, 3, 3)
    return F.conv2d(pad_circular_reflect(x, 1, 1), k, groups=c)


def prefill_empty(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """In-paint empty pixels of a range image without parameters (LiSnowNet ``Fill2d``).

    ``x`` (B, C, H, W) with empty pixels < 0; ``valid`` (B, 1, H, W) bool.

    1. circular 3x3 max-pool; valid pixels keep their own values;
    2. pixels still empty get their row's mean + standard deviation over the non-empty pixels
       (per channel, population std);
    3. add relu(8-neighbour Laplacian), then a circular 5x5 average;
    4. restore the valid pixels.

    A row with no non-empty pixel at all (possible in narrow crops) is filled with 0 instead of
    the official code's 0/0 = NaN (deviation, documented).
    """
    validc = valid.expand_as(x)
    y = F.max_pool2d(pad_circular_reflect(x, 1, 1), 3, stride=1)
    y = torch.where(validc, x, y)
    known = (y >= 0).any(1, keepdim=True).expand_as(y)  # (B, C, H, W) after the max-pool
    kf = known.to(y.dtype)
    cnt = kf.sum(-1, keepdim=True).clamp_min(1.0)  # (B, C, H, 1)
    mu = (y * kf).sum(-1, keepdim=True) / cnt
    var = (((y - mu) ** 2) * kf).sum(-1, keepdim=True) / cnt
    y = torch.where(known, y, (mu + var.sqrt()).expand_as(y))
    y = y + F.relu(_laplacian(y))
    y = F.avg_pool2d(pad_circular_reflect(y, 2, 2), 5, stride=1)
    return torch.where(validc, x, y)


# ---- the network -------------------------------------------------------------------------
def model_arch(c0: int = 8, in_channels: int = 2, dropout: float = 0.5) -> dict:
    """The architecture record stored in checkpoints (and compared on load)."""
    return {"model": "lisnownet", "c0": int(c0), "in_channels": int(in_channels), "levels": 4, "dropout": float(dropout)}


class LiSnowNetModel(nn.Module):
    """The modified MWCNN of LiSnowNet (see the module docstring).

    ``forward(x)`` takes (B, in_channels, H, W) with empty pixels < 0 and returns
    ``(valid, y)``: ``valid`` (B, 1, H, W) bool and the reconstruction ``y`` (B, in_channels, H, W).
    """

    def __init__(self, c0: int = 8, in_channels: int = 2, dropout: float = 0.5) -> None:
        super().__init__()
        self.c0, self.in_channels, self.dropout = int(c0), int(in_channels), float(dropout)
        ch = [c0 * 2**k for k in range(5)]  # 8, 16, 32, 64, 128
        p = dropout
        enc = [nn.Sequential(ResidualBlock(in_channels + 1, ch[0], p), ResidualBlock(ch[0], ch[0], p))]
        for k in range(1, 5):
            enc.append(nn.Sequential(HaarDWT(), ResidualBlock(4 * ch[k - 1], ch[k], p), ResidualBlock(ch[k], ch[k], p)))
        self.enc = nn.ModuleList(enc)
        dec = [nn.Sequential(ResidualBlock(ch[0], ch[0], p), ResidualBlock(ch[0], ch[0], p), nn.Conv2d(ch[0], in_channels, 1))]
        for k in range(1, 4):
            dec.append(nn.Sequential(ResidualBlock(ch[k], ch[k], p), ResidualBlock(ch[k], 4 * ch[k - 1], p), HaarIDWT()))
        dec.append(nn.Sequential(ConvBN(ch[4], 4 * ch[3], 1), HaarIDWT()))
        self.dec = nn.ModuleList(dec)  # dec[k] undoes level k

    def arch(self) -> dict:
        return model_arch(self.c0, self.in_channels, self.dropout)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, h, w = x.shape
        if c != self.in_channels:
            raise InputError(f"LiSnowNet: expected {self.in_channels} input channels, got {c}")
        if h % 16 or w % 16:
            raise InputError(f"LiSnowNet: image height and width must be multiples of 16, got {h}x{w}")
        valid = (x >= 0).any(1, keepdim=True)  # (B, 1, H, W) bool
        xf = prefill_empty(x, valid)
        f = [self.enc[0](torch.cat([xf, valid.to(x.dtype)], 1))]
        for k in range(1, 5):
            f.append(self.enc[k](f[-1]))
        y = self.dec[4](f[4])
        for k in (3, 2, 1):
            y = self.dec[k](y + f[k])
        y = self.dec[0](y + f[0]) + xf
        return valid, y
