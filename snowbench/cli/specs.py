"""From flags to specs: --filters/--set, --dataset/--data-root/--dataset-param, and the
invocation of a run to start or resume."""

from __future__ import annotations

import sys
from pathlib import Path

from snowbench.cli.guard import CLIError


def parse_overrides(items: list[str]) -> dict[str, dict]:
    """``["dror.radius_multiplier=2.5", ...]`` → ``{"dror": {"radius_multiplier": 2.5}}``."""
    from snowbench.params import parse_overrides as _parse

    try:
        return _parse(items, option="--set")
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def parse_kv(items: list[str], what: str) -> dict:
    from snowbench.params import parse_key_values

    try:
        return parse_key_values(items, option=what)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def _missing_dependency(entry) -> str | None:
    """The install hint of a loaded filter whose runtime dependency is missing, else None."""
    check = getattr(entry.target, "check_available", None)
    if check is None:
        return None
    try:
        check()
    except ImportError as exc:
        return str(exc)
    return None


def _filter_specs(args, stored_names: list[str] | None = None):
    """FilterSpecs of --filters (default: the available built-ins; on resume: ``stored_names``)
    with their --set overrides."""
    from snowbench.registry import filters as reg
    from snowbench.runner import FilterSpec

    overrides = parse_overrides(args.set or [])
    if args.filters:
        names = _named_filters(args.filters, reg)
    elif stored_names is not None:
        names = list(stored_names)
    else:
        names = _default_filters(reg)
    unknown = set(overrides) - set(names)
    if unknown:
        raise CLIError(f"--set names filter(s) not in this run: {', '.join(sorted(unknown))} (run has: {', '.join(names)})")
    specs = []
    for n in names:
        reg.get(n)  # unavailable: its import error, before any work
        specs.append(FilterSpec.of(n, **overrides.get(n, {})))  # run_benchmark(seed=) seeds them
    return specs


def _named_filters(text: str, reg) -> list[str]:
    """The names of --filters once each (``all-installed``: every available entry); an unknown
    name gets suggestions, an unavailable one its import error."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if names == ["all-installed"]:
        names = [e.name for e in reg.list() if e.available]
    seen: list[str] = []
    for n in names:
        if n in seen:
            print(f"warning: filter {n!r} is named twice in --filters; running it once", file=sys.stderr)
            continue
        seen.append(n)
        reg.entry(n)  # unknown name → suggestion
        reg.get(n)    # unavailable → its import error (missing optional libraries: pre-flight)
    return seen


def _default_filters(reg) -> list[str]:
    """The default set: the project's own available filters. A third-party plugin runs only when
    named (or with --filters all-installed), so a broken plugin never blocks a plain run."""
    names = []
    for e in reg.list():
        if not reg.is_builtin(e.name):
            continue
        why = (e.conflict or e.error) if not e.available else _missing_dependency(e)
        if why:
            print(f"note: skipping unavailable filter {e.name}: {why}", file=sys.stderr)
        else:
            names.append(e.name)
    return names


def _dataset_specs(args):
    from snowbench.registry import datasets as reg
    from snowbench.runner import DatasetSpec

    names = [n.strip() for n in (args.dataset or "").split(",") if n.strip()]
    if not names:
        names = ["synthetic-default" if "synthetic-default" in reg else "toy"]
    if len(set(names)) != len(names):
        raise CLIError(f"--dataset names a dataset twice: {args.dataset}")
    params = parse_kv(args.dataset_param or [], "dataset parameter")
    roots = _data_roots(args.data_root, names, reg)
    if args.no_dedup:
        params["dedup"] = False
    if args.split:
        params["split"] = args.split
    specs = []
    for n in names:
        reg.entry(n)
        cls = reg.get(n)
        accepted = set(cls._param_names())
        own = dict(params, root=roots[n]) if n in roots else params
        bad = set(own) - accepted
        if bad:
            raise CLIError(f"dataset {n!r} takes no parameter(s) {', '.join(sorted(bad))}; "
                           f"it takes: {', '.join(sorted(accepted)) or '(none)'}")
        specs.append(DatasetSpec.of(n, **own))
    return specs


def _data_roots(given, names: list[str], reg) -> dict[str, str]:
    """``--data-root`` values → ``{dataset: root}``. ``NAME=PATH`` names the dataset (repeatable);
    a plain ``PATH`` is the root of the run's only dataset."""
    if given is None:
        return {}
    items = [given] if isinstance(given, str) else list(given)
    roots: dict[str, str] = {}
    for item in items:
        name, sep, path = item.partition("=")
        if sep and (name in names or name in reg):
            if name not in names:
                raise CLIError(f"--data-root {item}: dataset {name!r} is not in this run (--dataset {','.join(names)})")
        else:
            if len(names) > 1:
                raise CLIError(f"--data-root {item}: this run has several datasets ({', '.join(names)}); "
                               f"give each its root as NAME=PATH, e.g. --data-root {names[0]}=PATH")
            name, path = names[0], item
        if name in roots:
            raise CLIError(f"--data-root gives dataset {name!r} two roots ({roots[name]}, {path})")
        root = Path(path)
        if not root.exists():
            raise CLIError(f"dataset path {root} does not exist")
        roots[name] = str(root)
    return roots


# Flags that define what a run computes (stored in its manifest); with --resume they may be
# left out, and any that is given must agree with the stored run.
_INVOCATION_FLAGS = {"filters": "--filters", "set": "--set", "dataset": "--dataset", "data_root": "--data-root",
                     "dataset_param": "--dataset-param", "split": "--split", "no_dedup": "--no-dedup", "max_scans": "--max-scans",
                     "keep_arrays": "--keep-arrays", "warmup": "--warmup", "no_scores": "--no-scores",
                     "seed": "--seed"}


# seed None: filters keep their own seeds (run_benchmark records 0)
RUN_DEFAULTS = {"max_scans": None, "keep_arrays": 1, "warmup": 1, "seed": None}


def _resolved_invocation(args) -> dict:
    """Specs and settings of the run to start, or of the run to resume (stored values for every
    flag left out)."""
    given = {k for k in _INVOCATION_FLAGS if getattr(args, k, None) not in (None, False, [])}
    if not args.resume:
        inv = {k: (getattr(args, k) if getattr(args, k) is not None else d) for k, d in RUN_DEFAULTS.items()}
        inv["scores"] = not args.no_scores
        inv["filters"], inv["datasets"] = _filter_specs(args), _dataset_specs(args)
        return inv
    from snowbench.store import read_invocation

    inv = read_invocation(args.resume)
    for k in RUN_DEFAULTS:
        if k in given:
            inv[k] = getattr(args, k)
    if "no_scores" in given:
        inv["scores"] = False
    if given & {"filters", "set"} or ("seed" in given):
        inv["filters"] = _filter_specs(args, stored_names=[f.name for f in inv["filters"]])
    if given & {"dataset", "data_root", "dataset_param", "split", "no_dedup"}:
        inv["datasets"] = _dataset_specs(args)
    return inv
