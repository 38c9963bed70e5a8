"""``snowbench compare BASELINE RUN``: metric drift between two stored runs.

Checks, per filter and dataset (exit status 1 when any check fails, 2 when a run cannot be
read, 4 when the ``--json`` file cannot be written -- the table and the verdict are still
printed --, 0 otherwise):

- **Deterministic filters** (``card.deterministic`` in both manifests): per-scan counts
  (``n_points``, ``n_pred_snow``, ``tp``, ``fp``, ``fn``, ``tn``, ``ignored``) must be
  *identical* on every scan. A deterministic filter has no excuse to move a single point, so
  any difference is a behaviour change (or a changed dataset/protocol).
- **Non-deterministic filters** (``card.deterministic`` false, or a learned filter whose
  records say it ran on a CUDA device in either run): pooled metrics within stated absolute tolerances,
  default ``|Δ| ≤ 0.01`` for precision, recall, F1/F3/F5 and IoU (the metrics of
  :data:`snowbench.metrics.METRICS` shown in ``"compare"``, each with its own ``tolerance``) and
  ``|Δ| ≤ 0.005`` for the removed fraction. Why these numbers: GPU kernels (cuDNN algorithm choice, atomic adds) and
  different thread counts change float summation order, which flips a few borderline points
  per scan -- typically well under 0.1 % of the snow points, i.e. Δ ~ 1e-3 on pooled metrics.
  A real change (another threshold, a swapped weight file, a broken pre-processing step)
  moves pooled F1 by several hundredths. 0.01 sits between the two. Override with
  ``--tol f1=0.005`` (repeatable).
- **Timings**: compared only as ratios (run / baseline median ms) and only when both runs
  carry the same ``machine.machine_id``; otherwise reported as "not comparable". Timing
  ratios fail only when ``--max-time-ratio`` is given (shared machines make timings noisy,
  so CI should opt in deliberately).
- **Coverage**: by default only what both runs hold is compared: a baseline filter, dataset or
  scan missing from the run is reported as *not compared* (a note naming it), so a run of three
  filters checks against a baseline of twelve. ``--require-all`` makes each of those a
  failure. Always a failure: a scan that failed in the run but not in the baseline, a changed
  parameter set (matched by filter name) or a changed dataset fingerprint. Filters only in the
  run are reported as new, and scans only in the run as not compared: every check of a filter
  and dataset (pooled metrics included) uses the scans both runs have.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass

import numpy as np

from snowbench.metrics import METRICS, metric_from_counts, metrics_in, removed_fraction
from snowbench.progress import progress
from snowbench.report.data import ReportError

__all__ = ["compare_runs", "compare_main", "Check", "COUNT_COLUMNS", "label_metrics",
           "default_tolerances"]

COUNT_COLUMNS = ("n_points", "n_pred_snow", "tp", "fp", "fn", "tn", "ignored")
REMOVED_FRACTION_TOLERANCE = 0.005


def label_metrics() -> tuple[str, ...]:
    """The pooled metrics compare checks: those of the metric table shown in ``"compare"``."""
    return metrics_in("compare")


def default_tolerances() -> dict[str, float]:
    """Each checked metric's own tolerance (:attr:`snowbench.metrics.Metric.tolerance`), and the
    removed fraction's."""
    return {**{m: METRICS[m].tolerance for m in label_metrics()}, "removed_fraction": REMOVED_FRACTION_TOLERANCE}

PASS, FAIL, INFO = "ok", "FAIL", "info"


@dataclass
class Check:
    filter: str
    dataset: str
    check: str
    baseline: str = ""
    run: str = ""
    delta: str = ""
    tolerance: str = ""
    result: str = PASS
    detail: str = ""


def _f(x, d=4) -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "-"
    return "n/a" if math.isnan(x) else f"{x:.{d}f}"


def _pooled(g) -> dict:
    """Pooled metrics and removed fraction of ok records ``g``."""
    out = {"removed_fraction": removed_fraction(g["n_pred_snow"].sum(), g["n_points"].sum())}
    labelled = len(g) > 0 and bool(g["tp"].notna().all())
    for m in label_metrics():
        out[m] = float(metric_from_counts(m, g["tp"].sum(), g["fp"].sum(), g["fn"].sum(), g["tn"].sum())) \
            if labelled else math.nan
    lat = g["latency_ms"].to_numpy(float)
    lat = lat[np.isfinite(lat)]
    out["ms_median"] = float(np.median(lat)) if lat.size else math.nan
    return out


