"""LiSnowNet network and self-supervised loss in PyTorch (imports torch; loaded only on use).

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

import copy
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from snowbench.errors import ConfigError, InputError

__all__ = [
    "haar_dwt",
    "haar_idwt",
    "HaarDWT",
    "HaarIDWT",
    "pad_circular_reflect",
    "ConvBN",
    "ResidualBlock",
    "prefill_empty",
    "LiSnowNetModel",
    "model_arch",
    "build_model",
    "row_centre",
    "flip_cat",
    "haar_sparsity",
    "fourier_sparsity",
    "lisnownet_loss",
    "loss_weight_w1",
    "residual_image",
    "inference_model",
    "is_official_state_dict",
    "official_to_snowbench_state",
    "load_lisnownet_checkpoint",
    "load_model",
]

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


def build_model(arch: dict) -> LiSnowNetModel:
    """A model from an architecture record (:func:`model_arch`)."""
    if arch.get("model") != "lisnownet" or int(arch.get("levels", 4)) != 4:
        raise InputError(f"not a LiSnowNet architecture record: {arch!r}")
    return LiSnowNetModel(c0=int(arch["c0"]), in_channels=int(arch["in_channels"]), dropout=float(arch.get("dropout", 0.5)))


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


# ---- inference copy ----------------------------------------------------------------------
def pad_circular_reflect_once(x: torch.Tensor, pad: int) -> torch.Tensor:
    """The same values as ``pad_circular_reflect(x, pad, pad)``, written with one copy of ``x``."""
    b, c, h, w = x.shape
    if pad == 0:
        return x
    if not 0 < pad < h:
        raise InputError(f"pad_circular_reflect_once(): reflect padding {pad} needs more than {pad} rows, got {h}")
    cl = x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last)
    out = torch.empty((b, c, h + 2 * pad, w + 2 * pad), dtype=x.dtype, device=x.device,
                      memory_format=torch.channels_last if cl else torch.contiguous_format)
    out[:, :, pad:pad + h, pad:pad + w] = x
    out[:, :, pad:pad + h, :pad] = x[:, :, :, w - pad:]   # circular in azimuth
    out[:, :, pad:pad + h, pad + w:] = x[:, :, :, :pad]
    for k in range(pad):                                   # reflect in elevation (edge row not repeated)
        out[:, :, pad - 1 - k] = out[:, :, pad + 1 + k]
        out[:, :, pad + h + k] = out[:, :, pad + h - 2 - k]
    return out


class _FusedConvBN(nn.Module):
    """:class:`ConvBN` in eval mode with the BatchNorm folded into the convolution's weights and bias."""

    def __init__(self, m: ConvBN) -> None:
        super().__init__()
        from torch.nn.utils.fusion import fuse_conv_bn_eval

        self.pad = m.pad
        self.conv = fuse_conv_bn_eval(m.conv, m.bn)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(pad_circular_reflect_once(x, self.pad))


class _FusedResidualBlock(nn.Module):
    """:class:`ResidualBlock` in eval mode: BatchNorm folded, no dropout (identity in eval), ReLU and sum in place."""

    def __init__(self, m: ResidualBlock) -> None:
        super().__init__()
        self.conv1 = _FusedConvBN(m.main[0])
        self.conv2 = _FusedConvBN(m.main[3])
        self.shortcut = None if isinstance(m.shortcut, nn.Identity) else _FusedConvBN(m.shortcut)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv2(F.relu(self.conv1(x), inplace=True))
        y += x if self.shortcut is None else self.shortcut(x)
        return F.relu(y, inplace=True)


def _fuse(module: nn.Module) -> None:
    for name, child in module.named_children():
        if isinstance(child, ResidualBlock):
            setattr(module, name, _FusedResidualBlock(child))
        elif isinstance(child, ConvBN):
            setattr(module, name, _FusedConvBN(child))
        else:
            _fuse(child)


def inference_model(model: LiSnowNetModel) -> LiSnowNetModel:
    """An eval-only copy of ``model`` for inference (the original is untouched).

    BatchNorm is folded into each convolution (``torch.nn.utils.fusion.fuse_conv_bn_eval``),
    dropout (identity in eval mode) is dropped, ReLU and the residual sums run in place, and
    each padding is one copy instead of two. Same function as ``model.eval()``; the values
    differ by float rounding only (folding reorders the arithmetic).
    """
    inf = copy.deepcopy(model).eval()
    _fuse(inf)
    for p in inf.parameters():
        p.requires_grad_(False)
    return inf


