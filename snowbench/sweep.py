"""Parameter sweeps: tune one filter on a tuning split, report the choice on a held-out split.

A sweep is two ordinary runs (:func:`snowbench.runner.run_benchmark`, any executor) in one
sweep directory::

    sweep.json      what was asked (filter, dataset, splits, configurations, objective) and,
                    once known, the chosen configuration
    tune/           run: every configuration (and the defaults) on the tuning split
    eval/           run: the chosen configuration and the defaults on the evaluation split
    frontier.csv    one row per configuration: P, R, F1, IoU, objective on the tuning split
    frontier.txt    the printed frontier table and the choice
    plots/          pr_frontier.png and objective_vs_<param>.png (defaults and choice marked)

With ``search={"kind": "optuna", ...}`` (:mod:`snowbench.search_optuna`) the tuning phase is one
run per batch of trials, ``tune/batch-NNN/``, and the study is kept in ``optuna.journal``.
Once a configuration is chosen, ``sweep.json`` lists under ``edge_warnings`` every numeric
parameter whose chosen value lies on the edge of the searched range or grid
(:func:`snowbench.search_optuna.edge_warnings`).

The two splits must be disjoint by scan id (checked before any work). Provenance is recorded
as :class:`~snowbench.seen.SeenData` so that tables mark in-sample rows: every configuration
of ``tune/`` was scored with the tuning scans' labels to make the choice (role
``"selected"``, marker †); the chosen configuration of ``eval/`` carries role ``"tuned"`` on the
tuning scans, which the evaluation scans do not overlap, so its row there is unmarked unless
the filter's own card says otherwise.

Objectives are computed from the per-scan counts of ``tune/records.csv``: F1, F3, F5, IoU or
F-beta (``f2``, ``f0.5``) -- the metrics of :data:`snowbench.metrics.METRICS` shown in
``"objective"`` -- pooled over all points (default) or per frame (F of the mean P and
mean R, mean IoU), optionally subject to a minimum recall. A configuration with any failed
scan is not eligible.
"""

from __future__ import annotations

import datetime as _dt
import itertools
import json
import math
import os
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

import numpy as np

from snowbench import metrics as M
from snowbench.errors import ConfigError
from snowbench.params import parse_value
from snowbench.results import RunLock, atomic_path, atomic_write_text, load_run, write_json
from snowbench.runner import DatasetSpec, FilterSpec, RunError, run_benchmark
from snowbench.search_optuna import edge_warnings, optuna_search, search_kind
from snowbench.seen import SeenData
from snowbench.store import is_finished, run_status

__all__ = ["Objective", "parse_objective", "parse_axes", "parse_ranges", "grid_configs", "random_configs",
           "check_disjoint", "run_sweep", "search_space", "SearchSpaceError", "frontier_table", "format_frontier",
           "SweepResult", "SWEEP_FILE"]

SWEEP_FILE = "sweep.json"


# ---- objective -------------------------------------------------------------------------------
def frontier_metrics() -> tuple[str, ...]:
    """Columns of the frontier: precision and recall (the P/R frontier itself), then the other
    metrics of :data:`snowbench.metrics.METRICS` shown in ``"headline"``."""
    return ("precision", "recall", *(m for m in M.metrics_in("headline") if m not in ("precision", "recall")))


def objective_choices() -> str:
    """The objectives ``--objective`` takes, in words: the metrics shown in ``"objective"``."""
    return f"{', '.join(M.metrics_in('objective'))} or f<beta> (e.g. f2, f0.5)"


