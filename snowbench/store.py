"""The run store: one run directory, written by the coordinator alone (the last step of
plan -> execute -> evaluate -> store).

Layout: see :mod:`snowbench.results`. The API is small on purpose, so the storage format can
change behind it:

- :meth:`RunStore.start` / :meth:`RunStore.resume` (inside ``with RunStore(path)``, which holds its lock): a new run's
  manifest, or an interrupted run's manifest checked against this invocation and its data;
- :meth:`RunStore.write_part`: one finished work unit (its kept arrays, score sample and records);
- :meth:`RunStore.done_units` / :meth:`RunStore.iter_parts`: what is stored so far;
- :meth:`RunStore.finalize`: the run's tables (``records.csv``, ``range_bins.csv``, ``scores/``,
  ``summary.csv``) and final status, after which the parts are removed;
- :func:`run_status` (what a sweep's phase resumes), :func:`read_invocation`, :func:`load_run`
  and :class:`~snowbench.results.RunResult` (``summary()``) to read a run back.

Parts are written without an fsync each (the hot path of a run): every file is still replaced
atomically, and each part lists the files it wrote with their sizes, so a part whose files did
not all reach the disk (an operating-system crash) reads as not done and its unit is rerun. The
kept arrays are synced once, in :meth:`RunStore.finalize`, before the manifest says ``complete``;
the tables and the manifest are written with an fsync.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import shlex
import shutil
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from snowbench import columnar
from snowbench.columnar import copy_parquet, merge_bottom_k, sample_manifest_entry, typed_frame, write_parquet
from snowbench.plan import INVOCATION_KEYS, DatasetSpec, FilterSpec, RunError, WorkUnit, _short_hash
from snowbench.provenance import git_info, machine_info, package_versions, thread_info
from snowbench.results import (
    INT_RECORD_COLUMNS,
    RECORD_COLUMNS,
    STR_RECORD_COLUMNS,
    RunLock,
    RunLockLostError,
    RunResult,
    atomic_path,
    atomic_save_npz,
    atomic_write_text,
    fsync_file,
    load_run,
    records_csv_text,
    summarize_parquet_once,
    write_json,
)
from snowbench.seen import in_sample_from_meta

__all__ = ["RunStore", "read_invocation", "read_manifest", "run_status", "is_finished", "new_manifest", "new_run_id", "failed_unit_records",
           "load_run", "RunResult", "tables_to_parquet"]

log = logging.getLogger("snowbench.store")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def new_run_id(payload: Any) -> str:
    """``<UTC time>-<hash>``: sortable by start time, unique per call."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return f"{stamp}-{_short_hash([payload, time.time_ns()], 6)}"


def argv_command() -> str:
    return " ".join(shlex.quote(a) for a in sys.argv)


def read_manifest(run_dir: Path) -> dict:
    """The manifest of the run in ``run_dir``; RunError when it is not a readable run."""
    p = Path(run_dir) / "manifest.json"
    if Path(run_dir).exists() and not Path(run_dir).is_dir():
        raise RunError(f"{run_dir} is a file, not a run directory; --resume takes the directory of an earlier run")
    if not Path(run_dir).is_dir():
        raise RunError(f"{run_dir} does not exist; --resume takes the directory of an earlier run")
    if not p.is_file():
        raise RunError(f"{run_dir} is not a snowbench run (it has no manifest.json)")
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunError(f"{p} is unreadable ({exc}); this run cannot be resumed") from None


def run_status(run_dir: str | os.PathLike) -> str | None:
    """The stored status of the run in ``run_dir`` (``incomplete``, ``complete``,
    ``complete_with_errors``), or None when it holds no run yet."""
    p = Path(run_dir) / "manifest.json"
    if not p.exists():
        return None
    return read_manifest(Path(run_dir)).get("status") or "incomplete"


def is_finished(status: str | None) -> bool:
    """True for the statuses of a run with every unit stored (nothing to resume)."""
    return status in ("complete", "complete_with_errors")


