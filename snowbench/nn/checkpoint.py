"""Checkpoint files for learned filters: atomic writes, safe reads, clear errors.

A checkpoint is one ``torch.save`` file holding a plain dict::

    {"format": "snowbench-checkpoint/1",
     "arch": {...},            # JSON-like description of the architecture (c0, channels, ...)
     "state_dict": {...},      # model tensors (on CPU)
     "optimizer": {...}|None,  # optimizer.state_dict(), for resuming
     "scheduler": {...}|None,  # lr_scheduler.state_dict(), for resuming
     "epoch": int,             # epochs completed
     "extra": {...},           # JSON-like facts (seed, loss history, command, dataset, ...)
     "provenance": {"seen": [...]}}  # what it was trained on: snowbench.seen.SeenData dicts

Files are read with ``torch.load(weights_only=True)``, so a checkpoint can never run code, and
``arch``/``extra`` must therefore hold only plain Python values (dict, list, tuple, str, int,
float, bool, None). Every failure (missing, truncated, corrupt, not a snowbench checkpoint,
wrong architecture, wrong tensor keys or shapes, a NaN or infinite value in any floating-point
tensor of the weights, BatchNorm running statistics included) raises :class:`CheckpointError`, a
``ValueError`` with a one-line message that names the file. ``provenance`` is optional
(files written before it existed read back with ``{}``); when present every ``seen`` entry must
be a valid :class:`snowbench.seen.SeenData` dict.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from snowbench.errors import SnowbenchError
from snowbench.results import atomic_path

__all__ = ["CHECKPOINT_FORMAT", "Checkpoint", "CheckpointError", "check_finite", "torch_load_quiet", "save_checkpoint",
           "load_checkpoint", "load_state_into",
           "state_dict_digest", "rewrite_provenance"]

CHECKPOINT_FORMAT = "snowbench-checkpoint/1"
_REQUIRED = ("format", "arch", "state_dict", "epoch")


class CheckpointError(SnowbenchError, ValueError):
    """A checkpoint file is missing, unreadable or does not fit the model; the message names the file."""


@dataclass
class Checkpoint:
    """The contents of a checkpoint file (see the module docstring for the fields)."""

    path: Path
    arch: dict
    state_dict: dict
    epoch: int = 0
    optimizer: dict | None = None
    scheduler: dict | None = None
    extra: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    def seen_data(self) -> tuple:
        """The training data this checkpoint records (:class:`snowbench.seen.SeenData`)."""
        from snowbench.seen import seen_from_provenance

        return seen_from_provenance(self.provenance)


def _check_provenance(provenance: dict | None, where: str) -> dict:
    from snowbench.seen import SeenData

    prov = _plain(dict(provenance or {}))
    try:
        prov["seen"] = [SeenData.from_dict(d).to_dict() for d in prov.get("seen", []) or []]
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {where}: bad provenance ({exc})") from None
    return prov


def _plain(v: Any) -> Any:
    """Normalise JSON-like values for comparison (tuples -> lists, numpy scalars -> Python)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if hasattr(v, "item") and not isinstance(v, torch.Tensor):
        try:
            return v.item()
        except (TypeError, ValueError):
            return v
    return v


