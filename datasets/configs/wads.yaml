# WADS (Winter Adverse Driving dataSet) label map for the generic KITTI-style reader
# (snowbench.datasets.kitti.KittiStyleDataset). Format follows semantic-kitti.yaml:
# `labels` names the raw semantic ids (label & label_mask); `learning_map` maps raw ids to
# snowbench's binary ground truth: 1 = snow, 0 = not snow, -1 = ignored (not scored).
# Ids not listed fall back to `learning_map_default`.
# Source: SemanticKITTI ids plus WADS's 110/111 (docs/sources.md#semantickitti; Kurup & Bos 2021, docs/sources.md#wads).
name: wads
title: "WADS (SemanticKITTI layout)"
sensor: wads64
intensity_scale: raw255
columns: 4              # float32 per point: x, y, z, intensity
label_mask: 0xFFFF      # semantic id = label & 0xFFFF (instance in the upper 16 bits)
labels:
  0: "unlabeled"
  1: "outlier"
  10: "car"
  11: "bicycle"
  13: "bus"
  15: "motorcycle"
  16: "on-rails"
  18: "truck"
  20: "other-vehicle"
  30: "person"
  31: "bicyclist"
  32: "motorcyclist"
  40: "road"
  44: "parking"
  48: "sidewalk"
  49: "other-ground"
  50: "building"
  51: "fence"
  52: "other-structure"
  60: "lane-marking"
  70: "vegetation"
  71: "trunk"
  72: "terrain"
  80: "pole"
  81: "traffic-sign"
  99: "other-object"
  110: "active-falling-snow"
  111: "accumulated-snow"
learning_map:
  110: 1   # falling snow: the positive class
  111: 0   # accumulated snow is a surface a filter must keep
learning_map_default: 0

# ---- WADS's own selection options (read by snowbench.datasets.wads.WADSDataset) -------------
# The 20 sequences of the public WADS release.
release_sequences: ["11", "12", "13", "14", "15", "16", "17", "18", "20", "22", "23", "24", "26",
                    "28", "30", "34", "35", "36", "37", "76"]
# Sequence-level split presets (split=NAME; the part is chosen by subset=). lisnownet:
# umautobots/lisnownet tools/datasets/wads.py (37 dropped as a copy of 36). outdet: test/val
# from 3D-OutDet (docs/sources.md#3d-outdet); its train list here is "every other sequence",
# **unverified** against the 3D-OutDet code.
splits:
  lisnownet:
    train: ["11", "12", "13", "14", "16", "17", "18", "20", "23", "24", "26", "28", "34", "35", "36", "76"]
    test: ["15", "22", "30"]
  outdet:
    train: ["14", "15", "18", "20", "24", "28", "34", "36", "37"]
    val: ["11", "16"]
    test: ["12", "13", "17", "22", "23", "26", "30", "35", "76"]
# Frame-level role splits of the 12 wads-mini frames (sequence 36, 042223-042234), selected by
# name (split="train" / "val", CLI --split); frames as "SEQUENCE/FIRST-LAST" (inclusive). The
# val frames are validation frames: the recipe changes and defaults declared in the filters'
# cards were chosen while looking at them (docs/liornet.md, docs/classical-lior.md). There is no
# test split: a test set is what a user brings (any other WADS frames).
role_splits:
  train: ["36/042223-042230"]
  val: ["36/042231-042234"]
# fingerprint() of the wads dataset over all 12 wads-mini frames (file names and sizes), as the
# seen-data records of the filters calibrated on them carry it.
role_splits_fingerprint: "6b18b896006750d0"