@dataclass(frozen=True)
class Objective:
    """``metric`` (a metric of :data:`snowbench.metrics.METRICS` shown in ``"objective"``, such
    as ``f1``, ``f3``, ``f5``, ``iou``, or ``f<beta>``) of the tuning split, averaged
    ``"pooled"`` or ``"per-frame"``, among configurations with recall >= ``min_recall``."""

    metric: str = "f1"
    average: str = "pooled"
    min_recall: float | None = None

    def describe(self) -> str:
        avg = "pooled over all points" if self.average == "pooled" else "per frame (F of mean P and R; mean IoU)"
        rec = f", among configurations with recall >= {self.min_recall:g}" if self.min_recall is not None else ""
        return f"{self.metric.upper()} {avg}{rec}"

    def scores(self, counts: list[M.Counts]) -> dict[str, float]:
        """The :func:`frontier_metrics` and ``objective`` of per-scan counts (per frame: the
        mean over scans; F-scores as F of the mean precision and mean recall)."""
        cols = frontier_metrics()
        names = (*cols, self.metric)
        if self.average == "pooled":
            vals = M.pooled(counts, names)
        else:
            frame = M.per_frame(counts, names)
            vals = {m: frame[m]["mean"] for m in names}
            for m in names:
                if M.metric(m).is_f:  # the seed paper's per-frame F: F of the mean P and mean R
                    vals[m] = M.f_of_means(vals["precision"], vals["recall"], M.metric(m).beta)
        out = {k: vals[k] for k in cols}
        out["objective"] = vals[self.metric]
        return out


def parse_objective(text: str, *, average: str = "pooled", min_recall: float | None = None) -> Objective:
    """An :class:`Objective` of ``text`` (a metric name or alias, ``f<beta>``, ``fbeta=<beta>``);
    ValueError naming the choices otherwise."""
    t = str(text).strip().lower().replace("-", "")
    if t.startswith("fbeta"):
        t = "f" + t[5:].lstrip("=:")
    try:
        m = M.metric(t)
    except KeyError:
        m = None
    if m is None or "objective" not in m.shown_in:
        raise ConfigError(f"unknown objective {text!r}; choose {objective_choices()}")
    if average not in ("pooled", "per-frame"):
        raise ConfigError(f"average must be pooled or per-frame, got {average!r}")
    if min_recall is not None and not 0.0 <= float(min_recall) <= 1.0:
        raise ConfigError(f"min_recall must be between 0 and 1, got {min_recall}")
    return Objective(m.name, average, None if min_recall is None else float(min_recall))


# ---- search space ----------------------------------------------------------------------------
def _split_item(item: str, filter_name: str, option: str, param_names) -> tuple[str, str]:
    key, eq, value = item.partition("=")
    name, dot, param = key.strip().partition(".")
    if not eq or not dot or not value.strip():
        raise ConfigError(f"malformed {option} {item!r}: expected {filter_name}.PARAM=VALUES, "
                         f"e.g. {filter_name}.{next(iter(param_names), 'param')}=2:4:0.5")
    if name != filter_name:
        raise ConfigError(f"{option} {item!r} names filter {name!r}, but the sweep tunes {filter_name!r}")
    if param not in param_names:
        raise ConfigError(f"{option} {item!r}: {filter_name} has no parameter {param!r}; it has: {', '.join(param_names)}")
    return param, value.strip()


def _decimal(text: str, item: str) -> Decimal:
    try:
        return Decimal(text.strip())
    except InvalidOperation:
        raise ConfigError(f"{item!r}: {text!r} is not a number") from None


def _num(d: Decimal, integral: bool):
    return int(d) if integral else float(d)


def parse_axes(items, filter_name: str, param_names, option: str = "grid") -> dict[str, tuple]:
    """``["dror.radius_multiplier=2:4:0.5", "dror.min_neighbors=2,3,4"]`` →
    ``{"radius_multiplier": (2.0, 2.5, 3.0, 3.5, 4.0), "min_neighbors": (2, 3, 4)}``.

    ``START:STOP:STEP`` includes STOP when it lies on the grid (decimal arithmetic, so 0.1 steps
    are exact); integers stay integers. ``A,B,C`` is a list of values (parsed like ``--set``).
    A ConfigError names a bad item after ``option`` (the CLI: ``--grid``)."""
    out: dict[str, tuple] = {}
    for item in items or ():
        param, value = _split_item(item, filter_name, option, param_names)
        if param in out:
            raise ConfigError(f"{option}: {filter_name}.{param} given twice")
        if ":" in value:
            parts = value.split(":")
            if len(parts) != 3:
                raise ConfigError(f"{option} {item!r}: a range is START:STOP:STEP")
            lo, hi, step = (_decimal(p, item) for p in parts)
            if step <= 0 or hi < lo:
                raise ConfigError(f"{option} {item!r}: need START <= STOP and STEP > 0")
            n = int((hi - lo) / step) + 1
            if n > 10000:
                raise ConfigError(f"{option} {item!r}: {n} values; use a coarser STEP")
            integral = all(p.strip().lstrip("+-").isdigit() for p in parts)
            vals = tuple(_num(lo + i * step, integral) for i in range(n))
        else:
            vals = tuple(parse_value(v) for v in value.split(",") if v.strip())
            if not vals:
                raise ConfigError(f"{option} {item!r}: no values")
        if len(set(map(repr, vals))) != len(vals):
            raise ConfigError(f"{option} {item!r}: a value is repeated")
        out[param] = vals
    return out


