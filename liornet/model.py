"""The LIORNet model: its architecture record, the trainable module and checkpoint loading.

One home for what the filter (inference) and the trainer both need, so neither imports the
other. torch is imported inside the functions: ``import liornet.model`` stays light.
"""

from __future__ import annotations

__all__ = ["ARCH_VERSION", "BACKENDS", "EXPORTED", "make_arch", "LIORNetModule", "load_model"]

ARCH_VERSION = 1  # bumped when the architecture record or the module layout changes

#: Inference backends (:mod:`liornet.inference`); the first is the default.
BACKENDS = ("torch", "torch-reference", "torch-bf16", "onnxruntime", "openvino", "openvino-int8")
#: The backends run from an ONNX export (:mod:`snowbench.nn.backends`), the last of them int8.
EXPORTED = ("onnxruntime", "openvino", "openvino-int8")


def make_arch(backbone: str, base_channels: int, deep_supervision: bool) -> dict:
    """The architecture record a checkpoint must match."""
    from liornet.data import IN_CHANNELS

    return {"model": "liornet", "version": ARCH_VERSION, "backbone": backbone, "in_channels": IN_CHANNELS,
            "base_channels": int(base_channels), "deep_supervision": bool(deep_supervision)}


def LIORNetModule(arch: dict, lambdas=(1, 1, 1, 1, 1), alpha=1.0, beta=1.0, gamma=1.0,
                  t_int=1.0 / 255.0, t_range_m=1.0, t_ground_m=0.05):
    """``nn.Module`` with ``.net`` (the backbone) and ``.criterion`` (the loss with log sigma),
    so that one optimizer and one checkpoint cover both."""
    from torch import nn

    from liornet.losses import LIORNetLoss
    from liornet.networks import build_network

    m = nn.Module()
    m.net = build_network(arch["backbone"], arch["in_channels"], arch["base_channels"], arch["deep_supervision"])
    m.criterion = LIORNetLoss(lambdas=lambdas, alpha=alpha, beta=beta, gamma=gamma, t_int=t_int,
                              t_range=t_range_m, t_ground=t_ground_m)
    return m


def load_model(path, *, backbone: str | None = None, base_channels: int | None = None,
               deep_supervision: bool | None = None):
    """Load a LIORNet checkpoint (``weights_only=True``) and return ``(net, checkpoint)``.

    The architecture is read from the file; where ``backbone`` / ``base_channels`` /
    ``deep_supervision`` are given they must match it, else
    :class:`snowbench.nn.CheckpointError` names the file and the differences.
    """
    from snowbench.nn.checkpoint import CheckpointError, load_checkpoint, load_state_into

    ckpt = load_checkpoint(path)
    arch = ckpt.arch
    if arch.get("model") != "liornet":
        raise CheckpointError(f"checkpoint {ckpt.path}: not a LIORNet checkpoint (model {arch.get('model')!r})")
    try:
        expected = make_arch(backbone or arch["backbone"],
                             arch["base_channels"] if base_channels is None else base_channels,
                             arch["deep_supervision"] if deep_supervision is None else deep_supervision)
    except KeyError as exc:
        raise CheckpointError(f"checkpoint {ckpt.path}: architecture record lacks {exc}") from None
    ckpt = load_checkpoint(path, expected)
    module = LIORNetModule(expected)
    load_state_into(module, ckpt)
    module.eval()
    return module.net, ckpt
