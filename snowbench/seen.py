"""Seen-data provenance: what a filter (or a dataset generator) saw, and whether a run's
evaluated scans overlap it.

A :class:`SeenData` record says which scans of which dataset were read (by scan id, or whole
sequences: "trained on sequence 36 of WADS", for published weights whose authors name
sequences, not frames), what was read
(``"points"``, ``"labels"`` or ``"label_statistics"``) and in which role (``"trained"``,
``"tuned"``, ``"selected"``, ``"calibrated"``, ``"validated"``). Filters declare records in
``FilterCard.seen_data`` (defaults justified with labelled data) and learned filters add their
checkpoint's ``provenance["seen"]`` after ``prepare()`` (:meth:`SnowFilter.seen_data`).
Datasets built by a calibrated generator declare ``DatasetCard.seen_data``; a model trained on
such a dataset inherits those records transitively (:func:`expand_transitive`).

The runner stores, per filter × dataset, :func:`in_sample` of the filter's records against the
evaluated scans; tables print its marker:

- ``†`` — trained, tuned or selected on the evaluated scans' points or labels;
- ``‡`` — calibrated from the evaluated scans' label statistics (also through a generator);
- no marker — no overlap, or the scans were only used to report scores (``"validated"``),
  which chose nothing.

Everything here is pure (no I/O, no torch); :func:`filter_seen_data` is the one call that may
run a filter's ``prepare()``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from snowbench.errors import ConfigError

__all__ = [
    "SeenData", "Overlap", "READS", "ROLES", "MARK_TRAINED", "MARK_CALIBRATED", "MARKER_LEGEND",
    "marker_of", "overlap_with", "expand_transitive", "in_sample", "filter_seen_data",
    "dataset_seen_data", "filter_seen_records", "in_sample_from_meta", "seen_from_provenance", "provenance_of", "defaults_in_use",
    "is_dataset", "require_source_provenance", "sequence_of_scan_id",
]

READS = ("points", "labels", "label_statistics")
ROLES = ("trained", "tuned", "selected", "calibrated", "validated")

MARK_TRAINED = "†"
MARK_CALIBRATED = "‡"
MARKER_LEGEND = {
    MARK_TRAINED: "trained, tuned or selected on the evaluated scans' points or labels",
    MARK_CALIBRATED: "calibrated from the evaluated scans' label statistics",
}


# The wads-mini split constants live with the dataset (snowbench.datasets.wads, from
# configs/wads.yaml); these names stay importable from here for older callers.
_MOVED_TO_WADS = ("wads_frames", "WADS_MINI_TRAIN", "WADS_MINI_VAL", "WADS_MINI_ALL", "WADS_MINI_FINGERPRINT")


def __getattr__(name: str):
    if name in _MOVED_TO_WADS:
        from snowbench.datasets import wads

        return getattr(wads, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def sequence_of_scan_id(scan_id: str) -> str:
    """The sequence part of a scan id: everything before its last ``"/"`` (``"36/042231"`` ->
    ``"36"``; ``"synthetic/00/000012"`` -> ``"synthetic/00"``; an id without ``"/"`` has
    sequence ``""``). WADS, CADC, KITTI-style and pointfiles datasets give ids
    ``"SEQUENCE/FRAME"``; sequence-level :class:`SeenData` records match on this part."""
    head, sep, _ = str(scan_id).rpartition("/")
    return head if sep else ""


@dataclass(frozen=True)
class SeenData:
    """Scans of one dataset that a filter, checkpoint or generator saw.

    Attributes
    ----------
    dataset : str
        Registry name of the dataset (``"wads"``, ``"synthetic-default"``).
    scan_ids : tuple of str
        The dataset's ``scan_ids()`` strings (``"36/042231"``); matched exactly.
    sequences : tuple of str
        Whole sequences seen (``("14", "36")``): every scan whose :func:`sequence_of_scan_id`
        is one of them is covered, whichever frames a run evaluates. Default ``()``; a record
        covers ``scan_ids`` and ``sequences`` together.
    read : {"points", "labels", "label_statistics"}
        What was read: points only, per-point labels, or aggregate label statistics.
    role : {"trained", "tuned", "selected", "calibrated", "validated"}
        What it was used for.
    what : str
        Which parameter, checkpoint or constant, in words.
    fingerprint : str or None
        The dataset's ``fingerprint()`` when the scans were read (informative; overlap is
        decided by dataset name and scan id, because a fingerprint covers a whole selection).
    """

    dataset: str
    scan_ids: tuple[str, ...]
    read: str
    role: str
    what: str = ""
    fingerprint: str | None = None
    sequences: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.dataset, str) or not self.dataset:
            raise ConfigError(f"SeenData: dataset must be a non-empty registry name, got {self.dataset!r}")
        if isinstance(self.scan_ids, str):
            raise ConfigError(f"SeenData({self.dataset}): scan_ids must be a sequence of scan ids, not one string")
        object.__setattr__(self, "scan_ids", tuple(str(s) for s in self.scan_ids))
        if isinstance(self.sequences, str):
            raise ConfigError(f"SeenData({self.dataset}): sequences must be a sequence of sequence names, not one string")
        object.__setattr__(self, "sequences", tuple(str(s) for s in self.sequences))
        if self.read not in READS:
            raise ConfigError(f"SeenData({self.dataset}): read must be one of {', '.join(READS)}, got {self.read!r}")
        if self.role not in ROLES:
            raise ConfigError(f"SeenData({self.dataset}): role must be one of {', '.join(ROLES)}, got {self.role!r}")
        if self.fingerprint is not None:
            object.__setattr__(self, "fingerprint", str(self.fingerprint))

    def to_dict(self) -> dict:
        """Plain dict (``sequences`` only when non-empty, so scan-level records keep their form)."""
        d = {"dataset": self.dataset, "scan_ids": list(self.scan_ids), "read": self.read, "role": self.role,
             "what": self.what, "fingerprint": self.fingerprint}
        if self.sequences:
            d["sequences"] = list(self.sequences)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SeenData:
        if not isinstance(d, dict):
            raise ConfigError(f"SeenData.from_dict: expected a dict, got {type(d).__name__}")
        unknown = set(d) - {"dataset", "scan_ids", "read", "role", "what", "fingerprint", "sequences"}
        if unknown:
            raise ConfigError(f"SeenData.from_dict: unknown field(s) {', '.join(sorted(unknown))}")
        missing = [k for k in ("dataset", "scan_ids", "read", "role") if k not in d]
        if missing:
            raise ConfigError(f"SeenData.from_dict: missing field(s) {', '.join(missing)}")
        return cls(d["dataset"], tuple(d["scan_ids"]), d["read"], d["role"], d.get("what", "") or "",
                   d.get("fingerprint"), tuple(d.get("sequences", ()) or ()))

    def covers(self, scan_id: str) -> bool:
        """True when this record names ``scan_id`` or its sequence (same dataset assumed)."""
        scan_id = str(scan_id)
        return scan_id in self.scan_ids or (bool(self.sequences) and sequence_of_scan_id(scan_id) in self.sequences)

    @property
    def kind(self) -> str:
        """``"trained on points"``, ``"selected with labels"``, ``"calibrated from label statistics"``."""
        prep = {"points": "on", "labels": "with", "label_statistics": "from"}[self.read]
        return f"{self.role} {prep} {self.read.replace('_', ' ')}"


def marker_of(record: SeenData) -> str:
    """The table marker an overlap with ``record`` earns ("" for validation-only use)."""
    if record.role == "validated":
        return ""
    if record.role == "calibrated" or record.read == "label_statistics":
        return MARK_CALIBRATED
    return MARK_TRAINED


def _key(r: SeenData) -> tuple:
    return (r.dataset, r.scan_ids, r.read, r.role, r.what, r.sequences)


def expand_transitive(records: Iterable[SeenData],
                      resolve: Callable[[str], Sequence[SeenData]] | None = None, depth: int = 4) -> tuple[SeenData, ...]:
    """``records`` plus what their datasets themselves saw, inherited as calibration.

    A model trained on a generated dataset learned what the generator was calibrated from:
    each record on dataset D adds ``resolve(D)`` (D's own seen records) with role
    ``"calibrated"`` and read ``"label_statistics"`` where the generator read labels or label
    statistics (``"points"`` stays points), ``what`` prefixed with ``"via D: "``. Duplicates
    are dropped; ``depth`` bounds chains (and cycles).
    """
    out: list[SeenData] = []
    seen_keys: set[tuple] = set()
    frontier = list(records)
    for _ in range(max(int(depth), 0) + 1):
        nxt: list[SeenData] = []
        for r in frontier:
            if _key(r) in seen_keys:
                continue
            seen_keys.add(_key(r))
            out.append(r)
            if resolve is None or r.role == "validated":
                continue
            for up in resolve(r.dataset) or ():
                read = "points" if up.read == "points" else "label_statistics"
                what = up.what if up.what.startswith("via ") else f"via {r.dataset}: {up.what}".rstrip(": ")
                nxt.append(SeenData(up.dataset, up.scan_ids, read, "calibrated", what, up.fingerprint, up.sequences))
        frontier = nxt
        if not frontier:
            break
    return tuple(out)


@dataclass(frozen=True)
class Overlap:
    """Overlap of a filter's seen data with the scans a run evaluates."""

    n_overlap: int
    kinds: tuple[str, ...]
    marker: str
    detail: str

    def to_dict(self) -> dict:
        return {"n_overlap": int(self.n_overlap), "kinds": list(self.kinds), "marker": self.marker, "detail": self.detail}


def _fmt_ids(ids: Sequence[str], limit: int = 4) -> str:
    ids = sorted(ids)
    if len(ids) <= limit:
        return ", ".join(ids)
    return f"{ids[0]} … {ids[-1]} ({len(ids)} scans)"


def overlap_with(records: Iterable[SeenData], dataset: str, scan_ids: Iterable[str]) -> Overlap:
    """Pure overlap of ``records`` with ``scan_ids`` of ``dataset`` (no transitive expansion).

    ``n_overlap`` counts evaluated scans that any record (validation included) names, by scan
    id or by sequence (:meth:`SeenData.covers`);
    ``kinds`` lists each distinct kind (``"trained on points"``...); ``marker`` is ``"†"``,
    ``"‡"``, ``"†‡"`` or ``""``; ``detail`` says what overlaps, one clause per record.
    """
    evaluated = set(map(str, scan_ids))
    hit: set[str] = set()
    kinds: list[str] = []
    marks: set[str] = set()
    clauses: list[str] = []
    for r in records:
        if r.dataset != dataset:
            continue
        common = evaluated.intersection(r.scan_ids)
        if r.sequences:
            common |= {s for s in evaluated if sequence_of_scan_id(s) in r.sequences}
        if not common:
            continue
        hit |= common
        if r.kind not in kinds:
            kinds.append(r.kind)
        m = marker_of(r)
        if m:
            marks.add(m)
        clauses.append(f"{r.kind} of {len(common)} evaluated scan(s) ({_fmt_ids(common)})"
                       + (f": {r.what}" if r.what else ""))
    marker = "".join(m for m in (MARK_TRAINED, MARK_CALIBRATED) if m in marks)
    return Overlap(len(hit), tuple(kinds), marker, "; ".join(clauses))


def defaults_in_use(filt, table) -> tuple[SeenData, ...]:
    """Records of ``table`` = ``((param, default, SeenData), ...)`` whose parameter still has
    the default it justifies (an overridden default owes nothing to the scans that chose it)."""
    params = filt.get_params()
    return tuple(r for name, default, r in table if name is None or params.get(name) == default)


def dataset_seen_data(name: str) -> tuple[SeenData, ...]:
    """Records a registered dataset declares on its card (a calibrated generator); () when
    the name is unknown or unavailable."""
    from snowbench.registry import datasets

    try:
        cls = datasets.get(name)
    except Exception:  # noqa: BLE001 - an unknown training dataset declares nothing
        return ()
    return tuple(getattr(getattr(cls, "card", None), "seen_data", ()) or ())


def in_sample(records: Iterable[SeenData], dataset: str, scan_ids: Iterable[str],
              resolve: Callable[[str], Sequence[SeenData]] | None = dataset_seen_data) -> Overlap:
    """:func:`overlap_with` after :func:`expand_transitive` (datasets resolved from the registry)."""
    return overlap_with(expand_transitive(records, resolve), dataset, scan_ids)


def seen_from_provenance(provenance) -> tuple[SeenData, ...]:
    """The records of a checkpoint's ``provenance = {"seen": [...]}`` (``()`` when absent)."""
    if not isinstance(provenance, dict):
        return ()
    return tuple(SeenData.from_dict(d) for d in provenance.get("seen", ()) or ())


def provenance_of(dataset, scan_ids: Sequence[str] | None = None, *, read: str = "points", role: str = "trained",
                  what: str = "", name: str | None = None) -> dict:
    """Checkpoint provenance for training on ``dataset`` (an instance): its name, fingerprint
    and exact scan ids (default: all), plus what its generator saw (transitively)."""
    name = name or dataset.card.name
    ids = list(dataset.scan_ids()) if scan_ids is None else list(scan_ids)
    try:
        fp = str(dataset.fingerprint())
    except Exception:  # noqa: BLE001 - provenance never blocks training
        fp = None
    direct = SeenData(name, tuple(ids), read, role, what, fp)
    return {"seen": [r.to_dict() for r in expand_transitive([direct], dataset_seen_data)]}


def is_dataset(scans) -> bool:
    """A dataset-like training source: ``len``, ``load(i)`` and ``scan_ids()`` (the ids the
    in-sample markers match), as opposed to a plain list of Scans."""
    return hasattr(scans, "load") and hasattr(scans, "scan_ids")


def require_source_provenance(scans, provenance, *, writes: bool) -> None:
    """Refuse (``ValueError``) a checkpoint trained on a list of Scans without ``provenance``.

    A Scan's ``source_id`` is not its dataset's scan id (WADS: ``wads/36/042223`` against
    ``36/042223``), so such a checkpoint could not record what it was trained on and its rows
    would miss their in-sample marker. Every trainer's ``train()`` calls this."""
    if writes and provenance is None and scans is not None and not is_dataset(scans) and len(scans):
        raise ConfigError("a list of Scans does not say which dataset scans they are, so the checkpoint could not "
                         "record what it was trained on: pass the dataset itself, or provenance= "
                         "(snowbench.seen.provenance_of(dataset, scan_ids))")


def filter_seen_data(filt) -> tuple[tuple[SeenData, ...], str]:
    """(records, note) of a built filter. Learned filters (``card.requires_training``) are
    prepared first, because their checkpoint's provenance is known only then; a failing
    ``prepare()`` gives the card's records and a note (the run reports the error per unit)."""
    note = ""
    if getattr(filt.card, "requires_training", False):
        try:
            filt.prepare()
        except Exception as exc:  # noqa: BLE001 - recorded, never fatal here
            note = f"checkpoint provenance unknown: prepare() failed ({type(exc).__name__}: {str(exc)[:120]})"
            return tuple(filt.card.seen_data or ()), note
    try:
        recs = tuple(filt.seen_data())
    except Exception as exc:  # noqa: BLE001 - a plugin's broken seen_data() must not stop a run
        return tuple(filt.card.seen_data or ()), f"seen_data() failed ({type(exc).__name__}: {str(exc)[:120]})"
    bad = [r for r in recs if not isinstance(r, SeenData)]
    if bad:
        return tuple(r for r in recs if isinstance(r, SeenData)), f"seen_data() returned {len(bad)} non-SeenData item(s), ignored"
    return recs, note


def filter_seen_records(filt) -> tuple[list[dict], str]:
    """(``SeenData.to_dict()`` list, note) of a built filter, for the run manifest's
    ``filters[key]["seen_data"]`` (see :func:`filter_seen_data`)."""
    recs, note = filter_seen_data(filt)
    return [r.to_dict() for r in recs], note


def in_sample_from_meta(filters_meta: dict, datasets_meta: dict) -> dict:
    """Manifest entry ``in_sample[filter_key][dataset_key]`` = :meth:`Overlap.to_dict` (plus
    ``note`` when the filter's records are incomplete), from the manifest's own
    ``filters[key]["seen_data"]`` and ``datasets[key]`` (``name``, evaluated ``scan_ids``): a
    stored run can always be re-checked from its manifest alone."""
    table: dict = {}
    for fkey, fm in filters_meta.items():
        recs = tuple(SeenData.from_dict(d) for d in fm.get("seen_data", []) or [])
        table[fkey] = {}
        for dkey, dm in datasets_meta.items():
            entry = in_sample(recs, dm["name"], dm.get("scan_ids", [])).to_dict()
            if fm.get("seen_data_note"):
                entry["note"] = fm["seen_data_note"]
            table[fkey][dkey] = entry
    return table