def _match_filters(bman: dict, rman: dict, checks: list[Check], require_all: bool = False) -> list[tuple[str, str]]:
    """Pairs (baseline filter_key, run filter_key); a baseline filter absent from the run is a
    "not compared" note (a failure with ``require_all``)."""
    bf, rf = bman.get("filters", {}) or {}, rman.get("filters", {}) or {}
    pairs, used = [], set()
    for bk, bm in bf.items():
        if bk in rf:
            pairs.append((bk, bk))
            used.add(bk)
            continue
        same = [rk for rk, rm in rf.items() if rm.get("name") == bm.get("name") and rk not in bf]
        name = bm.get("name", bk)
        if len(same) == 1:
            rk = same[0]
            bp, rp = bm.get("params", {}) or {}, rf[rk].get("params", {}) or {}
            changed = [f"{k}: {bp.get(k)!r} -> {rp.get(k)!r}" for k in sorted(set(bp) | set(rp)) if bp.get(k) != rp.get(k)]
            bv, rv = (bm.get("card") or {}).get("version"), (rf[rk].get("card") or {}).get("version")
            if bv != rv:
                changed.append(f"card version: {bv} -> {rv}")
            checks.append(Check(name, "*", "params", bk, rk, result=FAIL,
                                detail="parameters changed: " + ("; ".join(changed) or "hash differs")))
            pairs.append((bk, rk))
            used.add(rk)
        else:
            checks.append(Check(name, "*", "present", bk, "missing", result=FAIL if require_all else INFO,
                                detail=f"filter {bk} is in the baseline but not in the run"
                                       + ("" if require_all else ": not compared (--require-all: a failure)")))
    for rk, rm in rf.items():
        if rk not in used and rk not in bf:
            checks.append(Check(rm.get("name", rk), "*", "present", "missing", rk, result=INFO,
                                detail="new filter (not in the baseline)"))
    return pairs


def compare_runs(baseline, run, tolerances: dict | None = None, max_time_ratio: float | None = None,
                 quiet=None, require_all: bool = False) -> list[Check]:
    """All checks of ``run`` against ``baseline`` (RunResult objects or paths/ids). Filters,
    datasets and scans of the baseline that the run lacks are "not compared" notes, or
    failures with ``require_all``."""
    from snowbench import results as R

    try:
        b = baseline if hasattr(baseline, "manifest") else R.load_run(baseline)
        r = run if hasattr(run, "manifest") else R.load_run(run)
        brec, rrec = b.records, r.records
    except (FileNotFoundError, ValueError) as exc:
        raise ReportError(str(exc)) from None
    tol = default_tolerances()
    tol.update(tolerances or {})
    bman, rman = b.manifest, r.manifest
    checks: list[Check] = []
    bd, rd = bman.get("datasets", {}) or {}, rman.get("datasets", {}) or {}
    dkeys = list(dict.fromkeys(list(bd) + list(brec["dataset_key"].dropna().unique())))
    for dk in dkeys:
        if dk not in rd and dk not in set(rrec["dataset_key"].dropna()):
            checks.append(Check("*", dk, "present", dk, "missing", result=FAIL if require_all else INFO,
                                detail=f"dataset {dk} not in the run" + ("" if require_all else ": not compared")))
        elif bd.get(dk, {}).get("fingerprint") != rd.get(dk, {}).get("fingerprint"):
            checks.append(Check("*", dk, "fingerprint", str(bd.get(dk, {}).get("fingerprint")),
                                str(rd.get(dk, {}).get("fingerprint")), result=FAIL,
                                detail="the run read different data (dataset fingerprint differs)"))
    bmach = str((bman.get("machine") or {}).get("machine_id", "?b"))
    rmach = str((rman.get("machine") or {}).get("machine_id", "?r"))
    same_machine = bmach == rmach
    pairs = _match_filters(bman, rman, checks, require_all)
    for bk, rk in progress(pairs, desc="compare", quiet=quiet):
        bmeta = (bman.get("filters") or {}).get(bk, {})
        rmeta = (rman.get("filters") or {}).get(rk, {})
        name = bmeta.get("name", bk)
        det = bool((bmeta.get("card") or {}).get("deterministic", True)) and bool(
            (rmeta.get("card") or {}).get("deterministic", True))
        learned = "learned" in ((bmeta.get("card") or {}).get("family"), (rmeta.get("card") or {}).get("family"))
        for dk in dkeys:
            bg = brec[(brec["filter_key"] == bk) & (brec["dataset_key"] == dk)]
            if not len(bg):
                continue
            rg = rrec[(rrec["filter_key"] == rk) & (rrec["dataset_key"] == dk)]
            # A learned filter run on a GPU is not bit-reproducible (cuDNN kernels, atomics),
            # whatever its card says about CPU runs: judge it by tolerances.
            on_gpu = any(str(d).startswith("cuda") for d in (*bg.get("device", []), *rg.get("device", [])))
            if not len(rg) and not require_all:
                if dk in rd or dk in set(rrec["dataset_key"].dropna()):
                    checks.append(Check(name, dk, "present", bk, "missing", result=INFO,
                                        detail=f"filter {rk} did not run on dataset {dk}: not compared"))
                continue
            checks.extend(_compare_group(name, dk, bg, rg, det and not (learned and on_gpu), tol, same_machine,
                                         bmach, rmach, max_time_ratio, require_all))
    return checks