def save_checkpoint(
    path,
    model: torch.nn.Module,
    *,
    arch: dict,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    epoch: int = 0,
    extra: dict | None = None,
    provenance: dict | None = None,
) -> Path:
    """Write ``model`` (and optionally optimizer/scheduler state) to ``path`` atomically.

    The file is written to a temporary file in the same folder and moved into place with
    ``os.replace``, so a crash mid-write never leaves a truncated checkpoint under ``path``.
    ``arch`` and ``extra`` must hold only plain Python values (they are read back with
    ``weights_only=True``). ``provenance`` = ``{"seen": [SeenData.to_dict(), ...]}``, what the
    weights were trained on (validated). Returns the path written.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "arch": _plain(dict(arch)),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "scheduler": None if scheduler is None else scheduler.state_dict(),
        "epoch": int(epoch),
        "extra": _plain(dict(extra or {})),
        "provenance": _check_provenance(provenance, str(p)),
    }
    with atomic_path(p) as tmp:  # fsync + rename, the user's umask: never a half-written file
        torch.save(payload, tmp)
    return p


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    if text and text[0].startswith("Weights only load failed"):  # torch's advice to load unsafely is left out
        lines = [t.strip() for t in text[1:] if t.strip()]
        i = next((j for j, t in enumerate(lines) if "WeightsUnpickler error:" in t), None)
        why = (lines[i].split("WeightsUnpickler error:", 1)[1].strip() or (lines[i + 1] if i + 1 < len(lines) else "")) \
            if i is not None else ""
        return f"{type(exc).__name__}: weights_only loading refused it" + (f", {why}" if why else "")
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def torch_load_quiet(path, map_location: str | torch.device = "cpu"):
    """``torch.load(path, weights_only=True)`` without torch's ``UserWarning``s (e.g. "Detected
    pickle protocol 4" for a file written by ``pickle``), which would otherwise print two lines
    before the one-line :class:`CheckpointError` that callers raise for a file they refuse."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return torch.load(path, map_location=map_location, weights_only=True)


def _arch_mismatch(found: dict, expected: dict) -> list[str]:
    found, expected = _plain(found), _plain(expected)
    diffs = []
    for key in sorted(set(found) | set(expected)):
        if key not in found:
            diffs.append(f"{key} missing in file (expected {expected[key]!r})")
        elif key not in expected:
            diffs.append(f"unexpected {key}={found[key]!r}")
        elif found[key] != expected[key]:
            diffs.append(f"{key}={found[key]!r} in file, {expected[key]!r} expected")
    return diffs


