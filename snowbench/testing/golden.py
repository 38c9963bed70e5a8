"""Golden-file regression checks of a filter's per-scan counts (used by the pytest plugin).

A golden file ``<dir>/<filter>-v<card.version>.json`` holds one *case* per (dataset
configuration, filter parameters)::

    {"schema": 1, "filter": "dror", "card_version": "1",
     "cases": {"toy-1a2b3c:9f8e7d6c5b4a": {
         "dataset": {"name", "params", "fingerprint", "scan_ids"},
         "params": {...}, "params_hash": "...", "deterministic": true,
         "scans": [{"scan_id", "n_points", "n_pred_snow", "tp", "fp", "fn", "tn", "ignored"}],
         "pooled": {"precision", "recall", "f1", "iou", "removed_fraction"},
         "tolerance": {"f1": 0.01, ...},            # used only when not deterministic
         "provenance": {"commit", "dirty", "command", "created_at", "environment"}}}}

Deterministic filters must reproduce every per-scan count exactly; other filters must stay
within the stated absolute tolerances on pooled metrics (defaults as in
``snowbench compare``).

Each case also records ``"kernels"``, the floating-point kernel class it was written under
(:func:`snowbench.provenance.kernel_class`: machine, torch version, torch's CPU capability,
oneDNN's ISA). Where a filter's masks depend on those kernels (a network's scores move by
rounding, so a point whose score lies at the threshold may flip), the case is written with a
``"kernel_tolerance"``: a fraction of each scan's points. Under the recorded kernel class the
counts must still match exactly; under another one each scan may move at most
``ceil(kernel_tolerance * n_points)`` points between the predicted classes (``|Δtp| + |Δfp|``),
with ``n_points`` and ``ignored`` exact and every moved point accounted for (``Δtp = -Δfn``,
``Δfp = -Δtn``). A case without ``"kernels"`` (older files) or with tolerance 0 is exact
everywhere.

The version in the file name means a deliberate change of outputs (a card version bump) starts
a new golden file instead of silently overwriting the old one.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import platform
import sys
from pathlib import Path

from snowbench.errors import ConfigError

__all__ = ["GoldenMismatch", "golden_path", "compute_case", "compare_case", "check_golden"]

SCHEMA = 1
COUNTS = ("n_points", "n_pred_snow", "tp", "fp", "fn", "tn", "ignored")
POOLED = ("precision", "recall", "f1", "iou", "removed_fraction")
DEFAULT_TOLERANCE = {"precision": 0.01, "recall": 0.01, "f1": 0.01, "iou": 0.01, "removed_fraction": 0.005}


class GoldenMismatch(AssertionError):
    """The filter's output no longer matches its golden file."""


def _short(obj, n=8) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:n]


def golden_path(directory, filt) -> Path:
    return Path(directory) / f"{filt.card.name}-v{filt.card.version}.json"


def _jsonable(v):
    import numpy as np

    if isinstance(v, (np.integer, np.floating, np.bool_)):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    return repr(v)


def compute_case(filt, dataset, max_scans: int | None = None) -> dict:
    """Run ``filt`` over ``dataset`` (in order, resetting state at each new sequence)."""
    import numpy as np

    from snowbench.metrics import confusion_counts, metric_from_counts, removed_fraction

    n = len(dataset) if max_scans is None else min(len(dataset), int(max_scans))
    filt.prepare()
    filt.reset()
    scans, seq = [], None
    for i in range(n):
        s = dataset.sequence_of(i)
        if s != seq:
            filt.reset()
            seq = s
        scan = dataset.load(i)
        mask = filt.predict_snow(scan)  # (N,) bool
        row = {"scan_id": scan.source_id, "n_points": len(scan), "n_pred_snow": int(np.count_nonzero(mask))}
        if scan.label is not None:
            row.update(confusion_counts(mask, scan.label).as_dict())
        scans.append(row)
    tot = {k: sum(r.get(k, 0) for r in scans) for k in COUNTS}
    labelled = all("tp" in r for r in scans) and bool(scans)
    pooled = {"removed_fraction": removed_fraction(tot["n_pred_snow"], tot["n_points"])}
    for m in ("precision", "recall", "f1", "iou"):
        v = float(metric_from_counts(m, tot["tp"], tot["fp"], tot["fn"])) if labelled else math.nan
        pooled[m] = None if math.isnan(v) else v
    params = _jsonable(filt.get_params())
    dparams = _jsonable(dataset.get_params())
    from snowbench.provenance import kernel_class

    return {
        "kernels": kernel_class(),  # after the filter ran: torch is imported by then if it uses it
        "dataset": {"name": dataset.card.name, "params": dparams, "fingerprint": dataset.fingerprint(),
                    "scan_ids": [r["scan_id"] for r in scans]},
        "params": params, "params_hash": filt.params_hash(), "deterministic": bool(filt.card.deterministic),
        "scans": scans, "pooled": pooled,
    }


