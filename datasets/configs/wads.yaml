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