def parse_ranges(items, filter_name: str, param_names, defaults: dict | None = None,
                 option: str = "ranges") -> dict[str, tuple]:
    """``["dror.radius_multiplier=2:4", "dror.min_neighbors=2:6"]`` → ``{param: (lo, hi)}``;
    random search draws integers uniformly from LO..HI (both ends) when both are written as
    integers and the parameter's default (``defaults``) is not a float, floats uniformly from
    [LO, HI) otherwise. A ConfigError names a bad item after ``option`` (the CLI: ``--range``)."""
    out: dict[str, tuple] = {}
    for item in items or ():
        param, value = _split_item(item, filter_name, option, param_names)
        parts = value.split(":")
        if len(parts) != 2:
            raise ConfigError(f"{option} {item!r}: expected LO:HI")
        lo, hi = (_decimal(p, item) for p in parts)
        if hi <= lo:
            raise ConfigError(f"{option} {item!r}: need LO < HI")
        integral = all(p.strip().lstrip("+-").isdigit() for p in parts) and \
            not isinstance((defaults or {}).get(param), float)
        if param in out:
            raise ConfigError(f"{option}: {filter_name}.{param} given twice")
        out[param] = (_num(lo, integral), _num(hi, integral))
    return out


class SearchSpaceError(ConfigError):
    """A search space :func:`search_space` cannot search; ``code`` says why: ``"ranges_need_trials"``
    (random-search ranges without a number of trials) or ``"empty"`` (no axes, no ranges)."""

    def __init__(self, message: str, code: str = "") -> None:
        super().__init__(message)
        self.code = code


def search_space(filter_name: str, *, grid=None, ranges=None, trials: int | None = None, seed: int = 0,
                 options: tuple[str, str] = ("grid", "ranges"), search: str | None = None, sampler: str = "tpe",
                 batch_size: int = 4) -> tuple[list[dict], dict]:
    """The configurations of a sweep of registered filter ``filter_name`` and the ``search``
    record stored in ``sweep.json``: every combination of the ``grid`` axes (:func:`parse_axes`),
    or, with ``trials``, that many random draws (:func:`random_configs`, seeded by ``seed``)
    from the ``ranges`` (:func:`parse_ranges`) and the ``grid`` values. ``options`` are the
    names a bad grid or range item is given under (the CLI: ``("--grid", "--range")``). With
    ``search="optuna"`` no configuration is drawn here: the record describes an Optuna study
    (``sampler``, ``batch_size``) whose trials are asked in batches as the sweep goes
    (:mod:`snowbench.search_optuna`)."""
    from snowbench.registry import filters as reg

    names = reg.get(filter_name)._param_names()
    axes = parse_axes(grid, filter_name, names, option=options[0])
    rng = parse_ranges(ranges, filter_name, names, defaults=reg.create(filter_name).get_params(), option=options[1])
    if search_kind(search, trials) == "optuna":
        return [], optuna_search(rng, axes, trials, sampler=sampler, batch_size=batch_size, seed=seed)
    if trials is not None:
        configs = random_configs(rng, axes, trials, seed)
        return configs, {"kind": "random", "trials": trials, "seed": seed,
                         "ranges": {k: list(v) for k, v in rng.items()}, "choices": {k: list(v) for k, v in axes.items()}}
    if rng:
        raise SearchSpaceError("random-search ranges need a number of trials; a grid takes START:STOP:STEP axes",
                               "ranges_need_trials")
    if not axes:
        raise SearchSpaceError(f"the search space of {filter_name!r} is empty: give grid axes, or ranges and a number "
                               "of trials", "empty")
    return grid_configs(axes), {"kind": "grid", "axes": {k: list(v) for k, v in axes.items()}}