# Where the data lives is not what the data is (the fingerprint says that): a golden made with
# root="../shared/data/wads-mini" must match a CI checkout that passes an absolute path.
_LOCATION_PARAMS = frozenset({"root", "data_root", "cache_dir", "path", "paths"})


def case_id(case: dict) -> str:
    d = case["dataset"]
    ident = {k: v for k, v in (d["params"] or {}).items() if k not in _LOCATION_PARAMS}
    return f"{d['name']}-{_short(ident, 6)}:{case['params_hash']}"


def _provenance(command: str) -> dict:
    try:
        from snowbench.provenance import git_info, package_versions

        git, versions = git_info(), package_versions()
    except Exception:  # noqa: BLE001 - provenance is best effort, never a test failure
        git, versions = {}, {"python": platform.python_version()}
    return {"commit": git.get("commit"), "dirty": git.get("dirty"), "command": command,
            "created_at": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "environment": {**versions, "platform": platform.platform(), "executable": sys.executable}}


def _kernel_moves(g: dict, c: dict, kernel_tolerance: float) -> str | None:
    """Why scan ``c`` is not within the kernel tolerance of golden scan ``g`` (None: it is)."""
    exact = [k for k in ("n_points", "ignored") if g.get(k) != c.get(k)]
    if exact:
        return ", ".join(f"{k} {g.get(k)}->{c.get(k)}" for k in exact)
    allowed = math.ceil(kernel_tolerance * int(g.get("n_points") or 0))
    if "tp" not in g:
        moved = abs(int(c["n_pred_snow"]) - int(g["n_pred_snow"]))
    else:
        d = {k: int(c[k]) - int(g[k]) for k in ("tp", "fp", "fn", "tn", "n_pred_snow")}
        if d["tp"] != -d["fn"] or d["fp"] != -d["tn"] or d["n_pred_snow"] != d["tp"] + d["fp"]:
            return "counts do not balance: " + ", ".join(f"{k} {g[k]}->{c[k]}" for k in d)
        moved = abs(d["tp"]) + abs(d["fp"])
    if moved <= allowed:
        return None
    return (f"{moved} points moved, more than the kernel tolerance {allowed} "
            f"({kernel_tolerance:g} of {g.get('n_points')}): "
            + ", ".join(f"{k} {g.get(k)}->{c.get(k)}" for k in COUNTS if g.get(k) != c.get(k)))


def compare_case(golden: dict, case: dict, tolerance: dict | None = None) -> list[str]:
    """Human-readable differences (empty = match)."""
    problems = []
    if golden["dataset"].get("fingerprint") != case["dataset"].get("fingerprint"):
        problems.append(f"dataset fingerprint {golden['dataset'].get('fingerprint')!r} -> "
                        f"{case['dataset'].get('fingerprint')!r} (different data)")
    g_ids, c_ids = golden["dataset"]["scan_ids"], case["dataset"]["scan_ids"]
    if g_ids != c_ids:
        problems.append(f"scans differ: golden has {len(g_ids)}, now {len(c_ids)}"
                        + (f" (missing {sorted(set(g_ids) - set(c_ids))[:3]})" if set(g_ids) - set(c_ids) else ""))
        return problems
    if golden.get("deterministic", True) and case["deterministic"]:
        return problems + _count_problems(golden, case)
    return problems + _pooled_problems(golden, case, tolerance)