def _compare_group(name, dk, bg, rg, det, tol, same_machine, bmach, rmach, max_time_ratio,
                   require_all: bool = False) -> list[Check]:
    bok = bg[bg["status"] == "ok"].set_index("scan_index")
    rok = rg[rg["status"] == "ok"].set_index("scan_index")
    out, common = _coverage_checks(name, dk, bg, rg, bok, rok, require_all)
    # Pooled over the scans both runs have, so that a longer run is not judged by its extra scans.
    pb, pr = _pooled(bok.loc[common]), _pooled(rok.loc[common])
    if det:
        out.append(_count_check(name, dk, bok, rok, common, len(rg)))
    out += _metric_checks(name, dk, pb, pr, det, tol)
    out.append(_time_check(name, dk, pb, pr, same_machine, bmach, rmach, max_time_ratio))
    return out


def _coverage_checks(name, dk, bg, rg, bok, rok, require_all: bool) -> tuple[list[Check], list]:
    """Which scans the two runs share: missing, failed, recovered and extra scans, scan ids
    that differ; and the scan indices both have as ok (the ones compared)."""
    out = []
    rall = rg.set_index("scan_index")
    missing = sorted(set(bg["scan_index"]) - set(rg["scan_index"]))
    failed = sorted(set(bok.index) & set(rall.index) - set(rok.index))
    if missing:
        out.append(Check(name, dk, "scans", str(len(bg)), str(len(rg)), result=FAIL if require_all else INFO,
                         detail=f"{len(missing)} baseline scan(s) missing in the run (indices {missing[:5]})"
                                + ("" if require_all else ": not compared")))
    if failed:
        err = str(rall.loc[failed[0], "error"]) if "error" in rall else ""
        out.append(Check(name, dk, "errors", "0", str(len(failed)), result=FAIL,
                         detail=f"{len(failed)} scan(s) failed in the run only (first {failed[0]}: {err})"))
    recovered = sorted((set(bg["scan_index"]) - set(bok.index)) & set(rok.index))
    if recovered:
        out.append(Check(name, dk, "errors", str(len(recovered)), "0", result=INFO,
                         detail=f"{len(recovered)} scan(s) failed in the baseline but succeed in the run "
                                "(not compared; regenerate the baseline)"))
    common = sorted(set(bok.index) & set(rok.index))
    extra = sorted(set(rg["scan_index"]) - set(bg["scan_index"]))
    if extra:
        out.append(Check(name, dk, "scans", str(len(bg)), str(len(rg)), result=INFO,
                         detail=f"{len(extra)} run scan(s) not in the baseline (indices {extra[:5]}) are not "
                                f"compared; every row of this filter and dataset uses the {len(common)} scan(s) "
                                "both runs have"))
    out += _scan_id_checks(name, dk, bok, rok, common)
    return out, common


