"""The one ``--resume`` convention of every ``snowbench train METHOD`` (torch-free, so that a
trainer's ``--help`` does not import torch).

``--resume CKPT`` continues from checkpoint CKPT, as ``snowbench run --resume RUN_DIR``
continues a run; a bare ``--resume`` continues from ``--out`` when that file exists (time-boxed
sessions rerun the same command). Training goes on writing ``--out``.
"""

from __future__ import annotations

from pathlib import Path

from snowbench.errors import ConfigError

__all__ = ["RESUME_HELP", "add_resume_option", "resume_source", "resume_path", "continue_into"]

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


def resume_path(resume, out) -> Path | None:
    """The function-API form used by every trainer's ``train(..., resume=)``: ``False``/None
    (start afresh), ``True`` (continue from ``out`` when that file exists; ``out`` is required)
    or a checkpoint path (``FileNotFoundError`` naming it when it is not a file)."""
    if resume is None or resume is False:
        return None
    if resume is True:
        if out is None:
            raise ConfigError("resume=True continues from out, so it needs out (a checkpoint path)")
        return resume_source("", out)
    return resume_source(str(resume), out)


def continue_into(resume_from, out) -> None:
    """Copy checkpoint ``resume_from`` to ``out`` (atomically) when they are different files, so
    that ``out`` holds the continued training even when no epoch is left to run."""
    if resume_from is None or out is None or Path(resume_from).resolve() == Path(out).resolve():
        return
    import shutil

    from snowbench.results import atomic_path

    with atomic_path(out) as tmp:
        shutil.copyfile(resume_from, tmp)
