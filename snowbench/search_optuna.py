"""Adaptive search for ``snowbench sweep --search optuna``: Optuna's ask-and-tell interface, in batches.

Optuna (Akiba et al., KDD 2019; official code ``optuna/optuna``; TPE: Bergstra et al., NeurIPS
2011; ``docs/sources.md#optuna``) proposes the configurations;
snowbench runs them. Each batch of ``batch_size`` trials is asked from the study
(``Study.ask`` with fixed distributions), stored in ``sweep.json``, run as one ordinary
:func:`snowbench.runner.run_benchmark` run on the tuning split (so its units go to whichever
executor the sweep was given: serial, processes, Dask), scored with the sweep's
:class:`~snowbench.sweep.Objective` from the per-scan counts, and told back to the study. The
defaults run in the first batch as one more configuration, not told to the study.

Files of the sweep directory (besides those of every sweep, see :mod:`snowbench.sweep`)::

    optuna.journal   the study (Optuna's journal file storage): every trial asked and told
    tune/batch-NNN/  run: the configurations of batch NNN on the tuning split

``sweep --resume`` reopens the journal and continues: a batch stored in ``sweep.json`` whose
run is unfinished is resumed (its finished units are kept), a batch already run but not yet
told is told, trials asked but never stored (the process died in between) are run as the next
batch, and new batches are asked until ``trials`` trials are told. The sampler is rebuilt from
its name and seed on resume, so trials asked after a resume are not those an uninterrupted
sweep would have asked (Optuna's samplers keep their random state in memory only).

Samplers (``--sampler``): ``tpe`` (default; ``TPESampler(seed=, constant_liar=True)``, so the
trials of one batch avoid each other; with ``--min-recall`` the recall shortfall is set as the
trial's constraint, ``Trial.set_constraint``), ``random`` (``RandomSampler(seed=)``) and ``qmc`` (``QMCSampler(seed=)``, Sobol).
A trial with any failed scan is told as failed. Float parameters are rounded to 6 significant
digits before they are run (as random search does), so the stored parameters read back exactly.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from snowbench.errors import ConfigError, MissingDependencyError

__all__ = ["SAMPLERS", "JOURNAL_FILE", "batch_dir", "edge_warnings", "import_optuna", "make_sampler", "optuna_search",
           "search_kind", "tune_optuna"]

SAMPLERS = ("tpe", "random", "qmc")
JOURNAL_FILE = "optuna.journal"
STUDY_NAME = "snowbench-sweep"
#: a chosen value closer than this fraction of its range's width to an end is "on the edge"
EDGE_FRACTION = 0.05


def import_optuna():
    """The ``optuna`` module, quiet (warnings only); :class:`MissingDependencyError` saying
    which extra to install when it is absent."""
    try:
        import optuna
    except ImportError:
        raise MissingDependencyError("--search optuna needs Optuna: pip install 'snowbench[optuna]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def search_kind(search: str | None, trials: int | None) -> str:
    """The sweep's search: ``search`` as given (``grid``, ``random``, ``optuna``), else ``random``
    with ``trials`` and ``grid`` without; :class:`ConfigError` when the two disagree (a grid
    takes no trial count, random and Optuna search need one)."""
    kind = search or ("grid" if trials is None else "random")
    if (kind == "grid") != (trials is None):
        raise ConfigError(f"--search {kind} {'takes no' if kind == 'grid' else 'needs'} --trials N")
    return kind


def optuna_search(ranges: dict, axes: dict, trials: int, *, sampler: str = "tpe", batch_size: int = 4,
                  seed: int = 0) -> dict:
    """The ``search`` record of ``sweep.json`` for an Optuna search: ``ranges`` (``{param: (lo,
    hi)}``, see :func:`snowbench.sweep.parse_ranges`; integers when both ends are), ``axes``
    (``{param: values}``, categorical), ``trials`` told in all, ``batch_size`` trials per batch."""
    import_optuna()
    if sampler not in SAMPLERS:
        raise ConfigError(f"--sampler: unknown sampler {sampler!r}; choose {', '.join(SAMPLERS)}")
    if not (ranges or axes):
        raise ConfigError("--search optuna needs a search space: --range FILTER.PARAM=LO:HI and/or --grid FILTER.PARAM=A,B,C")
    for name, value in (("--trials", trials), ("--batch-size", batch_size)):
        if not isinstance(value, int) or value < 1:
            raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
    return {"kind": "optuna", "sampler": sampler, "trials": int(trials), "batch_size": int(batch_size), "seed": int(seed),
            "ranges": {k: list(v) for k, v in ranges.items()}, "choices": {k: list(v) for k, v in axes.items()},
            "batches": []}


def make_sampler(search: dict):
    """The Optuna sampler named by ``search["sampler"]``, seeded by ``search["seed"]``."""
    optuna = import_optuna()
    name, seed = search["sampler"], int(search["seed"])
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "qmc":
        import warnings

        with warnings.catch_warnings():  # "QMCSampler is experimental": a note for developers, not for users
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.samplers.QMCSampler(seed=seed, warn_independent_sampling=False)
    raise ConfigError(f"unknown sampler {name!r}; choose {', '.join(SAMPLERS)}")


def _distributions(search: dict) -> dict:
    d = import_optuna().distributions
    out: dict[str, Any] = {}
    for name, (lo, hi) in search["ranges"].items():
        integral = isinstance(lo, int) and isinstance(hi, int)
        out[name] = d.IntDistribution(lo, hi) if integral else d.FloatDistribution(float(lo), float(hi))
    for name, values in search["choices"].items():
        out[name] = d.CategoricalDistribution(tuple(values))
    return out


def _config_of(params: dict) -> dict:
    return {k: float(f"{v:.6g}") if isinstance(v, float) else v for k, v in params.items()}


def _open_study(path: Path, search: dict):
    optuna = import_optuna()
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    storage = JournalStorage(JournalFileBackend(str(path / JOURNAL_FILE)))
    if STUDY_NAME in optuna.study.get_all_study_names(storage):  # reopening appends nothing to the journal
        return optuna.load_study(study_name=STUDY_NAME, storage=storage, sampler=make_sampler(search))
    return optuna.create_study(study_name=STUDY_NAME, storage=storage, sampler=make_sampler(search), direction="maximize")


def _add_config(spec: dict, cfg: dict, filter_key) -> int:
    """Index of ``cfg`` among ``spec["configs"]`` (by ``filter_key(cfg)``), appended when new."""
    key = filter_key(cfg)
    if key in spec["filter_keys"]:
        return spec["filter_keys"].index(key)
    spec["configs"].append(cfg)
    spec["filter_keys"].append(key)
    return len(spec["configs"]) - 1


def _next_batch(spec: dict, study, hooks: dict) -> dict:
    """The next batch: trials asked before but never stored (a crash between ask and store),
    else ``batch_size`` new ones (fewer at the end); stored in ``sweep.json`` before any run.
    ``configs`` are the trials' configuration indices (one per trial), ``run`` those not run by
    an earlier batch (the defaults join the first batch), each run once."""
    search = spec["search"]
    stored = {t for b in search["batches"] for t in b["trials"]}
    done = {ci for b in search["batches"] for ci in b["run"]}
    TrialState = import_optuna().trial.TrialState
    orphans = [t for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)) if t.number not in stored]
    if orphans:
        asked = [(t.number, t.params) for t in orphans]
    else:
        n = min(int(search["batch_size"]), int(search["trials"]) - len(stored))
        dists = _distributions(search)
        asked = []
        for _ in range(n):
            trial = study.ask(fixed_distributions=dists)
            asked.append((trial.number, trial.params))
    configs = [_add_config(spec, _config_of(params), hooks["filter_key"]) for _, params in asked]
    first = [spec["default_index"]] if not search["batches"] else []
    run = [ci for ci in dict.fromkeys(configs + first) if ci not in done]
    batch = {"index": len(search["batches"]), "trials": [num for num, _ in asked], "configs": configs, "run": run,
             "told": False}
    search["batches"].append(batch)
    hooks["save"](spec)
    return batch


def _tell(study, batch: dict, rows: dict, min_recall: float | None) -> None:
    """Tell every trial of ``batch`` not yet finished its objective (``rows``: frontier rows by
    config index); a configuration with failed scans or no objective is a failed trial."""
    optuna = import_optuna()
    TrialState = optuna.trial.TrialState
    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    for num, ci in zip(batch["trials"], batch["configs"], strict=True):
        if trials[num].state != TrialState.RUNNING:
            continue  # told before the process stopped
        row = rows[ci]
        value = float(row["objective"])
        if row["n_errors"] or not math.isfinite(value):
            study.tell(num, state=TrialState.FAIL)
            continue
        if min_recall is not None:  # feasible when <= 0 (read by the TPE sampler)
            optuna.trial.Trial(study, trials[num]._trial_id).set_constraint("min_recall", float(min_recall) - float(row["recall"]))
        study.tell(num, value)


def batch_dir(path: Path, batch: dict) -> Path:
    """The run directory of one batch: ``SWEEP/tune/batch-NNN``."""
    return Path(path) / "tune" / f"batch-{int(batch['index']):03d}"


def tune_optuna(path: Path, spec: dict, objective, *, run_phase, frontier, save, filter_key) -> list[Path]:
    """Ask, run and tell batches until ``spec["search"]["trials"]`` trials are told; return the
    run directories of every batch (for :func:`snowbench.sweep.frontier_table`).

    The sweep gives the rest (so that this module never imports it): ``run_phase(run_dir,
    filter_specs)`` runs (or resumes) one batch's run on the tuning split, with the
    ``seen_data`` that marks its rows in-sample; ``frontier(run_dirs, spec, objective)`` is
    :func:`snowbench.sweep.frontier_table`; ``save(spec)`` writes ``sweep.json``;
    ``filter_key(config)`` is a configuration's filter key."""
    from snowbench.runner import FilterSpec

    hooks = {"save": save, "filter_key": filter_key}
    search = spec["search"]
    study = _open_study(path, search)
    while True:
        pending = [b for b in search["batches"] if not b["told"]]
        stored = sum(len(b["trials"]) for b in search["batches"])
        if not pending and stored >= int(search["trials"]):
            break
        batch = pending[0] if pending else _next_batch(spec, study, hooks)
        run_phase(batch_dir(path, batch), [FilterSpec.of(spec["filter"], **spec["configs"][ci]) for ci in batch["run"]])
        ran = [b for b in search["batches"] if b["index"] <= batch["index"]]
        cis = sorted({ci for b in ran for ci in b["run"]})
        df = frontier([batch_dir(path, b) for b in ran], _sub_spec(spec, cis), objective)
        rows = {cis[int(r["config"])]: r for _, r in df.iterrows()}
        _tell(study, batch, rows, objective.min_recall)
        batch["told"] = True
        save(spec)
    return [batch_dir(path, b) for b in search["batches"]]


