"""Sequence-level seen-data records ("trained on sequence 36 of WADS"): sequence_of_scan_id,
SeenData.covers, the overlap with evaluated scans, the to_dict/from_dict round trip, a
checkpoint that declares them, and what `snowbench describe` prints for them."""

from __future__ import annotations

import dataclasses

import pytest

from snowbench.seen import SeenData, in_sample, overlap_with, sequence_of_scan_id

#: Scan ids of several datasets' forms; the expected sequence of each written out by hand.
IDS = {"36/042231": "36", "36/042232": "36", "14/000100": "14", "11/000001": "11", "12/000005": "12",
       "136/000001": "136", "3/000001": "3", "synthetic/00/000012": "synthetic/00", "synthetic/36/000001": "synthetic/36",
       "lonely": ""}


def test_sequence_of_scan_id():
    for sid, seq in IDS.items():
        assert sequence_of_scan_id(sid) == seq, sid


def test_covers_and_overlap_mark_every_scan_of_the_sequences_and_no_other():
    rec = SeenData("wads", (), "labels", "trained", "published", sequences=("36", "14"))
    val = SeenData("wads", ("12/000005",), "labels", "selected", "one frame", sequences=["11"])
    assert val.sequences == ("11",)
    want_trained = {s for s, q in IDS.items() if q in ("36", "14")}  # "136", "3", "synthetic/36" are not
    assert {s for s in IDS if rec.covers(s)} == want_trained
    assert {s for s in IDS if val.covers(s)} == {"12/000005", "11/000001"}
    o = overlap_with([rec, val], "wads", IDS)
    assert o.n_overlap == len(want_trained) + 2 == 5
    assert o.marker == "†" and o.kinds == ("trained with labels", "selected with labels")
    assert "trained with labels of 3 evaluated scan(s)" in o.detail and "selected with labels of 2" in o.detail
    # another dataset's scans of the same sequence names are never covered
    assert overlap_with([rec], "cadc", ["36/000001"]).n_overlap == 0
    # a record with neither ids nor sequences covers nothing
    assert overlap_with([SeenData("wads", (), "labels", "trained")], "wads", IDS).n_overlap == 0


def test_round_trip_and_validation():
    rec = SeenData("wads", ("37/000001",), "labels", "trained", "w", "fp", sequences=("36", "14"))
    d = rec.to_dict()
    assert d["sequences"] == ["36", "14"] and SeenData.from_dict(d) == rec
    plain = SeenData("wads", ("37/000001",), "points", "trained")
    assert "sequences" not in plain.to_dict() and SeenData.from_dict(plain.to_dict()) == plain
    assert rec != dataclasses.replace(rec, sequences=("36",))
    with pytest.raises(ValueError, match="sequences must be a sequence"):
        SeenData("wads", (), "labels", "trained", sequences="36")


@pytest.mark.torch
def test_checkpoint_with_sequence_records_marks_those_sequences(tmp_path):
    torch = pytest.importorskip("torch")
    from snowbench.nn.checkpoint import load_checkpoint, save_checkpoint

    recs = [SeenData("wads", (), "labels", "trained", "by sequence", sequences=("36",)),
            SeenData("wads", ("16/000010",), "labels", "validated", sequences=("11",))]
    path = save_checkpoint(tmp_path / "c.pt", torch.nn.Linear(2, 1), arch={"kind": "toy"},
                           provenance={"seen": [r.to_dict() for r in recs]})
    back = load_checkpoint(path).seen_data()
    assert back == tuple(recs)
    evaluated = ["36/000001", "36/999999", "37/000001", "11/000003", "16/000010", "16/000011", "136/000001"]
    o = in_sample(back, "wads", evaluated)
    assert o.n_overlap == 4  # 36/000001, 36/999999 (trained); 11/000003, 16/000010 (validated)
    assert o.marker == "†" and o.kinds == ("trained with labels", "validated with labels")
    assert in_sample(back, "wads", ["37/000001", "136/000001"]).n_overlap == 0


def test_describe_prints_sequence_records():
    from snowbench.filters.baselines import NoneFilter

    from snowbench.describe import describe
    from snowbench.registry import filters

    card = dataclasses.replace(NoneFilter.card, name="seqtoy", seen_data=(
        SeenData("wads", (), "labels", "trained", "toy weights", sequences=("14", "36")),
        SeenData("wads", ("11/000001",), "labels", "selected", sequences=("16",))))
    toy = type("SeqToy", (NoneFilter,), {"card": card, "__doc__": NoneFilter.__doc__})
    filters.register("seqtoy", toy)
    try:
        out = describe("seqtoy")
    finally:
        filters.unregister("seqtoy")
    assert "    trained on labels of wads sequences 14, 36 — toy weights" in out
    assert "    selected on labels of wads 11/000001, sequences 16" in out
