"""Planning: specs, pre-flight and work units (the first step of plan -> execute -> evaluate -> store).

A :class:`FilterSpec` / :class:`DatasetSpec` names a registry entry and its parameters. Pre-flight
(:func:`preflight`) builds every one of them once in the coordinator and checks everything that
can doom a run before a file is written; it decides, once per run:

- the executor's refusals (``executor.check_specs``, e.g. relative paths for remote workers);
- each dataset's data identity (:func:`data_identity`: the reader's ``fingerprint()`` and a stat
  stamp of the files behind the evaluated scans), which the manifest stores, ``--resume``
  checks against, and every work unit carries (``WorkUnit.data_fingerprint``) so that executors
  with remote workers compare their workers' view of the data with it (never recomputed in the
  coordinator);
- which call of each filter is timed (:func:`timed_call_of`), stored in the manifest and carried
  by every unit (``WorkUnit.timed_call``).

:func:`plan_units` then cuts the run into :class:`WorkUnit` objects: one filter configuration on
one sequence of one dataset (stateful filters carry state across a sequence's frames).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from snowbench.base import SnowFilter
from snowbench.errors import SnowbenchError
from snowbench.executors.base import NUMBA_WARM_MODULE
from snowbench.registry import datasets as dataset_registry
from snowbench.registry import filters as filter_registry
from snowbench.seen import SeenData, filter_seen_records

__all__ = ["FilterSpec", "DatasetSpec", "WorkUnit", "RunError", "Plan", "preflight", "plan_units", "seed_filters",
           "data_identity", "timed_call_of", "check_settings", "INVOCATION_KEYS"]

#: What a run's results depend on besides its specs; stored in the manifest's invocation so that
#: ``--resume RUN_DIR`` needs nothing else.
INVOCATION_KEYS = ("max_scans", "keep_arrays", "warmup", "scores", "seed")


class RunError(SnowbenchError, RuntimeError):
    """A run cannot start or resume (bad specs, a run directory that does not match)."""


def _short_hash(obj: Any, n: int = 8) -> str:
    blob = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:n]


@dataclass(frozen=True)
class FilterSpec:
    """A filter configuration by registry name and parameter overrides."""

    name: str
    params: tuple = ()  # sorted (key, value) pairs, so the spec is hashable and picklable

    @classmethod
    def of(cls, name: str, **params) -> FilterSpec:
        return cls(name, tuple(sorted(params.items())))

    def build(self) -> SnowFilter:
        return filter_registry.create(self.name, **dict(self.params))


@dataclass(frozen=True)
class DatasetSpec:
    name: str
    params: tuple = ()

    @classmethod
    def of(cls, name: str, **params) -> DatasetSpec:
        return cls(name, tuple(sorted(params.items())))

    def build(self):
        return dataset_registry.create(self.name, **dict(self.params))

    @property
    def key(self) -> str:
        return self.name if not self.params else f"{self.name}-{_short_hash(dict(self.params), 6)}"


@dataclass(frozen=True)
class WorkUnit:
    filter: FilterSpec
    filter_key: str
    dataset: DatasetSpec
    dataset_key: str
    sequence: str
    scan_indices: tuple[int, ...]
    keep_arrays: tuple[int, ...] = ()   # scan indices whose masks/scores are stored
    warmup: int = 1
    scores: bool = True
    run_id: str = ""
    cache: bool = True                  # False: every scan built from its sources (snowbench.cache.use_cache)
    timed_call: str = "predict_snow"    # or "predict_with_score": decided once by pre-flight (timed_call_of)
    data_fingerprint: str = ""          # the dataset's fingerprint() as pre-flight saw it (worker checks)

    @property
    def unit_id(self) -> str:
        return f"{self.filter_key}__{self.dataset_key}__{_short_hash([self.sequence, self.scan_indices], 10)}"


@dataclass
class Plan:
    """What pre-flight found: ``filters`` [(spec, key)], ``filter_meta`` {key: manifest entry},
    ``datasets`` [(spec, key, built dataset)], ``dataset_meta`` {key: manifest entry}."""

    filters: list
    filter_meta: dict
    datasets: list
    dataset_meta: dict

    def __iter__(self):  # (filters, filter_meta, datasets, dataset_meta), as preflight returned before
        return iter((self.filters, self.filter_meta, self.datasets, self.dataset_meta))


def _check_count(name: str, value, lo: int, *, none_ok: bool = False) -> None:
    if value is None and none_ok:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise RunError(f"{name} must be an integer >= {lo}, got {value!r}")


def check_settings(*, max_scans, keep_arrays, warmup, seed) -> None:
    """RunError naming the first setting that is not a count in range."""
    _check_count("max_scans", max_scans, 1, none_ok=True)
    _check_count("keep_arrays", keep_arrays, 0)
    _check_count("warmup", warmup, 0)
    _check_count("seed", seed, 0, none_ok=True)


def timed_call_of(filter_meta: dict, scores: bool) -> str:
    """The filter call the run times: ``predict_with_score`` (mask and score together) when
    scores are wanted and the filter's score is free (``score_is_free``), else ``predict_snow``
    (the score then comes from an untimed ``score_snow`` pass)."""
    return "predict_with_score" if scores and filter_meta["score_is_free"] else "predict_snow"


def data_identity(ds, n: int) -> dict:
    """``{"fingerprint", "data_stamp"}`` of the first ``n`` scans of ``ds``: the reader's own
    ``fingerprint()`` and a stamp of (name, size, mtime) of the files behind those scans, which
    catches a file rewritten with the same size (the stamp is the fingerprint for readers
    whose scans come from no file, such as generated ones)."""
    fp = ds.fingerprint()
    if not hasattr(ds, "paths") or not any(ds.paths(i) for i in range(n)):  # no files (generated in code)
        return {"fingerprint": fp, "data_stamp": fp}
    h = hashlib.sha256()
    for i in range(n):
        for p in ds.paths(i):
            if p is None:
                continue
            try:
                st = os.stat(p)
                h.update(f"{p}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
            except OSError:
                h.update(f"{p}\t-1\n".encode())
    return {"fingerprint": fp, "data_stamp": h.hexdigest()[:16]}


def _describe_exc(exc: BaseException) -> str:
    if isinstance(exc, SystemExit):
        return f"SystemExit: the filter called sys.exit({exc.code!r})"
    if isinstance(exc, MemoryError):
        return f"MemoryError: out of memory{f' ({exc})' if str(exc) else ''}"
    if isinstance(exc, OSError) and "shared object" in str(exc) and _address_space_limit_kib():
        # Loading a library (numba's llvmlite, say) needs address space: under `ulimit -v` a
        # failed mapping is reported as a missing library; say what it most likely is.
        return (f"{type(exc).__name__}: out of memory (likely): a shared library could not be loaded under the "
                f"address-space limit of {_address_space_limit_kib()} KiB (ulimit -v): {exc}")
    return f"{type(exc).__name__}: {exc}"


def _address_space_limit_kib() -> int | None:
    """This process's address-space limit in KiB (``ulimit -v``), None when unlimited."""
    from snowbench.executors.local import address_space_limit

    limit = address_space_limit()
    return None if limit is None else limit // 1024