def _count_problems(golden: dict, case: dict) -> list[str]:
    """Per-scan count differences of a deterministic case (within the kernel tolerance when the
    golden was written under other floating-point kernels)."""
    problems = []
    kt = float(golden.get("kernel_tolerance") or 0.0)
    other_kernels = "kernels" in golden and golden["kernels"] != case.get("kernels") and kt > 0
    for g, c in zip(golden["scans"], case["scans"], strict=True):
        if other_kernels:
            why = _kernel_moves(g, c, kt)
            if why:
                problems.append(f"scan {c['scan_id']} (kernels {case.get('kernels')!r}, golden written under "
                                f"{golden['kernels']!r}): {why}")
            continue
        moved = [f"{k} {g.get(k)}->{c.get(k)}" for k in COUNTS if g.get(k) != c.get(k)]
        if moved:
            problems.append(f"scan {c['scan_id']}: " + ", ".join(moved))
    return problems


def _pooled_problems(golden: dict, case: dict, tolerance: dict | None) -> list[str]:
    """Pooled metrics of a non-deterministic case outside their tolerance."""
    tol = dict(DEFAULT_TOLERANCE)
    tol.update(golden.get("tolerance") or {})
    tol.update(tolerance or {})
    problems = []
    for m in POOLED:
        a, b = golden["pooled"].get(m), case["pooled"].get(m)
        if a is None and b is None:
            continue
        if a is None or b is None or abs(a - b) > tol[m] + 1e-12:
            problems.append(f"pooled {m} {a} -> {b} (tolerance ±{tol[m]:g})")
    return problems


def check_golden(filt, dataset, directory, *, regen: bool = False, command: str = "",
                 max_scans: int | None = None, tolerance: dict | None = None,
                 kernel_tolerance: float = 0.0) -> tuple[str, Path]:
    """Compare (or with ``regen`` rewrite) ``filt``'s golden case on ``dataset``.

    ``kernel_tolerance`` (a fraction of each scan's points, written into the case on ``regen``)
    is how many points may change class under another floating-point kernel class than the
    one the case was written under (module docstring); 0 = exact everywhere.

    Returns ("match" | "written", path); raises :class:`GoldenMismatch` on drift or when the
    golden case is missing.
    """
    if not 0.0 <= float(kernel_tolerance) < 1.0:
        raise ConfigError(f"kernel_tolerance is a fraction of a scan's points in [0, 1), got {kernel_tolerance!r}")
    path = golden_path(directory, filt)
    case = compute_case(filt, dataset, max_scans)
    if kernel_tolerance:
        case["kernel_tolerance"] = float(kernel_tolerance)
    cid = case_id(case)
    data = json.loads(path.read_text()) if path.exists() else None
    if regen:
        if data is None or data.get("schema") != SCHEMA:
            data = {"schema": SCHEMA, "filter": filt.card.name, "card_version": filt.card.version, "cases": {}}
        if not case["deterministic"]:
            case["tolerance"] = {**DEFAULT_TOLERANCE, **(tolerance or {})}
        case["provenance"] = _provenance(command)
        data["cases"][cid] = case
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        tmp.replace(path)
        return "written", path
    hint = "run pytest with --snowbench-regen to (re)create it if the change is intended"
    if data is None:
        raise GoldenMismatch(f"no golden file {path} for {filt.card.name} v{filt.card.version}; {hint}")
    golden = data.get("cases", {}).get(cid)
    if golden is None:
        known = ", ".join(f"{k} (params {v.get('params')})" for k, v in data.get("cases", {}).items()) or "none"
        raise GoldenMismatch(f"{path}: no golden case {cid} for params {case['params']} on "
                             f"{case['dataset']['name']} {case['dataset']['params']}; stored cases: {known}; {hint}")
    problems = compare_case(golden, case, tolerance)
    if problems:
        more = f" (+{len(problems) - 5} more)" if len(problems) > 5 else ""
        raise GoldenMismatch(f"{filt.card.name} drifted from {path} [{cid}]: " + "; ".join(problems[:5]) + more
                             + f"; golden made at commit {str(golden.get('provenance', {}).get('commit'))[:10]}; {hint}")
    return "match", path
