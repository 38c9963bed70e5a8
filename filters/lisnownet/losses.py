"""LiSnowNet's self-supervised loss (imports torch).

Official code: ``tools/losses.py`` and ``train.py`` of https://github.com/umautobots/lisnownet
(docs/sources.md#lisnownet): loss = w1 [beta L_DWT + (1 - beta) L_FFT] + (1 - w1) L_res with
w1 = (2^alpha - 1) / 2^alpha.
"""

from __future__ import annotations

import math

import torch
from snowbench.filters.lisnownet.networks import haar_dwt

from snowbench.errors import ConfigError, InputError

__all__ = ["row_centre", "flip_cat", "haar_sparsity", "fourier_sparsity", "lisnownet_loss", "loss_weight_w1"]


# ---- self-supervised loss ----------------------------------------------------------------
def loss_weight_w1(alpha: float) -> float:
    """w1 = (2^alpha - 1) / 2^alpha, the weight of the sparsity terms (alpha 5.5 WADS, 5.0 CADC)."""
    if not alpha > 1.0:
        raise ConfigError(f"LiSnowNet loss: alpha must be > 1 (train.py asserts it), got {alpha!r}")
    return (2.0**alpha - 1.0) / 2.0**alpha


def row_centre(y: torch.Tensor) -> torch.Tensor:
    """Subtract each row's mean over the width (azimuth), per channel: (B, C, H, W)."""
    return y - y.mean(dim=-1, keepdim=True)


def flip_cat(y: torch.Tensor) -> torch.Tensor:
    """Checkerboard split and vertical flip-concatenation: (B, C, H, W) -> (B, C, 2H, W/2).

    The first half holds the pixels with (row + col) odd, the second the pixels with
    (row + col) even, flipped upside down, each row keeping its column order (LiSnowNet
    ``utils.flip_cat``). The flip puts the two halves' top rows next to each other at the seam.
    """
    b, c, h, w = y.shape
    if w % 2:
        raise InputError(f"flip_cat(): width must be even, got {w}")
    pairs = y.reshape(b, c, h, w // 2, 2)
    even_col, odd_col = pairs[..., 0], pairs[..., 1]  # (B, C, H, W/2)
    odd_row = (torch.arange(h, device=y.device) % 2 == 1).reshape(1, 1, h, 1)
    first = torch.where(odd_row, even_col, odd_col)   # (row + col) odd
    second = torch.where(odd_row, odd_col, even_col)  # (row + col) even
    return torch.cat([first, second.flip(2)], dim=2)


def haar_sparsity(y: torch.Tensor, levels: int | None = None) -> torch.Tensor:
    """Wavelet sparsity: sum_k mean|detail coefficients at level k| / 4^k.

    ``levels`` defaults to floor(log2 H) - 2. The low-pass band is halved before the next level
    (keeps its magnitude, as the official ``dwt_loss``).
    """
    h, w = y.shape[-2:]
    if levels is None:
        levels = int(math.floor(math.log2(h))) - 2
    if levels < 1:
        raise InputError(f"haar_sparsity(): image height {h} is too small for a wavelet level")
    if h % 2**levels or w % 2**levels:
        raise InputError(f"haar_sparsity(): {h}x{w} image is not divisible by 2^{levels} "
                         f"(pick a crop width that is a multiple of {2 ** (levels + 1)})")
    loss = y.new_zeros(())
    low = y
    for k in range(levels):
        bands = haar_dwt(low)
        c = bands.shape[1] // 4
        loss = loss + bands[:, c:].abs().mean() / 4**k
        low = 0.5 * bands[:, :c]
    return loss


def fourier_sparsity(y: torch.Tensor) -> torch.Tensor:
    """Fourier sparsity: mean of log1p|Re| and log1p|Im| over all rfft2 (ortho) coefficients.

    The official ``fft_loss`` concatenates real and (flipped) imaginary parts, fft-shifts and
    takes ``abs().log1p().mean()``: the absolute value is taken of real and imaginary parts
    *separately* (not the complex modulus), and shift/flip only permute entries, so they do not
    change the mean. The formula log1p|rfft2(y)| would take the complex modulus; the official code is followed here.
    """
    z = torch.fft.rfft2(y, norm="ortho")
    return 0.5 * (z.real.abs().log1p().mean() + z.imag.abs().log1p().mean())


def lisnownet_loss(x: torch.Tensor, y: torch.Tensor, valid: torch.Tensor, *, alpha: float = 5.5,
                   beta: float = 0.5) -> tuple[torch.Tensor, dict]:
    """L = w1 [beta L_DWT + (1 - beta) L_FFT] + (1 - w1) L_res  (labels are never involved).

    ``x`` the input image (B, C, H, W) (empty pixels -1), ``y`` the reconstruction, ``valid``
    (B, 1, H, W). The sparsity terms are computed on ``flip_cat(row_centre(y))``; L_res is the
    mean |y - x| over the valid pixels and all channels. Returns ``(loss, parts)`` with the
    float values of ``dwt``, ``fft`` and ``res``.
    """
    if not 0.0 <= beta <= 1.0:
        raise ConfigError(f"LiSnowNet loss: beta must be in [0, 1], got {beta!r}")
    w1 = loss_weight_w1(alpha)
    z = flip_cat(row_centre(y))
    l_dwt = haar_sparsity(z)
    l_fft = fourier_sparsity(z)
    vc = valid.expand_as(y).to(y.dtype)
    l_res = ((y - x).abs() * vc).sum() / vc.sum().clamp_min(1.0)
    loss = w1 * (beta * l_dwt + (1.0 - beta) * l_fft) + (1.0 - w1) * l_res
    return loss, {"dwt": float(l_dwt.detach()), "fft": float(l_fft.detach()), "res": float(l_res.detach())}