def grid_configs(axes: dict[str, tuple]) -> list[dict]:
    """Every combination, the first axis varying slowest."""
    names = list(axes)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(axes[n] for n in names))]


def random_configs(ranges: dict[str, tuple], axes: dict[str, tuple], trials: int, seed: int) -> list[dict]:
    """``trials`` configurations drawn with ``numpy.random.default_rng(seed)``: each range
    uniformly (see :func:`parse_ranges`), each grid axis uniformly among its values. Floats are
    rounded to 6 significant digits so that the stored parameters read back exactly."""
    if trials < 1:
        raise ConfigError(f"--trials must be >= 1, got {trials}")
    rng = np.random.default_rng(seed)
    out: list[dict] = []
    for _ in range(int(trials)):
        cfg: dict[str, Any] = {}
        for name, (lo, hi) in ranges.items():
            if isinstance(lo, int) and isinstance(hi, int):
                cfg[name] = int(rng.integers(lo, hi + 1))
            else:
                cfg[name] = float(f"{rng.uniform(lo, hi):.6g}")
        for name, vals in axes.items():
            v = vals[int(rng.integers(len(vals)))]
            cfg[name] = v.item() if hasattr(v, "item") else v
        out.append(cfg)
    return out


# ---- splits ----------------------------------------------------------------------------------
def check_disjoint(tune: DatasetSpec, evaluate: DatasetSpec, max_scans: int | None = None) -> tuple[list[str], list[str]]:
    """Scan ids of both splits; ``RunError`` naming the shared scans when they overlap."""
    ids = []
    for spec in (tune, evaluate):
        got = list(spec.build().scan_ids())
        ids.append(got if max_scans is None else got[: int(max_scans)])
    common = sorted(set(ids[0]) & set(ids[1]))
    if common:
        shown = ", ".join(common[:4]) + (f" … ({len(common)} scans)" if len(common) > 4 else "")
        raise RunError(f"the tuning and evaluation splits share {len(common)} scan(s) ({shown}); "
                       "a held-out evaluation needs disjoint splits")
    return ids[0], ids[1]


# ---- the sweep -------------------------------------------------------------------------------
@dataclass
class SweepResult:
    path: Path
    spec: dict
    frontier: Any            # pandas DataFrame (frontier_table)
    chosen: dict | None      # the chosen row of the frontier, or None when nothing qualified
    eval_run: Path | None
    n_errors: int


def _filter_key(spec: FilterSpec) -> str:
    f = spec.build()
    return f"{spec.name}-{f.params_hash()[:8]}"


def _configs_with_default(filter_name: str, configs: list[dict]) -> tuple[list[dict], int]:
    """The configurations without duplicates (by parameter hash), and the index of the
    defaults: the grid point equal to them, else ``{}`` appended as one more configuration."""
    keys: list[str] = []
    out: list[dict] = []
    for cfg in configs:
        key = _filter_key(FilterSpec.of(filter_name, **cfg))
        if key not in keys:
            keys.append(key)
            out.append(dict(cfg))
    default_key = _filter_key(FilterSpec.of(filter_name))
    if default_key in keys:
        return out, keys.index(default_key)
    return out + [{}], len(out)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _phase(run_dir: Path, filters, dataset: DatasetSpec, *, executor, max_scans, warmup, scores, keep_arrays,
           seed, seen, progress, command) -> Path:
    status = run_status(run_dir)
    if is_finished(status):
        return run_dir
    return run_benchmark(filters, [dataset], run_dir=run_dir, resume=status is not None, executor=executor, max_scans=max_scans,
                         keep_arrays=keep_arrays, warmup=warmup, scores=scores, seed=seed, progress=progress,
                         seen_data=seen, command=command)