def _filter_entry(fs: FilterSpec, f: SnowFilter, scores: bool) -> dict:
    entry = filter_registry.entry(fs.name)
    meta = {"name": fs.name, "class": f"{type(f).__module__}.{type(f).__qualname__}",
            "params": f.get_params(), "overrides": dict(fs.params), "params_hash": f.params_hash(),
            "card": f.card.to_dict(), "score_is_free": bool(f.has_score and f.score_is_free),
            "origin": entry.origin, "distribution": entry.distribution}
    meta["timed_call"] = timed_call_of(meta, scores)
    return meta


def _build_filters(fspecs: list[FilterSpec], scores: bool) -> tuple[list, dict, list]:
    fentries, fmeta, built = [], {}, []
    for fs in fspecs:
        f = fs.build()
        f.validate_params()
        try:
            type(f).check_available()
        except ImportError as exc:
            raise RunError(f"filter {fs.name!r} is unavailable: {exc}") from None
        fkey = f"{fs.name}-{f.params_hash()[:8]}"
        if fkey in fmeta:
            raise RunError(f"filter {fs.name!r} is given twice with the same parameters ({fkey}); name it once")
        fmeta[fkey] = _filter_entry(fs, f, scores)
        fentries.append((fs, fkey))
        built.append((fkey, f))
    return fentries, fmeta, built