def read_invocation(run_dir: str | os.PathLike) -> dict:
    """The stored invocation of a run: ``{"filters": [FilterSpec], "datasets": [DatasetSpec],
    "max_scans", "keep_arrays", "warmup", "scores", "seed"}`` — what ``--resume RUN_DIR`` reruns."""
    manifest = read_manifest(Path(run_dir))
    inv = manifest.get("invocation")
    if not inv:
        raise RunError(f"{run_dir} was written by an older snowbench that did not store its invocation; "
                       "resume it by repeating its original flags with --resume")
    out = {k: inv.get(k) for k in INVOCATION_KEYS}
    out["filters"] = [FilterSpec.of(f["name"], **f["params"]) for f in inv["filters"]]
    out["datasets"] = [DatasetSpec.of(d["name"], **d["params"]) for d in inv["datasets"]]
    return out


def _resume_diffs(manifest: dict, invocation: dict, fmeta: dict, dmeta: dict) -> list[str]:
    stored = manifest.get("invocation") or {}
    diffs = []
    for what, given in (("filters", fmeta), ("datasets", dmeta)):
        have = sorted(manifest.get(what, {}))
        if have != sorted(given):
            diffs.append(f"{what} (stored {', '.join(have)}; given {', '.join(sorted(given))})")
    for k in INVOCATION_KEYS:
        if k in stored and stored[k] != invocation[k]:
            diffs.append(f"{k} (stored {stored[k]!r}, given {invocation[k]!r})")
    return diffs


def check_resume(run_dir: Path, manifest: dict, invocation: dict, fmeta: dict, dmeta: dict) -> None:
    """RunError unless this invocation and the data identity of pre-flight match the stored run."""
    diffs = _resume_diffs(manifest, invocation, fmeta, dmeta)
    if diffs:
        raise RunError(f"cannot resume {run_dir}: this invocation differs from the stored run in "
                       f"{'; '.join(diffs)}. Run `snowbench run --resume {run_dir}` with no other flags "
                       "to continue it as stored")
    for dkey, meta in dmeta.items():
        old = manifest["datasets"][dkey]
        for field_ in ("fingerprint", "data_stamp", "scan_ids"):
            if field_ in old and old[field_] != meta[field_]:
                raise RunError(f"cannot resume {run_dir}: the data of dataset {meta['name']!r} changed since the "
                               f"run started ({field_} differs); start a new run")


def refuse_existing(run_dir: Path) -> None:
    """RunError when ``run_dir`` holds a run, or is something other than an empty folder."""
    if (run_dir / "manifest.json").exists():
        raise RunError(f"{run_dir} already holds a run; continue it with `snowbench run --resume {run_dir}`, "
                       "or choose another --out")
    if run_dir.exists() and (not run_dir.is_dir() or any(p.name != ".lock" for p in run_dir.iterdir())):
        raise RunError(f"output directory {run_dir} exists and is not a snowbench run; choose another --out")


def new_manifest(run_id: str, *, invocation: dict, fmeta: dict, dmeta: dict, executor, command: str | None) -> dict:
    """The manifest of a run that starts now (status ``incomplete``)."""
    return {
        "run_id": run_id, "status": "incomplete", "started_at": _now(), "finished_at": None,
        "snowbench_version": package_versions().get("snowbench"),
        "command": command or argv_command(), "invocation": invocation,
        "git": git_info(), "versions": package_versions(), "machine": machine_info(),
        "threads": thread_info(executor.jobs), "executor": executor.describe(), "seed": invocation["seed"],
        "timing": {"warmup_scans": invocation["warmup"], "clock": "time.perf_counter", "cuda_sync": True,
                   "timed": "predict_snow only, one scan at a time; for filters whose score is free "
                            "(score_is_free) predict_with_score, mask and score together",
                   "timed_call": {k: v["timed_call"] for k, v in fmeta.items()}},
        "max_scans": invocation["max_scans"], "keep_arrays": invocation["keep_arrays"],
        "filters": fmeta, "datasets": dmeta,
        # Which filters saw the evaluated scans (trained, tuned, calibrated): snowbench.seen.
        "in_sample": in_sample_from_meta(fmeta, dmeta),
    }