def frontier_table(tune_dir: Path, spec: dict, objective: Objective):
    """One row per configuration of the tuning run: its parameters, P, R, F1, IoU, the
    objective, ``eligible``, ``pareto`` (no other configuration has both higher P and R) and
    ``is_default``; sorted by objective (best first; ineligible last)."""
    import pandas as pd


    dirs = [tune_dir] if isinstance(tune_dir, (str, os.PathLike)) else list(tune_dir)  # optuna: one run per batch
    rec = pd.concat([load_run(d).records for d in dirs], ignore_index=True)
    params = spec["params"]
    rows = []
    for i, cfg in enumerate(spec["configs"]):
        fkey = spec["filter_keys"][i]
        g = rec[rec["filter_key"] == fkey]
        ok = g[g["status"] == "ok"]
        n_err = int((g["status"] != "ok").sum())
        counts = [M.Counts(*(int(r[c]) for c in ("tp", "fp", "fn", "tn", "ignored"))) for _, r in ok.iterrows()]
        s = objective.scores(counts) if counts else {k: math.nan for k in (*frontier_metrics(), "objective")}
        full = {**spec["defaults"], **cfg}
        row = {"config": i, "filter_key": fkey, **{p: full.get(p) for p in params}, **s, "n_scans": int(len(ok)),
               "n_errors": n_err, "is_default": i == spec["default_index"]}
        eligible = n_err == 0 and len(ok) > 0 and not math.isnan(s["objective"])
        if objective.min_recall is not None:
            eligible = eligible and s["recall"] >= objective.min_recall
        row["eligible"] = bool(eligible)
        rows.append(row)
    df = pd.DataFrame(rows)
    p, r = df["precision"].to_numpy(float), df["recall"].to_numpy(float)
    df["pareto"] = [bool(np.isfinite(p[i]) and not np.any((p >= p[i]) & (r >= r[i]) & ((p > p[i]) | (r > r[i]))))
                    for i in range(len(df))]
    df = df.sort_values(["eligible", "objective", "config"], ascending=[False, False, True], na_position="last")
    return df.reset_index(drop=True)


def format_frontier(df, spec: dict, objective: Objective, chosen_index: int | None) -> str:
    from snowbench.tables import format_table

    params = spec["params"]
    cols = frontier_metrics()
    head = ["#", *params, "P", "R", *(M.metric(m).label for m in cols[2:]), objective.metric.upper() + " (objective)", "mark"]
    rows = []
    for _, r in df.iterrows():
        marks = []
        if chosen_index is not None and r["config"] == chosen_index:
            marks.append("chosen")
        if r["is_default"]:
            marks.append("default")
        if r["pareto"]:
            marks.append("pareto")
        if not r["eligible"]:
            marks.append("ineligible" + (f" ({r['n_errors']} failed scans)" if r["n_errors"] else ""))
        rows.append([str(r["config"]), *(f"{r[p]:g}" if isinstance(r[p], float) else str(r[p]) for p in params),
                     *(("n/a" if not np.isfinite(r[m]) else f"{r[m]:.3f}") for m in (*cols, "objective")),
                     ", ".join(marks)])
    title = (f"{spec['filter']} sweep on {spec['dataset']['name']} split {spec['tune_split']!r} "
             f"({spec['n_tune_scans']} scans, {len(spec['configs'])} configurations); objective: {objective.describe()}; "
             "† every row: scored on these scans to choose the configuration")
    return title + "\n" + format_table(head, rows)


