"""The one ``--resume`` convention of every ``snowbench train METHOD`` (torch-free, so that a
trainer's ``--help`` does not import torch).

``--resume CKPT`` continues from checkpoint CKPT, as ``snowbench run --resume RUN_DIR``
continues a run; a bare ``--resume`` continues from ``--out`` when that file exists (time-boxed
sessions rerun the same command). Training goes on writing ``--out``.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["RESUME_HELP", "add_resume_option", "resume_source"]

RESUME_HELP = ("continue training from checkpoint CKPT (one written by --out); without CKPT: from --out if that "
               "file exists, else start afresh. Training goes on writing --out")


def add_resume_option(parser) -> None:
    """``--resume [CKPT]`` on an argparse parser (dest ``resume``: None, ``""`` or the path)."""
    parser.add_argument("--resume", nargs="?", const="", default=None, metavar="CKPT", help=RESUME_HELP)


def resume_source(resume: str | None, out) -> Path | None:
    """The checkpoint to continue from, or None to start afresh.

    ``resume``: None (no ``--resume``), ``""`` (bare ``--resume``: ``out`` when that file exists)
    or a path, which must be a file (``FileNotFoundError`` naming it otherwise).
    """
    if resume is None:
        return None
    if resume == "":
        return Path(out) if out is not None and Path(out).is_file() else None
    if not Path(resume).is_file():
        raise FileNotFoundError(f"--resume {resume}: no checkpoint file there")
    return Path(resume)