def _build_datasets(dspecs: list[DatasetSpec], max_scans: int | None) -> tuple[list, dict]:
    dentries, dmeta = [], {}
    for ds_spec in dspecs:
        ds = ds_spec.build()
        dkey = ds_spec.key
        if dkey in dmeta:
            raise RunError(f"dataset {ds_spec.name!r} is given twice with the same parameters; name it once")
        ids = ds.scan_ids()
        if len(ids) == 0:
            raise RunError(f"dataset {ds_spec.name!r} has no scans")
        n = len(ids) if max_scans is None else min(len(ids), int(max_scans))
        ds.preflight(range(n))
        dmeta[dkey] = {"name": ds_spec.name, "params": ds.get_params(), "protocol": ds.protocol(),
                       "card": ds.card.to_dict(), "n_scans": n, "scan_ids": list(ids[:n]),
                       **data_identity(ds, n), "has_labels": ds.has_labels}
        dentries.append((ds_spec, dkey, ds))
    return dentries, dmeta


def _prepare_filters(built: list, fmeta: dict, prepare: bool) -> None:
    if prepare:
        for fkey, f in built:
            try:
                f.prepare()
            except (Exception, SystemExit) as exc:  # noqa: BLE001 - one line naming the filter
                msg = _describe_exc(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise RunError(f"filter {f.card.name!r} ({fkey}) cannot be prepared: {msg}") from exc
    for fkey, f in built:  # after prepare(): learned filters know their checkpoint's training data
        fmeta[fkey]["seen_data"], note = filter_seen_records(f)
        if note:
            fmeta[fkey]["seen_data_note"] = note


def preflight(fspecs: list[FilterSpec], dspecs: list[DatasetSpec], *, max_scans: int | None,
              prepare: bool = True, executor=None, scores: bool = True, unit_fn=None) -> Plan:
    """Everything that can doom a run, checked before any work or file: what ``executor``
    cannot run (``executor.check_specs``, the one call per run), build and validate every
    filter, refuse duplicate configurations, build every dataset and check its files cheaply
    (``Dataset.preflight``: sizes, label counts, headers) and take its data identity, then
    ``prepare()`` every filter here in the coordinator (checkpoints load and are checked,
    devices must exist). With ``executor`` and ``unit_fn`` the executor's workers start
    (``executor.start``) while the datasets are checked.

    Returns a :class:`Plan` (it unpacks as ``(filter_entries, filter_meta, dataset_entries,
    dataset_meta)``).
    """
    if not fspecs:
        raise RunError("no filters to run")
    if not dspecs:
        raise RunError("no datasets to run")
    if executor is not None:
        executor.check_specs(fspecs, dspecs)  # e.g. a relative data root that remote workers cannot read
    fentries, fmeta, built = _build_filters(fspecs, scores)
    if executor is not None and unit_fn is not None:  # workers start (and import the filters) meanwhile
        executor.start(unit_fn, preload=worker_preload(type(f) for _, f in built))
    dentries, dmeta = _build_datasets(dspecs, max_scans)
    _prepare_filters(built, fmeta, prepare)
    return Plan(fentries, fmeta, dentries, dmeta)


def worker_preload(filter_classes) -> tuple[str, ...]:
    """The modules an executor's workers import before their first unit: the filters' own
    modules, and :data:`NUMBA_WARM_MODULE` when any filter class says ``uses_numba``."""
    classes = list(filter_classes)
    mods = sorted({c.__module__ for c in classes})
    if any(getattr(c, "uses_numba", False) for c in classes):
        mods.append(NUMBA_WARM_MODULE)
    return tuple(mods)


def plan_units(filters: list[tuple[FilterSpec, str]], dsets: list[tuple[DatasetSpec, str, Any]], *,
               max_scans: int | None, keep_arrays: int, warmup: int, scores: bool, run_id: str,
               cache: bool = True, filter_meta: dict | None = None, dataset_meta: dict | None = None) -> list[WorkUnit]:
    """One :class:`WorkUnit` per filter x dataset x sequence; the first ``keep_arrays`` scans of
    each dataset keep their masks and scores. ``filter_meta`` / ``dataset_meta`` (pre-flight's)
    give each unit its timed call and its dataset's fingerprint."""
    units = []
    for dspec, dkey, ds in dsets:
        n = len(ds) if max_scans is None else min(len(ds), int(max_scans))
        by_seq: dict[str, list[int]] = {}
        for i in range(n):
            by_seq.setdefault(str(ds.sequence_of(i)), []).append(i)
        keep = tuple(range(min(keep_arrays, n)))
        fp = str(((dataset_meta or {}).get(dkey) or {}).get("fingerprint", ""))
        for fspec, fkey in filters:
            timed = ((filter_meta or {}).get(fkey) or {}).get("timed_call", "predict_snow")
            for seq, idxs in by_seq.items():
                units.append(WorkUnit(fspec, fkey, dspec, dkey, seq, tuple(idxs),
                                      tuple(i for i in keep if i in idxs), warmup, scores, run_id, cache,
                                      timed, fp))
    return units


def seed_filters(filters: Iterable[FilterSpec], seed: int | None) -> list[FilterSpec]:
    """``filters`` with ``seed`` added to the parameters of each one whose class takes a
    ``seed`` and whose spec sets none (all unchanged for ``seed=None``)."""
    out = []
    for fs in filters:
        params = dict(fs.params)
        if seed is not None and "seed" not in params:
            try:
                takes_seed = "seed" in filter_registry.get(fs.name)._param_names()
            except Exception:  # noqa: BLE001 - an unknown or broken filter: preflight names it
                takes_seed = False
            if takes_seed:
                fs = FilterSpec.of(fs.name, **params, seed=seed)
        out.append(fs)
    return out


def extra_seen(seen_data: dict, fentries: list) -> dict[str, list[SeenData]]:
    """``seen_data`` (keyed by FilterSpec or filter key) by the run's filter keys."""
    by_spec = {fs: fkey for fs, fkey in fentries}
    # The run's seed is added to the specs of filters that take one (seed_filters), so a spec
    # named without its seed (a sweep's candidate) stands for the same spec with the run's seed.
    unseeded: dict[FilterSpec, str | None] = {}
    for fs, fkey in fentries:
        bare = FilterSpec(fs.name, tuple(kv for kv in fs.params if kv[0] != "seed"))
        unseeded[bare] = None if bare in unseeded else fkey  # two seeds of one spec: ambiguous
    keys = set(by_spec.values())
    out: dict[str, list[SeenData]] = {}
    for k, recs in seen_data.items():
        fkey = (by_spec.get(k) or unseeded.get(k)) if isinstance(k, FilterSpec) else k
        if fkey not in keys:
            raise RunError(f"seen_data names a filter that is not in this run: {k}")
        out.setdefault(fkey, []).extend(r if isinstance(r, SeenData) else SeenData.from_dict(r) for r in recs)
    return out


def invocation_of(fspecs: list[FilterSpec], dspecs: list[DatasetSpec], *, max_scans, keep_arrays, warmup,
                  scores, seed) -> dict:
    """The manifest's ``invocation``: what ``--resume`` reruns (:func:`snowbench.store.read_invocation`)."""
    return {"filters": [{"name": fs.name, "params": dict(fs.params)} for fs in fspecs],
            "datasets": [{"name": d.name, "params": dict(d.params)} for d in dspecs],
            "max_scans": max_scans, "keep_arrays": keep_arrays, "warmup": warmup,
            "scores": bool(scores), "seed": seed}