def _scan_id_checks(name, dk, bok, rok, common) -> list[Check]:
    """A failed check when a shared scan index holds different scans in the two runs."""
    if not ("scan_id" in bok and "scan_id" in rok and common):
        return []
    ids_b = bok.loc[common, "scan_id"].astype(str)
    ids_r = rok.loc[common, "scan_id"].astype(str)
    bad = ids_b[ids_b != ids_r]
    if not len(bad):
        return []
    return [Check(name, dk, "scan ids", result=FAIL,
                  detail=f"{len(bad)} scan index(es) hold different scans (first {bad.index[0]}: "
                         f"{bad.iloc[0]} vs {ids_r.loc[bad.index[0]]})")]


def _count_check(name, dk, bok, rok, common, n_run: int) -> Check:
    """Exact per-scan counts of a deterministic filter over the shared scans."""
    cols = [c for c in COUNT_COLUMNS if c in bok and c in rok]
    a = bok.loc[common, cols].astype(float).to_numpy()
    c = rok.loc[common, cols].astype(float).to_numpy()
    diff = ~((a == c) | (np.isnan(a) & np.isnan(c)))  # (S, K) True where a count moved
    bad_rows = np.flatnonzero(diff.any(1))
    if bad_rows.size:
        i = bad_rows[0]
        first = ", ".join(f"{cols[j]} {a[i, j]:.0f}->{c[i, j]:.0f}" for j in np.flatnonzero(diff[i]))
        return Check(name, dk, "per-scan counts", f"{len(common)} scans", f"{bad_rows.size} differ",
                     tolerance="exact", result=FAIL, detail=f"deterministic filter: scan {common[i]}: {first}")
    return Check(name, dk, "per-scan counts", f"{len(common)} scans",
                 "identical" + (f" ({len(common)} of {n_run})" if n_run != len(common) else ""), tolerance="exact")


def _metric_checks(name, dk, pb, pr, det, tol) -> list[Check]:
    """One row per label metric and the removed fraction: pooled values of both runs; a pass or
    fail within ``tol`` (decided by the exact counts instead for a deterministic filter)."""
    out = []
    for m in (*label_metrics(), "removed_fraction"):
        vb, vr = pb[m], pr[m]
        if math.isnan(vb) and math.isnan(vr):
            continue
        d = vr - vb
        if det:
            # Decided by the exact counts above; the metric rows show how far it moved.
            res = INFO
            t = "exact"
        else:
            t = f"±{tol[m]:g}"
            res = PASS if (not math.isnan(d) and abs(d) <= tol[m] + 1e-12) else FAIL
        out.append(Check(name, dk, m, _f(vb), _f(vr), _f(d) if not math.isnan(d) else "n/a", t, res))
    return out


def _time_check(name, dk, pb, pr, same_machine, bmach, rmach, max_time_ratio) -> Check:
    """Median ms of both runs: their ratio on one machine (a check with ``max_time_ratio``),
    not comparable across machines."""
    if not same_machine:
        return Check(name, dk, "ms_median", _f(pb["ms_median"], 2), _f(pr["ms_median"], 2), "",
                     "not comparable", INFO, f"different machines: {bmach} vs {rmach}")
    ratio = pr["ms_median"] / pb["ms_median"] if pb["ms_median"] > 0 else math.nan
    res = INFO
    t = ""
    if max_time_ratio is not None:
        t = f"≤ {max_time_ratio:g}×"
        res = PASS if np.isfinite(ratio) and ratio <= max_time_ratio else FAIL
    return Check(name, dk, "ms_median", _f(pb["ms_median"], 2), _f(pr["ms_median"], 2),
                 f"×{ratio:.2f}" if np.isfinite(ratio) else "n/a", t, res)


def format_checks(checks: list[Check], show_all: bool = True) -> str:
    """The checks (``show_all=False``: the failed ones) as plain aligned text, by the one table
    renderer (:class:`snowbench.report.render.Table`); details are listed below the table."""
    from snowbench.report.render import Col, Table

    rows = [asdict(c) for c in checks if show_all or c.result == FAIL]
    if not rows:
        return "" if checks and not show_all else "(nothing to compare)"
    names = [f for f in rows[0] if f != "detail"]
    t = Table([Col(n) for n in names])
    for r in rows:
        t.add([str(r[n]) for n in names])
    return t.text()


def _parse_tol(items) -> dict:
    out = {}
    for it in items or []:
        k, sep, v = it.partition("=")
        known = default_tolerances()
        if not sep or k not in known:
            raise argparse.ArgumentTypeError(
                f"--tol expects METRIC=VALUE with METRIC in {', '.join(known)}, got {it!r}")
        try:
            out[k] = float(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"--tol {it!r}: {v!r} is not a number") from None
    return out


