"""A run directory made of fake work units (records and range-bin rows only, no filter runs),
for tests and for measuring what ``RunStore.finalize`` holds as the scans grow.

``fake_run(path, n_units, scans_per_unit)`` writes the manifest and the parts through
``RunStore.write_part`` and returns (store manifest, units, every record dict written, every
range-bin row written in plan order). Counts are random but consistent (tp + fn = labelled snow
points); the second dataset is unlabelled (no confusion counts), one scan in 97 failed
(``status`` error, counts empty), and every 50th unit failed as a whole (no records).
"""

from __future__ import annotations

import numpy as np

from snowbench.executors.base import UnitResult
from snowbench.plan import DatasetSpec, FilterSpec, WorkUnit
from snowbench.results import RANGE_BINS
from snowbench.store import RunStore

FILTERS = [("dror", "dror-1a2b3c4d", "123456789012"), ("lior", "lior-5e6f7a8b", "5e6f7a8b9c0d")]
DATASETS = [("wads", "wads-aaaa11", True), ("cadc", "cadc-bbbb22", False)]


def _units(n_units: int, scans_per_unit: int) -> list[WorkUnit]:
    units, i = [], 0
    while len(units) < n_units:
        for fname, fkey, _ in FILTERS:
            for dname, dkey, _ in DATASETS:
                if len(units) < n_units:
                    scans = tuple(range(i * scans_per_unit, (i + 1) * scans_per_unit))
                    units.append(WorkUnit(FilterSpec.of(fname), fkey, DatasetSpec.of(dname), dkey, f"{i % 7:02d}", scans))
        i += 1
    return units


def _record(u: WorkUnit, idx: int, g, labelled: bool, phash: str) -> dict:
    n = int(g.integers(50_000, 130_000))
    rec = {"run_id": "fake", "filter_key": u.filter_key, "filter": u.filter.name, "params_hash": phash,
           "dataset_key": u.dataset_key, "dataset": u.dataset.name, "scan_index": idx, "scan_id": f"{u.dataset.name}/{idx:06d}",
           "sequence": u.sequence if idx % 5 else None, "n_points": n, "n_pred_snow": int(g.integers(0, n // 10)),
           "latency_ms": float(g.gamma(2.0, 20.0)), "device": "cpu", "status": "ok", "error": None,
           "host": "vm", "machine_id": "7bdaf29b70dc", "worker": f"pid {1000 + idx % 3}"}
    if labelled:
        snow = int(g.integers(0, n // 8))
        tp = int(g.integers(0, snow + 1))
        fp = int(g.integers(0, n - snow + 1) // 20)
        rec.update(n_label_snow=snow, tp=tp, fn=snow - tp, fp=fp, tn=n - snow - fp, ignored=0)
    if idx % 97 == 13:
        rec.update({k: None for k in ("n_points", "n_pred_snow", "n_label_snow", "tp", "fp", "fn", "tn", "ignored", "latency_ms")})
        rec.update(status="error", error="ValueError: a fake failure, with a comma")
    return rec


def _bins(u: WorkUnit, rec: dict, g, labelled: bool) -> list[dict]:
    rows = []
    for _, _, name in RANGE_BINS:
        row = {"bin": name, "n_points": int(g.integers(0, 30_000)), "n_pred_snow": int(g.integers(0, 300)),
               "filter_key": u.filter_key, "dataset_key": u.dataset_key, "scan_index": rec["scan_index"]}
        if labelled:
            row.update(tp=int(g.integers(0, 99)), fp=int(g.integers(0, 99)), fn=int(g.integers(0, 99)),
                       tn=int(g.integers(0, 9999)), ignored=0)
        rows.append(row)
    return rows


def fake_run(path, n_units: int, scans_per_unit: int = 1, seed: int = 0):
    g = np.random.default_rng(seed)
    units = _units(n_units, scans_per_unit)
    phash = {k: h for _, k, h in FILTERS}
    lab = {k: v for _, k, v in DATASETS}
    manifest = {"run_id": "fake", "status": "incomplete", "filters": {k: {"params_hash": h} for _, k, h in FILTERS},
                "datasets": {k: {"scan_ids": [f"{n}/{i:06d}" for i in range(n_units * scans_per_unit + 1)]} for n, k, _ in DATASETS},
                "in_sample": {}}
    records, bins = [], []
    with RunStore(path) as store:
        store.start(manifest)
        for j, u in enumerate(units):
            res = UnitResult(u.unit_id)
            if j % 50 == 49:
                res.error = "worker died (a fake failure)"
            else:
                for idx in u.scan_indices:
                    rec = _record(u, idx, g, lab[u.dataset_key], phash[u.filter_key])
                    res.records.append(rec)
                    if rec["status"] == "ok":
                        res.range_bins.extend(_bins(u, rec, g, lab[u.dataset_key]))
            records.extend(res.records)
            bins.extend(res.range_bins)
            store.write_part(res)
    return manifest, units, records, bins
