"""The LiSnowNet model: architecture records, building a network from one, checkpoint loading.

One home for what the filter (inference) and the trainer both need, laid out like
:mod:`liornet.model`; the network is in :mod:`snowbench.filters.lisnownet.networks`, the loss in
:mod:`snowbench.filters.lisnownet.losses` and the inference copy in
:mod:`snowbench.filters.lisnownet.inference`. Their public names are re-exported here (the
import path of earlier versions). Imports torch.
"""

from __future__ import annotations

import torch
from snowbench.filters.lisnownet.inference import inference_model, pad_circular_reflect_once, residual_image
from snowbench.filters.lisnownet.losses import (
    flip_cat,
    fourier_sparsity,
    haar_sparsity,
    lisnownet_loss,
    loss_weight_w1,
    row_centre,
)
from snowbench.filters.lisnownet.networks import (
    ConvBN,
    HaarDWT,
    HaarIDWT,
    LiSnowNetModel,
    ResidualBlock,
    haar_dwt,
    haar_idwt,
    model_arch,
    pad_circular_reflect,
    prefill_empty,
)

from snowbench.errors import InputError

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
    "pad_circular_reflect_once",
    "is_official_state_dict",
    "official_to_snowbench_state",
    "load_lisnownet_checkpoint",
    "load_model",
]


def build_model(arch: dict) -> LiSnowNetModel:
    """A model from an architecture record (:func:`model_arch`)."""
    if arch.get("model") != "lisnownet" or int(arch.get("levels", 4)) != 4:
        raise InputError(f"not a LiSnowNet architecture record: {arch!r}")
    return LiSnowNetModel(c0=int(arch["c0"]), in_channels=int(arch["in_channels"]), dropout=float(arch.get("dropout", 0.5)))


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