def _sub_spec(spec: dict, cis: list[int]) -> dict:
    """``spec`` restricted to the configurations ``cis`` (for :func:`frontier_table`)."""
    return {**spec, "configs": [spec["configs"][ci] for ci in cis], "filter_keys": [spec["filter_keys"][ci] for ci in cis],
            "default_index": cis.index(spec["default_index"]) if spec["default_index"] in cis else -1}


def edge_warnings(spec: dict) -> list[str]:
    """One sentence per numeric search parameter whose chosen value lies on the edge of its
    search range: within :data:`EDGE_FRACTION` of the range's width from an end (``--range``), or
    the smallest or largest of three or more numeric values (``--grid``). Empty without a choice."""
    chosen = spec.get("chosen")
    if not chosen:
        return []
    search = spec.get("search") or {}
    params = {**spec.get("defaults", {}), **chosen["params"]}
    spans: dict[str, tuple] = {}
    for name, (lo, hi) in (search.get("ranges") or {}).items():
        spans[name] = (lo, hi, "range")
    for name, values in {**(search.get("axes") or {}), **(search.get("choices") or {})}.items():
        nums = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if len(nums) == len(values) and len(nums) >= 3:
            spans[name] = (min(nums), max(nums), "grid")
    out = []
    for name, (lo, hi, kind) in spans.items():
        v = params.get(name)
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        tol = 0.0 if kind == "grid" else EDGE_FRACTION * (hi - lo)
        end = "lower" if v <= lo + tol else "upper" if v >= hi - tol else None
        if end:
            out.append(f"the chosen {spec['filter']}.{name}={v:g} lies on the {end} edge of the searched {kind} "
                       f"[{lo:g}, {hi:g}]; the best value may lie outside it, widen the {kind} to check")
    return out