def failed_unit_records(unit: WorkUnit, manifest: dict, error: str) -> list[dict]:
    """One ``error`` record per scan of a unit that failed as a whole (the only place they are made)."""
    scan_ids = manifest["datasets"].get(unit.dataset_key, {}).get("scan_ids", [])
    out = []
    for idx in unit.scan_indices:
        rec = dict.fromkeys(RECORD_COLUMNS)
        rec.update(run_id=manifest["run_id"], filter_key=unit.filter_key, filter=unit.filter.name,
                   params_hash=manifest["filters"].get(unit.filter_key, {}).get("params_hash"),
                   dataset_key=unit.dataset_key, dataset=unit.dataset.name, scan_index=idx,
                   scan_id=scan_ids[idx] if idx < len(scan_ids) else None,
                   sequence=unit.sequence, status="error", error=f"unit failed: {error}")
        out.append(rec)
    return out


#: Text columns of the range-bin table.
RANGE_BIN_STR_COLUMNS = ("bin", "dataset_key", "filter_key")


def records_frame(records: list[dict]):
    """The records ``records`` (dicts) as a DataFrame of :data:`~snowbench.results.RECORD_COLUMNS`
    with the types of the Parquet files: counts Int64, text columns strings, ``latency_ms`` float64."""
    return typed_frame(records, RECORD_COLUMNS, INT_RECORD_COLUMNS, STR_RECORD_COLUMNS, float_columns=("latency_ms",))


def range_bins_part(rows: list[dict]):
    """One unit's range-bin rows as a DataFrame, columns in alphabetical order (the order parts
    of earlier versions stored them in, whose JSON was written with sorted keys), counts Int64."""
    cols = sorted({k for r in rows for k in r})
    return typed_frame(rows, cols, [c for c in cols if c not in RANGE_BIN_STR_COLUMNS], RANGE_BIN_STR_COLUMNS)


def write_csv_batches(parquet: Path, csv: Path, fmt) -> None:
    """Write ``csv`` (atomically, with an fsync) from the Parquet table ``parquet``, one batch at
    a time (:func:`snowbench.columnar.iter_chunks`): ``fmt(batch, header)`` is the text of a
    batch, ``header`` True for the first one only. A table without rows gets its header line."""
    import pandas as pd

    with atomic_path(csv) as tmp, open(tmp, "w", encoding="utf-8", newline="") as fh:
        first = True
        for chunk in columnar.iter_chunks(parquet):
            fh.write(fmt(chunk, first))
            first = False
        if first:
            fh.write(fmt(pd.DataFrame(columns=list(columnar.parquet_schema(parquet))), True))


def tables_to_parquet(run_dir: str | os.PathLike) -> list[Path]:
    """Write ``records.parquet`` (and ``range_bins.parquet``) beside the ``records.csv`` (and
    ``range_bins.csv``) of a finished run of an older snowbench, with the types the store gives
    them; the CSV files stay. Returns the files written. After this the run is read from the
    Parquet files (:class:`~snowbench.results.RunResult`), as a run of this version is."""
    import pandas as pd

    run_dir, out = Path(run_dir), []
    for name, to_frame in (("records", records_frame), ("range_bins", range_bins_part)):
        csv = run_dir / f"{name}.csv"
        if not csv.exists():
            continue
        text = pd.read_csv(csv, dtype=str, keep_default_na=False, na_values=[""])
        rows = text.astype(object).where(text.notna(), None).to_dict("records")
        frame = to_frame(rows) if rows else to_frame([dict.fromkeys(text.columns)]).iloc[:0]
        if name == "range_bins":
            frame = frame[list(text.columns)]  # the CSV's column order
        with atomic_path(run_dir / f"{name}.parquet") as tmp:
            write_parquet(tmp, frame)
        out.append(run_dir / f"{name}.parquet")
    return out


