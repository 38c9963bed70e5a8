"""Tiny, randomly initialised checkpoints of the learned filters, for tests of behaviour that
does not depend on the weights (the conformance kit): a forward costs milliseconds instead of a
full-width published-size network's second. The shipped weights keep their own, fewer tests."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

_DIR: Path | None = None


def _folder() -> Path:
    global _DIR
    if _DIR is None:
        _DIR = Path(tempfile.mkdtemp(prefix="snowbench-tinynets-"))
        atexit.register(shutil.rmtree, _DIR, True)
    return _DIR


def lisnownet_tiny() -> dict:
    """Keyword arguments of a LiSnowNet with a c0 = 2 network on a 256-column image."""
    import torch
    from snowbench.filters.lisnownet.model import LiSnowNetModel

    from snowbench.nn.checkpoint import save_checkpoint

    path = _folder() / "lisnownet-c0-2.pt"
    if not path.exists():
        torch.manual_seed(0)
        m = LiSnowNetModel(c0=2)
        save_checkpoint(path, m, arch=m.arch(), extra={"dataset": "none (random weights, tests only)"})
    return {"weights": str(path), "width": 256}


def liornet_tiny() -> dict:
    """Keyword arguments of a LIORNet with a 4-channel U-Net (no deep supervision) on 256 columns."""
    import torch

    from liornet.model import LIORNetModule, make_arch
    from snowbench.nn.checkpoint import save_checkpoint

    path = _folder() / "liornet-unet-4.pt"
    if not path.exists():
        torch.manual_seed(0)
        arch = make_arch("unet", 4, False)
        save_checkpoint(path, LIORNetModule(arch), arch=arch, extra={"dataset": "none (random weights, tests only)"})
    return {"weights": str(path), "width": 256}


TINY = {"lisnownet": lisnownet_tiny, "liornet": liornet_tiny}