# ---- inference helper --------------------------------------------------------------------
def residual_image(model: LiSnowNetModel, image: np.ndarray, device: str | torch.device = "cpu") -> np.ndarray:
    """Residual (y - x) of one image (C, H, W) float32 -> (C, H, W) float32, zero at empty pixels.

    Runs in eval mode (dropout off, BatchNorm running statistics) under ``torch.inference_mode``;
    synchronises CUDA before returning so timings of the caller are honest.
    """
    model.eval()
    with torch.inference_mode():
        x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))[None].to(device)  # (1, C, H, W)
        valid, y = model(x)
        res = ((y - x) * valid.to(y.dtype))[0]
        if res.is_cuda:
            torch.cuda.synchronize()
        return res.cpu().numpy()


# ---- checkpoints of the official code ----------------------------------------------------
# The official train.py (umautobots/lisnownet) saves ``torch.save(model.state_dict(), "NNNN.pth")``
# of an ``nn.DataParallel(MWCNN())``: a flat dict of tensors with keys such as
# ``module.enc0.0.main_block.0.conv.weight``. The modules are laid out as here, under other
# names: ``encK``/``decK`` -> ``enc.K``/``dec.K`` and ``main_block`` -> ``main``.
_OFFICIAL_FIRST_KEY = "enc0.0.main_block.0.conv.weight"


def is_official_state_dict(obj) -> bool:
    """True for a flat tensor dict in the key layout of the official ``train.py``."""
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        return False
    return any(str(k).removeprefix("module.") == _OFFICIAL_FIRST_KEY for k in obj)


def official_to_snowbench_state(state: dict) -> dict:
    """Rename an official state dict's keys to :class:`LiSnowNetModel`'s (tensors unchanged)."""
    import re

    out = {}
    for k, v in state.items():
        k = str(k).removeprefix("module.")
        k = re.sub(r"^(enc|dec)(\d)\.", r"\1.\2.", k)
        out[k.replace(".main_block.", ".main.")] = v
    return out


def load_lisnownet_checkpoint(path):
    """A :class:`snowbench.nn.checkpoint.Checkpoint` from a snowbench or an official checkpoint file.

    Official files (``logs/wads_alpha=5.5/0020.pth`` of umautobots/lisnownet, a state dict) are
    read with ``torch.load(weights_only=True)`` and converted: keys renamed, ``c0`` taken from
    the first convolution, ``arch`` = :func:`model_arch` (2 input channels, dropout 0.5). Every
    other file goes to :func:`snowbench.nn.checkpoint.load_checkpoint`, whose one-line
    ``CheckpointError`` names the file for anything it cannot use.
    """
    from pathlib import Path

    from snowbench.nn.checkpoint import Checkpoint, CheckpointError, load_checkpoint, torch_load_quiet

    p = Path(path)
    try:
        obj = torch_load_quiet(p)
    except Exception:  # noqa: BLE001 - load_checkpoint below reports missing/corrupt/truncated files
        return load_checkpoint(p)
    if not is_official_state_dict(obj):
        return load_checkpoint(p)
    state = official_to_snowbench_state(obj)
    w0 = state.get(_OFFICIAL_FIRST_KEY.replace("enc0.", "enc.0.").replace(".main_block.", ".main."))
    if w0.ndim != 4 or w0.shape[1] != 3:
        raise CheckpointError(f"checkpoint {p}: official LiSnowNet layout but its first convolution has shape "
                              f"{tuple(w0.shape)}; expected (c0, 3, 3, 3) (2 input channels + validity)")
    return Checkpoint(path=p, arch=model_arch(c0=int(w0.shape[0])), state_dict=state, epoch=0,
                      extra={"source": "official train.py checkpoint (umautobots/lisnownet), converted on load"})


def load_model(path, *, in_channels: int = 2) -> tuple[LiSnowNetModel, object]:
    """Load a LiSnowNet checkpoint (snowbench or official, see :func:`load_lisnownet_checkpoint`)
    and return ``(model, checkpoint)``, the model with the file's weights, in eval mode, on the CPU.

    :class:`snowbench.nn.checkpoint.CheckpointError` names the file when it is not a LiSnowNet
    with ``in_channels`` input channels or its weights do not fit the recorded architecture.
    """
    from snowbench.nn.checkpoint import CheckpointError, load_state_into

    ckpt = load_lisnownet_checkpoint(path)
    arch = ckpt.arch
    if arch.get("model") != "lisnownet" or int(arch.get("in_channels", -1)) != in_channels:
        raise CheckpointError(f"checkpoint {path}: architecture mismatch: {arch!r} is not a {in_channels}-channel LiSnowNet")
    try:
        model = build_model(arch)
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path}: architecture mismatch: {exc}") from None
    load_state_into(model, ckpt)
    model.eval()
    return model, ckpt