def _plots(path: Path, df, spec: dict, objective: Objective, chosen_index: int | None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    plots = path / "plots"
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    ax.scatter(df["recall"], df["precision"], s=18, c="0.6", label="configurations")
    par = df[df["pareto"]].sort_values("recall")
    ax.plot(par["recall"], par["precision"], "-", c="C0", lw=1.2, label="P/R frontier")
    d = df[df["is_default"]]
    ax.scatter(d["recall"], d["precision"], marker="s", s=60, facecolors="none", edgecolors="C1", lw=1.5, label="defaults")
    if chosen_index is not None:
        c = df[df["config"] == chosen_index]
        ax.scatter(c["recall"], c["precision"], marker="*", s=160, c="C3", label=f"chosen ({objective.metric.upper()})")
    ax.set_xlabel(f"recall ({objective.average})")
    ax.set_ylabel(f"precision ({objective.average})")
    ax.set_title(f"{spec['filter']} on {spec['dataset']['name']}/{spec['tune_split']} ({spec['n_tune_scans']} scans)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    p = plots / "pr_frontier.png"
    with atomic_path(p) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    out.append(p)
    for param in spec["params"]:
        fig, ax = plt.subplots(figsize=(5, 3.6))
        vals = df[param]
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)
        x = vals.astype(float) if numeric else vals.astype(str)
        ax.scatter(x, df["objective"], s=18, c=np.where(df["eligible"], "C0", "0.7"))
        d = df[df["is_default"]]
        ax.scatter(d[param].astype(float) if numeric else d[param].astype(str), d["objective"], marker="s", s=60,
                   facecolors="none", edgecolors="C1", lw=1.5, label="defaults")
        if chosen_index is not None:
            c = df[df["config"] == chosen_index]
            ax.scatter(c[param].astype(float) if numeric else c[param].astype(str), c["objective"], marker="*", s=160, c="C3",
                       label="chosen")
        ax.legend(fontsize=8, loc="best")
        ax.set_xlabel(f"{spec['filter']}.{param}")
        ax.set_ylabel(f"{objective.metric.upper()} ({objective.average}, tuning split)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = plots / f"objective_vs_{param}.png"
        with atomic_path(p) as tmp:
            fig.savefig(tmp, format="png", dpi=120)
        plt.close(fig)
        out.append(p)
    return out


def run_sweep(filter_name: str | None = None, dataset: DatasetSpec | None = None, *, tune_split: str | None = None,
              eval_split: str | None = None, configs: list[dict] | None = None, search: dict | None = None,
              objective: Objective | None = None, out: str | os.PathLike | None = None,
              resume: str | os.PathLike | None = None, executor=None, max_scans: int | None = None,
              warmup: int = 1, seed: int = 0, progress=None, command: str | None = None) -> SweepResult:
    """Run (or, with ``resume=SWEEP_DIR``, continue) a sweep; see the module docstring.

    A new sweep needs ``filter_name``, ``dataset`` (its spec without ``split``), the two split
    names, ``configs`` (parameter dicts) and ``out``. A resume reads everything from
    ``SWEEP_DIR/sweep.json`` and continues whichever phase is unfinished.
    """
    if resume is not None:
        path = Path(resume)
        p = path / SWEEP_FILE
        if not p.is_file():
            raise RunError(f"{path} is not a snowbench sweep (it has no {SWEEP_FILE})")
        spec = json.loads(p.read_text())
        objective = Objective(**spec["objective"])
    else:
        if out is None:
            raise RunError("a new sweep needs an output directory (--out)")
        path = Path(out)
        if (path / SWEEP_FILE).exists():
            raise RunError(f"{path} already holds a sweep; continue it with `snowbench sweep --resume {path}`")
        if path.exists() and (not path.is_dir() or any(x.name != ".lock" for x in path.iterdir())):
            raise RunError(f"output directory {path} exists and is not a sweep; choose another --out")
        if not configs and (search or {}).get("kind") != "optuna":  # optuna asks its configurations as it goes
            raise RunError("the sweep has no configurations: give --grid and/or --range with --trials")
        objective = objective or Objective()
        if tune_split == eval_split:
            raise RunError(f"--tune-split and --eval-split are both {tune_split!r}; they must be disjoint")
        base = dict(dataset.params)
        if "split" in base:
            raise RunError("give the splits with --tune-split and --eval-split, not as a dataset parameter")
        tune_ds = DatasetSpec.of(dataset.name, **base, split=tune_split)
        eval_ds = DatasetSpec.of(dataset.name, **base, split=eval_split)
        tune_ids, eval_ids = check_disjoint(tune_ds, eval_ds, max_scans)
        defaults = FilterSpec.of(filter_name).build().get_params()
        # 3 on a grid means the float default 3.0: same value, same parameter hash
        configs = [{k: float(v) if isinstance(defaults.get(k), float) and isinstance(v, int) and not isinstance(v, bool)
                    else v for k, v in c.items()} for c in configs]
        ordered, default_index = _configs_with_default(filter_name, configs)
        params = sorted({k for c in ordered for k in c} | set((search or {}).get("ranges", {})) | set((search or {}).get("choices", {})))
        spec = {
            "kind": "snowbench-sweep", "created_at": _now(), "filter": filter_name,
            "dataset": {"name": dataset.name, "params": base}, "tune_split": tune_split, "eval_split": eval_split,
            "tune_scan_ids": tune_ids, "eval_scan_ids": eval_ids, "n_tune_scans": len(tune_ids),
            "configs": ordered, "filter_keys": [_filter_key(FilterSpec.of(filter_name, **c)) for c in ordered],
            "default_index": default_index, "defaults": {k: defaults.get(k) for k in params}, "params": params,
            "search": json.loads(json.dumps(search or {})), "objective": {"metric": objective.metric, "average": objective.average,
                                                  "min_recall": objective.min_recall},
            "max_scans": max_scans, "warmup": warmup, "seed": seed, "chosen": None, "status": "incomplete",
        }
    lock = RunLock(path).acquire()
    try:
        if resume is None:
            write_json(path / SWEEP_FILE, spec)
        return _continue(path, spec, objective, executor, progress, command)
    finally:
        lock.release()


def _continue(path: Path, spec: dict, objective: Objective, executor, progress, command) -> SweepResult:
    name, base = spec["filter"], spec["dataset"]["params"]
    tune_ds = DatasetSpec.of(spec["dataset"]["name"], **base, split=spec["tune_split"])
    eval_ds = DatasetSpec.of(spec["dataset"]["name"], **base, split=spec["eval_split"])
    fspecs = [FilterSpec.of(name, **c) for c in spec["configs"]]
    optuna = spec["search"].get("kind") == "optuna"
    n = len(fspecs)
    among = f"up to {int(spec['search']['trials']) + 1}" if optuna else str(n)  # fixed, for every batch run alike
    dname = spec["dataset"]["name"]
    selected = SeenData(dname, tuple(spec["tune_scan_ids"]), "labels", "selected",
                        f"candidate of a {name} sweep: scored on these scans' labels to choose among {among} configurations")
    common = dict(executor=executor, max_scans=spec["max_scans"], warmup=spec["warmup"], seed=spec["seed"],
                  progress=progress, command=command)
    if optuna:  # batches asked from, run for and told to an Optuna study
        from snowbench.search_optuna import tune_optuna

        tune_dir = tune_optuna(path, spec, objective, frontier=frontier_table, save=lambda s: write_json(path / SWEEP_FILE, s),
                               filter_key=lambda c: _filter_key(FilterSpec.of(name, **c)), run_phase=lambda d, fs: _phase(
                                   d, fs, tune_ds, scores=False, keep_arrays=0, seen={f: [selected] for f in fs}, **common))
        fspecs = [FilterSpec.of(name, **c) for c in spec["configs"]]
        n = len(fspecs)
    else:
        tune_dir = [_phase(path / "tune", fspecs, tune_ds, scores=False, keep_arrays=0,
                           seen={fs: [selected] for fs in fspecs}, **common)]
    df = frontier_table(tune_dir, spec, objective)
    best = df[df["eligible"]]
    chosen = None if best.empty else best.iloc[0].to_dict()
    n_errors = sum(int(json.loads((d / "manifest.json").read_text()).get("n_errors", 0) or 0) for d in tune_dir)
    eval_dir = None
    if chosen is not None:
        ci = int(chosen["config"])
        spec["chosen"] = {"config": ci, "params": spec["configs"][ci], "filter_key": spec["filter_keys"][ci],
                          "objective_on_tune": chosen["objective"]}
        spec["edge_warnings"] = edge_warnings(spec)  # a choice on the edge of the searched space
        tuned = SeenData(dname, tuple(spec["tune_scan_ids"]), "labels", "tuned",
                         f"{name} parameters {spec['configs'][ci] or '(defaults)'} chosen by {objective.describe()} "
                         f"among {n} configurations of a sweep")
        ev = [fspecs[ci]] + ([fspecs[spec["default_index"]]] if spec["default_index"] != ci else [])
        eval_dir = _phase(path / "eval", ev, eval_ds, scores=True, keep_arrays=1, seen={fspecs[ci]: [tuned]}, **common)
        n_errors += int(json.loads((eval_dir / "manifest.json").read_text()).get("n_errors", 0) or 0)
    chosen_index = None if chosen is None else int(chosen["config"])
    atomic_write_text(path / "frontier.csv", df.to_csv(index=False))
    text = format_frontier(df, spec, objective, chosen_index)
    atomic_write_text(path / "frontier.txt", text + "\n")
    _plots(path, df, spec, objective, chosen_index)
    spec["status"] = "complete" if chosen is not None else "no_eligible_configuration"
    spec["finished_at"] = _now()
    write_json(path / SWEEP_FILE, spec)
    return SweepResult(path, spec, df, chosen, eval_dir, n_errors)