def _load_npz(path: Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _merged_sample(paths: list[Path]):
    """(DataFrame of score, label, scan_index, weight; method) of the score-sample parts
    ``paths`` of one (dataset, filter). Parts written by this version hold a bottom-k sample
    with keys and ``n_scored``; a part of an older snowbench (a resumed run) holds a per-scan
    sample with weights, and then the samples are concatenated, each point weighted by the
    points it stands for."""
    import pandas as pd

    keyed = []
    for p in paths:
        with np.load(p) as z:
            keyed.append("key" in z.files)
    if all(keyed):
        n_scored = 0

        def samples():
            nonlocal n_scored
            for p in paths:
                part = _load_npz(p)
                n_scored += int(part.pop("n_scored"))
                yield part

        merged = merge_bottom_k(samples(), columnar.SCORE_SAMPLE_TOTAL)
        n = len(merged["key"])
        weight = np.full(n, n_scored / max(n, 1), np.float32)
        cols = {"score": merged["score"], "label": merged["label"], "scan_index": merged["scan_index"], "weight": weight}
        return pd.DataFrame(cols), "bottom-k"
    frames = []
    for p in paths:
        part = _load_npz(p)
        if "key" in part:
            n = len(part["key"])
            part["weight"] = np.full(n, int(part["n_scored"]) / max(n, 1), np.float32)
        frames.append(pd.DataFrame({c: part[c] for c in ("score", "label", "scan_index", "weight")}))
    return pd.concat(frames, ignore_index=True), "per-scan"


class RunStore:
    """The run directory ``path``; one process writes it at a time (``with RunStore(path) as store``)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.manifest: dict = {}
        self._lock: RunLock | None = None
        self._scenes: dict[str, int] = {}  # scene files this process wrote: relative path -> size
        self._manifest_ino: int | None = None  # the inode of the manifest this process last wrote

    # -- opening ------------------------------------------------------------------------------
    def check_new(self) -> None:
        """Before the lock: a folder that is not a run is refused without being touched."""
        if not (self.path / "manifest.json").exists():
            refuse_existing(self.path)

    def __enter__(self) -> RunStore:
        """Hold the run's lock (:class:`~snowbench.results.RunLock`) until the ``with`` block ends;
        another process writing the run is :class:`~snowbench.results.RunLockedError` (with its pid)."""
        self._lock = RunLock(self.path).acquire()
        return self

    def __exit__(self, *exc) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def start(self, manifest: dict) -> dict:
        """Write the manifest of a new run (RunError if the directory holds anything)."""
        refuse_existing(self.path)  # again, now that the lock is held
        self.manifest = manifest
        self.write_manifest()
        return manifest

    def resume(self, invocation: dict, fmeta: dict, dmeta: dict, *, executor, command: str | None,
               retry_failed: bool = False) -> dict:
        """The stored manifest of an interrupted run, checked against this invocation and data.

        ``retry_failed``: also (or, for a ``complete_with_errors`` run, only) the units stored
        with a failed scan or as failed units run again: their parts are removed here, the run is
        ``incomplete`` again until :meth:`finalize`, and the manifest's ``resumed_at`` entry
        lists them under ``retry_failed``."""
        manifest = read_manifest(self.path)
        status = manifest.get("status") or "incomplete"
        if is_finished(status) and not (retry_failed and status == "complete_with_errors"):
            hint = (f"; rerun its failed units with `snowbench run --resume {self.path} --retry-failed`"
                    if status == "complete_with_errors" else " (start a new run instead)")
            raise RunError(f"run {self.path} is already {status}; nothing to resume{hint}")
        check_resume(self.path, manifest, invocation, fmeta, dmeta)
        entry = {"at": _now(), "executor": executor.describe(), "command": command or argv_command()}
        self.manifest = manifest
        if retry_failed:
            if status == "complete_with_errors" and not (self.path / "parts").is_dir():
                raise RunError(f"cannot retry the failed units of {self.path}: its parts/ folder was removed "
                               "(an older snowbench removed it at the end of every run); start a new run")
            entry["retry_failed"] = self._drop_failed_parts()
            manifest["status"], manifest["finished_at"] = "incomplete", None
        manifest.setdefault("resumed_at", []).append(entry)
        self.write_manifest()
        return manifest

    def discard_if_empty(self, *, remove_dir: bool) -> bool:
        """Remove what :meth:`start` wrote when no unit is stored yet (a run refused before any
        work leaves nothing behind); ``remove_dir``: the directory too, if then empty. True if
        removed."""
        parts = self.path / "parts"
        if parts.is_dir() and any(parts.iterdir()):
            return False
        try:
            self.check_writer()
        except RunLockLostError:
            return False
        for name in ("manifest.json", ".lock"):
            (self.path / name).unlink(missing_ok=True)
        for name in ("parts", "arrays"):
            shutil.rmtree(self.path / name, ignore_errors=True)
        if remove_dir:
            try:
                self.path.rmdir()
            except OSError:
                pass  # something else is in it: left alone
        return True

    def _drop_failed_parts(self) -> list[str]:
        """Remove the parts of units that failed or have a failed scan; their unit ids."""
        failed = [p["unit_id"] for p in self.iter_parts()
                  if p.get("error") or p.get("n_failed_scans") or any(r.get("status") == "error" for r in p.get("records") or [])]
        for uid in failed:
            for rel in (f"parts/{uid}.json", f"parts/scores/{uid}.npz", f"parts/records/{uid}.parquet",
                        f"parts/records/{uid}.failed.parquet", f"parts/range_bins/{uid}.parquet"):
                (self.path / rel).unlink(missing_ok=True)
        return failed

    def check_writer(self) -> None:
        """RunLockLostError (:class:`~snowbench.results.RunLockLostError`) unless this process
        still holds the directory it locked and the manifest there is the one it last wrote."""
        if self._lock is not None:
            self._lock.check()
        if self._manifest_ino is None:
            return
        try:
            ino = (self.path / "manifest.json").stat().st_ino
        except OSError:
            ino = None
        if ino != self._manifest_ino:
            raise RunLockLostError(f"the manifest of {self.path} was replaced by another process while this run "
                                   "was writing it; this run stopped without writing its final state there")

    def write_manifest(self) -> None:
        self.check_writer()
        write_json(self.path / "manifest.json", self.manifest)
        self._manifest_ino = (self.path / "manifest.json").stat().st_ino

    # -- parts --------------------------------------------------------------------------------
    def _save(self, rel: str, arrays: dict, files: dict) -> None:
        files[rel] = atomic_save_npz(self.path / rel, durable=False, **arrays)

    def write_part(self, res) -> None:
        """Store one finished unit: arrays first, then the part record that marks it done and
        lists the files written with it."""
        self.check_writer()
        rec = res.records[0] if res.records else {}
        dkey, fkey = rec.get("dataset_key", "_"), rec.get("filter_key", "_")
        files: dict[str, int] = {}
        for idx, entry in res.arrays.items():
            self._save(f"arrays/{dkey}/{fkey}/{idx}.npz", entry, files)
        for idx, scene in res.scene.items():  # shared by every filter: written once per session
            rel = f"arrays/{dkey}/{idx}.npz"
            if rel in self._scenes:
                files[rel] = self._scenes[rel]
            else:
                self._save(rel, scene, files)
                self._scenes[rel] = files[rel]
        if res.score_sample is not None:
            self._save(f"parts/scores/{res.unit_id}.npz", res.score_sample, files)
        records = list(res.records)
        self._write_table(f"parts/records/{res.unit_id}.parquet", records_frame(records), files)
        if res.range_bins:
            self._write_table(f"parts/range_bins/{res.unit_id}.parquet", range_bins_part(res.range_bins), files)
        part = {"unit_id": res.unit_id, "error": res.error, "files": files, "n_records": len(records),
                "n_failed_scans": sum(r.get("status") == "error" for r in records)}
        write_json(self.path / "parts" / f"{res.unit_id}.json", part, durable=False)

    def _write_table(self, rel: str, frame, files: dict) -> None:
        with atomic_path(self.path / rel, durable=False) as tmp:
            write_parquet(tmp, frame)
        files[rel] = (self.path / rel).stat().st_size

    def _intact(self, part: dict) -> bool:
        for rel, size in (part.get("files") or {}).items():
            try:
                if (self.path / rel).stat().st_size != size:
                    return False
            except OSError:
                return False
        return True

    def iter_parts(self) -> Iterator[dict]:
        """Every stored part whose files are all on disk, in unit-id order."""
        d = self.path / "parts"
        if not d.exists():
            return
        for p in sorted(d.glob("*.json")):
            try:
                part = json.loads(p.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError):
                continue  # a part cut short by a crash: its unit runs again
            if self._intact(part):
                yield part

    def done_units(self) -> set[str]:
        return {p["unit_id"] for p in self.iter_parts()}

    # -- finalize -----------------------------------------------------------------------------
    def finalize(self, units: list[WorkUnit]) -> dict:
        """Write the run's tables from its parts and its final status; remove the parts when
        every unit is stored and none failed (a ``complete_with_errors`` run keeps them for
        ``--retry-failed``). The records and range bins go from the parts' Parquet files to the
        run's by one DuckDB query each, and the CSV files and the summary are written from those
        in batches (:meth:`_write_records`), so memory does not grow with the scans. Returns the
        manifest."""
        self.check_writer()
        index: dict[str, dict] = {}  # unit id -> {"error", "files"} of every stored part
        self._write_tables(units, index)
        self._sync_arrays(index)
        import pandas as pd

        in_sample = self.manifest.get("in_sample", {})
        summary = summarize_parquet_once(self.path / "records.parquet", in_sample=in_sample)
        atomic_write_text(self.path / "summary.csv", (summary if len(summary) else pd.DataFrame()).to_csv(index=False))
        complete = all(u.unit_id in index for u in units)
        failed = {u.unit_id: index[u.unit_id]["error"] for u in units if index.get(u.unit_id, {}).get("error")}
        self._close_manifest(failed, complete)
        if self.manifest["status"] == "complete":
            # Every part is now in records.* / range_bins.* / scores/: the resume area is
            # redundant (and the largest folder of a run). Removed only after the manifest says so.
            # A run with failed scans keeps it: --retry-failed reruns those units from it.
            shutil.rmtree(self.path / "parts", ignore_errors=True)
        return self.manifest

    def _write_tables(self, units: list[WorkUnit], index: dict) -> None:
        """:meth:`_write_records` and, in a second thread, :meth:`_write_score_samples`: their
        files are separate and DuckDB releases the GIL while it runs a query, so on two cores
        they take about the time of the longer one. One thread after the other under an
        address-space limit (``ulimit -v``), where a thread's stack and malloc arena count."""
        from snowbench.executors.local import address_space_limit

        if address_space_limit() is not None:
            self._write_records(units, index)
            self._write_score_samples(units)
            return
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(1, thread_name_prefix="finalize-scores") as pool:  # its exit waits for the thread
            samples = pool.submit(self._write_score_samples, units)
            self._write_records(units, index)
            samples.result()

    def _write_records(self, units: list[WorkUnit], index: dict) -> None:
        """records.parquet / records.csv and range_bins.parquet / range_bins.csv from the parts
        (read one at a time); fills ``index`` with each stored part's error and files. Records
        are sorted by filter key, dataset key and scan index (ties: unit id, then the unit's
        order); range-bin rows come in plan order, each unit's in its own order."""
        by_id = {u.unit_id: u for u in units}
        rec_files: dict[str, list[Path]] = {}
        bin_files: dict[str, Path] = {}
        for part in self.iter_parts():
            index[part["unit_id"]] = {"error": part.get("error"), "files": part.get("files") or {}}
            u = by_id.get(part["unit_id"])
            if u is not None:
                rec_files[u.unit_id], bins = self._part_tables(part, u)
                if bins is not None:
                    bin_files[u.unit_id] = bins
        rec_paths = [p for uid in sorted(rec_files) for p in rec_files[uid]]
        if not rec_paths:  # nothing stored: an empty table with the record columns
            rec_paths = [self.path / "parts" / "records" / "_empty.parquet"]
            with atomic_path(rec_paths[0], durable=False) as tmp:
                write_parquet(tmp, records_frame([]))
        with atomic_path(self.path / "records.parquet") as tmp:
            copy_parquet(rec_paths, tmp, columns=RECORD_COLUMNS, order_by="filter_key, dataset_key, scan_index")
        write_csv_batches(self.path / "records.parquet", self.path / "records.csv", records_csv_text)
        if bin_files:
            with atomic_path(self.path / "range_bins.parquet") as tmp:
                copy_parquet([bin_files[u.unit_id] for u in units if u.unit_id in bin_files], tmp)
            write_csv_batches(self.path / "range_bins.parquet", self.path / "range_bins.csv",
                              lambda df, header: df.to_csv(index=False, header=header))

    def _part_tables(self, part: dict, unit: WorkUnit) -> tuple[list[Path], Path | None]:
        """The Parquet files of one part's records (a failed unit's error records first) and
        range-bin rows. A part of an older snowbench holds its rows in its JSON: they are
        written to the same files here, so every part is read the same way."""
        uid, d = unit.unit_id, self.path / "parts"
        rec, bins = d / "records" / f"{uid}.parquet", d / "range_bins" / f"{uid}.parquet"
        if "records" in part:  # written by an older snowbench
            self._write_table(f"parts/records/{uid}.parquet", records_frame(part["records"]), {})
            if part.get("range_bins"):
                self._write_table(f"parts/range_bins/{uid}.parquet", range_bins_part(part["range_bins"]), {})
        out = [rec]
        if part.get("error"):
            failed = d / "records" / f"{uid}.failed.parquet"
            self._write_table(f"parts/records/{uid}.failed.parquet",
                              records_frame(failed_unit_records(unit, self.manifest, part["error"])), {})
            out.insert(0, failed)
        return out, (bins if bins.exists() else None)

    def _write_score_samples(self, units: list[WorkUnit]) -> None:
        """Score samples per (dataset, filter), for PR curves: the units' bottom-k samples merged
        one part at a time (:func:`snowbench.columnar.merge_bottom_k`), so memory holds two
        samples at most, written as ``scores/<dataset>/<filter>.parquet``."""
        groups: dict[tuple[str, str], list[Path]] = {}
        for u in units:  # plan order: the merged sample does not depend on the order units finished in
            p = self.path / "parts" / "scores" / f"{u.unit_id}.npz"
            if p.exists():
                groups.setdefault((u.dataset_key, u.filter_key), []).append(p)
        methods = set()
        for (dkey, fkey), paths in groups.items():
            frame, method = _merged_sample(paths)
            methods.add(method)
            with atomic_path(self.path / "scores" / dkey / f"{fkey}.parquet") as tmp:
                write_parquet(tmp, frame)
        self.manifest["score_sample"] = sample_manifest_entry()
        if "per-scan" in methods:  # a resumed run with parts of an older snowbench
            self.manifest["score_sample"]["method"] = "bottom-k, with per-scan samples of parts written by an older snowbench"

    def _sync_arrays(self, index: dict) -> None:
        """The kept arrays were written without an fsync (write_part): sync them once, here."""
        for rel in sorted({r for p in index.values() for r in p["files"] if r.startswith("arrays/")}):
            try:
                fsync_file(self.path / rel)
            except OSError as exc:
                log.warning("cannot sync %s: %s", self.path / rel, exc)

    def _close_manifest(self, failed: dict, complete: bool) -> None:
        m = self.manifest
        n_records, n_errors = columnar.read_parquet(
            self.path / "records.parquet", "SELECT count(*) AS n, count(*) FILTER (WHERE status = 'error') AS e FROM t"
        ).iloc[0].tolist()
        n_errors = int(n_errors)
        if not complete:
            m["status"] = "incomplete"
        else:
            m["status"] = "complete_with_errors" if n_errors else "complete"
        m["finished_at"] = _now() if complete else None
        m["failed_units"] = failed
        # Thread settings again at the end: learned filters load torch (and set its threads) lazily.
        m["threads_at_end"] = thread_info(m.get("executor", {}).get("jobs"))
        m["n_errors"] = n_errors
        m["n_scan_results"] = int(n_records)
        self.write_manifest()
