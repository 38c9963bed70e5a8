"""The model record: architecture, building a network from it, loading a checkpoint.

What the filter and the trainer both need, so neither imports the other.
"""

from __future__ import annotations

ARCH_VERSION = 1


def make_arch(hidden: int = 4) -> dict:
    """The architecture record every checkpoint carries (and is compared on load)."""
    return {"model": "toylearned", "version": ARCH_VERSION, "in_features": 3, "hidden": int(hidden)}


def build_network(arch: dict):
    from toylearned.networks import PointMLP

    return PointMLP(arch["in_features"], arch["hidden"])


def load_model(path):
    """(network in eval mode, checkpoint) of a weights file; CheckpointError names a bad file."""
    from snowbench.nn.checkpoint import CheckpointError, load_checkpoint, load_state_into

    ckpt = load_checkpoint(path)
    if ckpt.arch.get("model") != "toylearned":
        raise CheckpointError(f"checkpoint {path}: not a toylearned network ({ckpt.arch!r})")
    net = build_network(ckpt.arch)
    load_state_into(net, ckpt)
    return net.eval(), ckpt