def compare_main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="snowbench compare", description=(
        "Metric drift of RUN against BASELINE: exact per-scan counts for deterministic filters, "
        "tolerances for learned ones, timing ratios only on the same machine. Exit 1 on drift."))
    ap.add_argument("baseline", metavar="BASELINE", help="baseline run directory or run id (e.g. results/baselines/wads-mini)")
    ap.add_argument("run", metavar="RUN", help="run directory or run id")
    ap.add_argument("--tol", action="append", metavar="METRIC=VALUE",
                    help="absolute tolerance for non-deterministic filters (repeatable); defaults: "
                         + ", ".join(f"{k}={v:g}" for k, v in default_tolerances().items()))
    ap.add_argument("--max-time-ratio", type=float, default=None,
                    help="fail when run/baseline median ms exceeds this on the same machine (default: report only)")
    ap.add_argument("--require-all", action="store_true",
                    help="fail when the run lacks a filter, dataset or scan of the baseline (default: compare what "
                         "both runs hold and name the rest as not compared)")
    ap.add_argument("--failures-only", action="store_true", help="print only the failing rows of the table")
    ap.add_argument("--json", metavar="PATH", help="also write the checks as JSON")
    ap.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        tol = _parse_tol(args.tol)
    except argparse.ArgumentTypeError as exc:
        ap.error(str(exc))
    try:
        checks = compare_runs(args.baseline, args.run, tol, args.max_time_ratio, quiet=True if args.quiet else None,
                              require_all=args.require_all)
    except ReportError as exc:
        print(f"snowbench compare: error: {exc}", file=sys.stderr)
        return 2
    table = format_checks(checks, show_all=not args.failures_only)
    if table:
        print(table)
    fails = [c for c in checks if c.result == FAIL]
    unwritten = args.json and not _write_json(args.json, checks)
    notes = [c for c in checks if c.result == INFO and c.detail]
    if notes:
        print("\nnotes:")
        for c in notes:
            print(f"  {c.filter} / {c.dataset} / {c.check}: {c.detail}")
    if fails:
        print(f"\ncompare: FAIL — {len(fails)} check(s) beyond tolerance or missing:")
        for c in fails:
            print(f"  {c.filter} / {c.dataset} / {c.check}: {c.detail or f'{c.baseline} -> {c.run}'}")
        return EXIT_UNWRITTEN if unwritten else 1
    print(f"\ncompare: ok — {len(checks)} checks, no drift; {coverage_text(checks)}")
    return EXIT_UNWRITTEN if unwritten else 0


#: exit status of ``snowbench compare`` when the ``--json`` file could not be written (drift is 1)
EXIT_UNWRITTEN = 4


def _write_json(path, checks) -> bool:
    """Write the checks to ``path``; False (after one line on stderr naming the file) when it
    cannot be written."""
    from snowbench.results import atomic_write_text

    try:
        atomic_write_text(path, json.dumps([asdict(c) for c in checks], indent=2) + "\n")
    except OSError as exc:
        print(f"snowbench compare: error: cannot write --json {path}: {exc.strerror or exc}", file=sys.stderr)
        return False
    return True


def coverage_text(checks: list[Check]) -> str:
    """What the checks compared, and what they left out (baseline filters, datasets or scans the
    run lacks, scans only in the run, new filters)."""
    pairs = {(c.filter, c.dataset) for c in checks if c.check == "removed_fraction"}
    scans = [c for c in checks if c.check == "per-scan counts"]
    n_scans = max((int(c.baseline.split()[0]) for c in scans if c.baseline.split()[0].isdigit()), default=None)
    text = f"compared {len(pairs)} filter × dataset pair(s)" + (f" on up to {n_scans} scan(s) each" if n_scans else "")
    absent = [c.filter for c in checks if c.result == INFO and c.check == "present" and c.run == "missing"
              and c.dataset == "*"]
    if absent:
        text += f"; not compared (baseline only): {len(absent)} filter(s): {', '.join(absent)}"
    left = [c for c in checks if c.result == INFO and c.check in ("scans", "present", "errors")
            and not (c.check == "present" and c.run == "missing" and c.dataset == "*")]
    if left:
        text += f"; not compared: {len(left)} other item(s) (see notes)"
    return text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(compare_main())
