"""LiSnowNet inference: the eval-only inference copy and the residual of one image (imports torch).

The filter (:mod:`snowbench.filters.lisnownet.filter`) runs these; the network is
:mod:`snowbench.filters.lisnownet.networks`.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F
from snowbench.filters.lisnownet.networks import ConvBN, LiSnowNetModel, ResidualBlock
from torch import nn

from snowbench.errors import InputError

__all__ = ["pad_circular_reflect_once", "inference_model", "residual_image"]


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
