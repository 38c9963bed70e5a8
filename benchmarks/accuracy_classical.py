"""Accuracy of the classical filters on wads-mini (de-duplicated, default parameters).

Prints precision, recall, F1, F3, F5 and IoU of the snow class (label 110) for each filter,
pooled over all points of all frames ("micro", 3D-OutDet's protocol) and per frame (mean ±
sample std over frames, "macro", the seed paper's protocol), next to the published WADS figures
of docs/sources.md#published-results. The filters run through :func:`snowbench.run_benchmark` (one
run, every filter a spec; ``--out`` names its directory), so the numbers come with a run directory
and its manifest (``snowbench show DIR`` prints the harness's own tables of it); the tables here
are computed from the run's per-scan counts with ``snowbench.metrics``.

    nice .venv/bin/python benchmarks/accuracy_classical.py
    nice .venv/bin/python benchmarks/accuracy_classical.py --filters dror dsor --param dror.azimuth_resolution_deg=0.16
    nice .venv/bin/python benchmarks/accuracy_classical.py --raw     # with duplicates (not the protocol)

D-LIOR is stateful: the run resets it at the start of the sequence and feeds it the frames in order.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _wads import WADS_MINI  # noqa: E402

from snowbench.metrics import per_frame, pooled  # noqa: E402
from snowbench.params import parse_overrides  # noqa: E402
from snowbench.registry import filters as registry  # noqa: E402

METRICS = ("precision", "recall", "f1", "f3", "f5", "iou")
# docs/sources.md#published-results (P, R, F1; protocols differ, see the notes)
PUBLISHED = {
    "dror": [("seed paper (LIORNet), Table performance_compare", 0.764, 0.745, 0.754),
             ("DSOR paper (secondary)", 0.715, 0.919, None)],
    "dsor": [("DSOR paper (secondary)", 0.651, 0.956, None)],
    "lior": [("seed paper (LIORNet)", 0.827, 0.908, 0.866)],
    "dlior": [("seed paper (LIORNet)", 0.918, 0.875, 0.896)],
}


# Documented variants shown beside the defaults (label -> (registry name, params)).
VARIANTS = {
    "dror α=0.16° (launch file)": ("dror", {"azimuth_resolution_deg": 0.16}),
    "dror paper formula": ("dror", {"radius_formula": "paper"}),
    "dror cubic_2021 (code 2021-02..2022-11)": ("dror", {"radius_formula": "cubic_2021"}),
    # docs/classical-lior.md: the LIOR and D-LIOR rows that explain their defaults
    "lior ris_count_self=False": ("lior", {"ris_count_self": False}),
    'lior intensity_comparison="le" (CRFOR gate)': ("lior", {"intensity_comparison": "le"}),
    'lior intensity_threshold_mode="physics"': ("lior", {"intensity_threshold_mode": "physics"}),
    "lior intensity_threshold=1": ("lior", {"intensity_threshold": 1}),
    'lior ris_radius_mode="range"': ("lior", {"ris_radius_mode": "range"}),
    "dlior use_current_frame=False": ("dlior", {"use_current_frame": False}),
    'dlior ris_radius_mode="fixed" (card v1)': ("dlior", {"ris_radius_mode": "fixed"}),
}


def _runs(args, params: dict) -> list:
    """(row label, filter name, parameters) of every row the run scores."""
    runs = [(name, name, params.get(name, {})) for name in args.filters]
    if not args.no_variants:
        runs += [(label, n, kw) for label, (n, kw) in VARIANTS.items() if n in args.filters]
    return runs


def _available(runs: list) -> list:
    """The rows whose filter is registered and can be built and prepared here (others are named and skipped)."""
    out = []
    for label, name, kw in runs:
        if name not in registry:
            print(f"- {name}: skipped (not registered yet)")
            continue
        try:
            registry.create(name, **kw).prepare()
        except ImportError as e:
            print(f"- {name}: skipped ({e})")
            continue
        out.append((label, name, kw))
    return out


def _print_tables(results: dict) -> None:
    print("| filter | aggregation | P | R | F1 | F3 | F5 | IoU |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for name, r in results.items():
        pm, pf = r["pooled"], r["per_frame"]
        print(f"| {name} | pooled | " + " | ".join(f"{pm[m]:.3f}" for m in METRICS) + " |")
        print(f"| {name} | per-frame | " + " | ".join(f"{pf[m]['mean']:.3f} ± {pf[m]['std']:.3f}" for m in METRICS) + " |")
        for src, P, R, F1 in PUBLISHED.get(name, []):
            f1 = f"{F1:.3f}" if F1 is not None else "–"
            print(f"| {name} | published: {src} | {P:.3f} | {R:.3f} | {f1} | – | – | – |")
    print("\nParameters: " + "; ".join(f"{n}({', '.join(f'{k}={v!r}' for k, v in r['params'].items())})"
                                      for n, r in results.items()))


def main():
    import time

    from snowbench.nn.study import evaluate, frame_counts
    from snowbench.runner import DatasetSpec, FilterSpec

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--filters", nargs="*", default=["dror", "dsor", "lior", "dlior", "ddior", "ror", "sor"])
    p.add_argument("--param", action="append", help="filter.param=value, repeatable (values as in snowbench run --set)")
    p.add_argument("--raw", action="store_true", help="keep duplicates (not the evaluation protocol)")
    p.add_argument("--no-variants", action="store_true", help="skip the variant rows (DROR, LIOR, D-LIOR)")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.add_argument("--out", default=None, metavar="DIR", help="run directory (default runs/accuracy-classical-YYYYmmdd-HHMMSS)")
    args = p.parse_args()
    if not (WADS_MINI / "sequences").is_dir():
        raise SystemExit(f"wads-mini not found at {WADS_MINI} (expected the ../shared/data folder beside the repository)")
    runs = _available(_runs(args, parse_overrides(args.param, option="--param")))
    dataset = DatasetSpec.of("wads", root=str(WADS_MINI), dedup=not args.raw)
    specs = [FilterSpec.of(name, **kw) for _, name, kw in runs]
    run_dir = Path(args.out or f"runs/accuracy-classical-{time.strftime('%Y%m%d-%H%M%S')}")
    evaluate(list(dict.fromkeys(specs)), dataset, run_dir=run_dir, command="benchmarks/accuracy_classical.py " + " ".join(sys.argv[1:]))
    scans = dataset.build()
    n_points = n_snow = 0
    for i in range(len(scans)):
        s = scans.load(i)
        n_points, n_snow = n_points + len(s), n_snow + int((s.label == 1).sum())
    print(f"## Classical filters on wads-mini ({len(scans)} frames of sequence 36, {n_points} points, "
          f"{n_snow} snow, {'raw' if args.raw else 'de-duplicated'}, positive class 110)\n")
    results = {}
    for (label, _, _), spec, counts in zip(runs, specs, frame_counts(run_dir, specs), strict=True):
        results[label] = {"params": spec.build().get_params(), "pooled": pooled(counts, METRICS),
                          "per_frame": per_frame(counts, METRICS), "counts": [c.as_dict() for c in counts]}
    _print_tables(results)
    print(f"\nrun: {run_dir} (snowbench show {run_dir})")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