def load_checkpoint(path, expected_arch: dict | None = None, *, model: torch.nn.Module | None = None,
                    map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Parameters
    ----------
    path : str or Path
        The checkpoint file.
    expected_arch : dict, optional
        When given, the file's ``arch`` must equal it (after tuples -> lists), else
        :class:`CheckpointError` lists the differing keys.
    model : torch.nn.Module, optional
        When given, the weights are loaded into it with :func:`load_state_into` (keys and shapes
        checked first).
    map_location : str or torch.device
        Where tensors are placed (default CPU).

    Raises
    ------
    CheckpointError
        Missing file, a directory, unreadable/truncated/corrupt file, not a snowbench checkpoint, architecture
        mismatch, or weights that do not fit ``model``. The message names the file.
    """
    p = Path(path)
    if p.is_dir():
        raise CheckpointError(f"checkpoint {p}: is a directory, not a checkpoint file")
    if not p.is_file():
        raise CheckpointError(f"checkpoint {p}: file not found")
    try:
        obj = torch_load_quiet(p, map_location)
    except Exception as exc:  # torch raises EOFError/RuntimeError/UnpicklingError for bad files
        raise CheckpointError(
            f"checkpoint {p}: cannot be read, the file is corrupt, truncated or not a safe torch checkpoint ({_first_line(exc)})"
        ) from None
    if not isinstance(obj, dict) or obj.get("format") != CHECKPOINT_FORMAT:
        what = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise CheckpointError(f"checkpoint {p}: not a snowbench checkpoint (format {what!r}, expected {CHECKPOINT_FORMAT!r})")
    missing = [k for k in _REQUIRED if k not in obj]
    if missing:
        raise CheckpointError(f"checkpoint {p}: incomplete, missing {', '.join(missing)}")
    if not isinstance(obj["state_dict"], dict) or not isinstance(obj["arch"], dict):
        raise CheckpointError(f"checkpoint {p}: malformed, state_dict and arch must be dicts")
    if expected_arch is not None:
        diffs = _arch_mismatch(obj["arch"], expected_arch)
        if diffs:
            raise CheckpointError(f"checkpoint {p}: architecture mismatch: {'; '.join(diffs)}")
    ckpt = Checkpoint(
        path=p, arch=obj["arch"], state_dict=obj["state_dict"], epoch=int(obj["epoch"]),
        optimizer=obj.get("optimizer"), scheduler=obj.get("scheduler"), extra=obj.get("extra") or {},
        provenance=_check_provenance(obj.get("provenance"), str(p)),
    )
    if model is not None:
        load_state_into(model, ckpt)
    return ckpt


def load_state_into(model: torch.nn.Module, ckpt: Checkpoint) -> None:
    """Load ``ckpt.state_dict`` into ``model`` after checking tensor keys and shapes.

    Raises :class:`CheckpointError` naming the file and the first differences (missing keys,
    unexpected keys, shape mismatches) instead of torch's multi-line ``RuntimeError``, and naming
    the file and the tensor when any tensor holds a NaN or an infinity (:func:`check_finite`).
    """
    want = model.state_dict()
    have = ckpt.state_dict
    problems = []
    miss = [k for k in want if k not in have]
    extra = [k for k in have if k not in want]
    if miss:
        problems.append(f"{len(miss)} missing tensor(s) (e.g. {miss[0]})")
    if extra:
        problems.append(f"{len(extra)} unexpected tensor(s) (e.g. {extra[0]})")
    bad = [k for k in want if k in have and tuple(getattr(have[k], "shape", ())) != tuple(want[k].shape)]
    if bad:
        k = bad[0]
        problems.append(f"{len(bad)} shape mismatch(es) (e.g. {k}: {tuple(have[k].shape)} in file, {tuple(want[k].shape)} expected)")
    if problems:
        raise CheckpointError(f"checkpoint {ckpt.path}: weights do not fit {type(model).__name__}: {'; '.join(problems)}")
    check_finite(have, ckpt.path)
    model.load_state_dict(have, strict=True)


def check_finite(state_dict: dict, path) -> None:
    """Raise :class:`CheckpointError` naming ``path`` and the first tensor (in file order) that
    holds a NaN or an infinity, with how many of its values are non-finite. Every floating-point
    (and complex) tensor is checked, buffers such as BatchNorm's ``running_mean`` and
    ``running_var`` included; integer tensors (``num_batches_tracked``) cannot hold either."""
    bad = []
    for key, t in state_dict.items():
        if isinstance(t, torch.Tensor) and (t.is_floating_point() or t.is_complex()):
            n_bad = int(t.numel() - torch.isfinite(t).sum())
            if n_bad:
                bad.append((key, n_bad, t.numel()))
    if bad:
        key, n_bad, n = bad[0]
        more = f"; {len(bad) - 1} more tensor(s) too" if len(bad) > 1 else ""
        raise CheckpointError(f"checkpoint {path}: tensor {key} has {n_bad} non-finite value(s) (NaN or inf) of {n}; "
                              f"the weights are unusable{more}")


def state_dict_digest(state_dict: dict) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes (sorted by name)."""
    import hashlib

    h = hashlib.sha256()
    for k in sorted(state_dict):
        t = state_dict[k].detach().cpu().contiguous().reshape(-1)
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def rewrite_provenance(path, provenance: dict) -> str:
    """Replace the ``provenance`` of an existing checkpoint file, keeping every other field
    (weights included) unchanged; the file is rewritten atomically and read back. Returns the
    state-dict digest, checked equal before and after (:class:`CheckpointError` otherwise)."""
    p = Path(path)
    before = load_checkpoint(p)
    digest = state_dict_digest(before.state_dict)
    obj = torch_load_quiet(p)
    obj["provenance"] = _check_provenance(provenance, str(p))
    with atomic_path(p) as tmp:
        torch.save(obj, tmp)
    after = load_checkpoint(p)
    if state_dict_digest(after.state_dict) != digest:
        raise CheckpointError(f"checkpoint {p}: weights changed while rewriting provenance")
    return digest
