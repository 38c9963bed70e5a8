"""Evaluation protocols: which elements (points or range-image pixels) are scored, and their labels.

A filter returns one decision per input point. A protocol turns (scan, point mask, point
score) into the *scored elements* the confusion counts are computed on
(:func:`scored_view`). Three protocols exist, selected by a dataset's ``eval_protocol``
parameter and recorded in its ``protocol()`` flags:

``"points"`` (default)
    Every input point is scored with its own label (1 snow / 0 not snow / -1 ignored).

``"pixels_nearest"``
    Only the points that won their pixel in snowbench's projection
    (:mod:`snowbench.projection`: rows from the sensor's ring table, the *nearest* point wins
    a pixel) are scored; the others count as ignored. Labels as in ``"points"``. It is an
    approximation of LiSnowNet's evaluation (the official code does something else, below);
    history of the name: docs/lisnownet.md#evaluation-protocols-eval_protocol-snowbenchprotocols.

``"lisnownet_official"``
    The evaluation of LiSnowNet's official ``eval.py`` (umautobots/lisnownet, with
    ``tools/datasets/base.py`` and ``tools/datasets/wads.py``), reproduced from its formulas:

    - de-duplicated points (``np.unique`` order; the WADS reader's ``dedup=True``);
    - each point's pixel: ``depth = ||xyz||`` (float32), inclination ``arcsin(z / depth)``,
      ring = quadratic interpolation (``scipy.interpolate.interp1d(kind="quadratic",
      fill_value="extrapolate")``) of the ring table (radians) onto 0..H-1, rounded; row =
      H - 1 - ring; column = ``floor((1 - (atan2(y, x)/pi + 1)/2) W)``, all in float32. A
      point whose row or column falls outside the image (including azimuth exactly -pi, which
      gives column W) gets no pixel and is **not scored**;
    - the pixel winner: points are ordered far to near (``np.argsort(depth)[::-1]``), then
      interleaved (``order[k::4H]`` for k = 0..4H-1, concatenated) and written in that order;
      the **last write wins** (not the nearest point);
    - ground truth of a pixel: its winner's full 32-bit label equals 110 (instance bits are
      *not* masked), except that 110 points with intensity/255 > 1/255 (float32) are relabelled
      255 and therefore count as **negatives**;
    - every pixel that holds a point is scored (there is no ignored class);
    - per-frame figures: mean and ``np.std`` (ddof = 0) over frames, with NaN for a frame whose
      precision or recall is 0/0 (:func:`official_per_frame`). snowbench's own summary tables
      keep their sample std (ddof = 1); use :func:`official_per_frame` for the official figures.

    A pixel's decision is its winner's decision. For LiSnowNet the official code decides on
    the pixels of *its* image; snowbench's filter decides every point on snowbench's
    projection, so under this protocol the scoring is the official one, while LiSnowNet's
    input image (nearest point per pixel, ring from the table) is not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from snowbench.errors import ConfigError, InputError
from snowbench.scan import IGNORED, NOT_SNOW, SNOW

__all__ = [
    "EVAL_PROTOCOLS",
    "ScoredView",
    "scored_view",
    "official_pixel_winners",
    "official_pixel_labels",
    "official_per_frame",
    "check_eval_protocol",
]

EVAL_PROTOCOLS = ("points", "pixels_nearest", "lisnownet_official")

OFFICIAL_SNOW_ID = 110          # eval.py --snow_id
_OFFICIAL_RELABEL_I = np.float32(1.0 / 255.0)  # tools/datasets/base.py: intensity/255 > 1/255 -> 255


def check_eval_protocol(name: str, owner: str) -> None:
    """Raise ValueError naming ``owner`` when ``name`` is not a known protocol."""
    if name not in EVAL_PROTOCOLS:
        raise ConfigError(f"{owner}: unknown eval_protocol {name!r}; known: {', '.join(EVAL_PROTOCOLS)}")


@dataclass(frozen=True)
class ScoredView:
    """The elements a protocol scores.

    ``pred`` (M,) bool, ``label`` (M,) int8 (1/0/-1), ``range_m`` (M,) float (for range bins),
    ``score`` (M,) float32 or None; ``unit`` is ``"points"`` or ``"pixels"``.
    """

    pred: np.ndarray
    label: np.ndarray | None
    range_m: np.ndarray
    score: np.ndarray | None
    unit: str = "points"


def official_pixel_winners(xyz: np.ndarray, elevation_deg: np.ndarray, width: int) -> np.ndarray:
    """The point that wins each pixel in the official evaluation: (H, W) int64, -1 = empty.

    ``xyz`` (N, 3) (cast to float32 as the official reader's points), ``elevation_deg`` (H,)
    ascending ring table in degrees, ``width`` columns. See the module docstring for the rule.
    """
    from scipy.interpolate import interp1d

    inc = np.deg2rad(np.asarray(elevation_deg, dtype=np.float64))  # (H,) float64, as np.deg2rad(list)
    h = int(inc.size)
    pts = np.asarray(xyz, dtype=np.float32)  # (N, 3) float32
    winners = np.full((h, int(width)), -1, dtype=np.int64)
    n = pts.shape[0]
    if n == 0:
        return winners
    depth = np.linalg.norm(pts, axis=-1)  # (N,) float32
    order = np.argsort(depth)[::-1]  # far to near (default sort kind, as the official code)
    n_split = 4 * h
    order = np.hstack([order[k::n_split] for k in range(n_split)])  # (N,) interleaved write order
    p, d = pts[order], depth[order]
    with np.errstate(invalid="ignore", divide="ignore"):
        inclination = np.arcsin(p[:, 2] / d)  # (N,) float32
        azimuth = np.arctan2(p[:, 1], p[:, 0])  # (N,) float32
        ring_f = interp1d(inc, np.arange(h), kind="quadratic", fill_value="extrapolate")(inclination)
        col_f = np.floor((1 - 0.5 * (azimuth / np.float32(np.pi) + 1)) * np.float32(width))
    finite = np.isfinite(ring_f) & np.isfinite(col_f)  # a point at the origin has no direction
    row = np.full(n, -1, dtype=np.int64)
    col = np.full(n, -1, dtype=np.int64)
    row[finite] = (h - 1) - np.round(ring_f[finite]).astype(np.int64)
    col[finite] = col_f[finite].astype(np.int64)
    ok = finite & (row >= 0) & (row < h) & (col >= 0) & (col < width)
    flat = row[ok] * int(width) + col[ok]  # (K,) pixel of each write, in write order
    src = order[ok]  # (K,) the point written
    # Last write wins: the first occurrence in the reversed write sequence.
    uniq, first_rev = np.unique(flat[::-1], return_index=True)
    winners.reshape(-1)[uniq] = src[::-1][first_rev]
    return winners


def official_pixel_labels(raw_label: np.ndarray, intensity_raw255: np.ndarray) -> np.ndarray:
    """Official per-point ground truth: (N,) int8, 1 where the full label is 110 and not relabelled.

    ``raw_label`` (N,) the 32-bit label words (instance bits included; ``== 110`` is compared
    on the whole word, as ``lbl_img == snow_id``), ``intensity_raw255`` (N,) raw 0..255. Points
    with label 110 and float32 intensity/255 > 1/255 are relabelled 255, i.e. counted as
    negatives (0 here).
    """
    lab = np.asarray(raw_label).astype(np.int64) & 0xFFFFFFFF
    inten = np.asarray(intensity_raw255, dtype=np.float32) / np.float32(255.0)  # (N,) float32, as the reader
    snow = (lab == OFFICIAL_SNOW_ID) & ~(inten > _OFFICIAL_RELABEL_I)
    return np.where(snow, SNOW, NOT_SNOW).astype(np.int8)


def scored_view(protocol: str, scan, mask: np.ndarray, score: np.ndarray | None = None) -> ScoredView:
    """The elements ``protocol`` scores for ``scan`` with point decisions ``mask`` (N,) bool."""
    mask = np.asarray(mask, dtype=bool)
    if protocol == "points":
        return ScoredView(mask, scan.label, scan.range, score, "points")
    if protocol == "pixels_nearest":
        if scan.label is None:
            return ScoredView(mask, None, scan.range, score, "points")
        from snowbench.projection import project_scan

        proj = project_scan(scan)
        won = np.zeros(len(scan), dtype=bool)
        idx = proj.pixel_index[proj.pixel_index >= 0]
        won[idx] = True
        label = np.where(won, scan.label, IGNORED).astype(np.int8)
        return ScoredView(mask, label, scan.range, score, "points")
    if protocol == "lisnownet_official":
        raw_label = scan.meta.get("raw_label")
        if raw_label is None or scan.intensity is None or scan.profile is None:
            raise InputError(f"{scan.source_id}: eval_protocol 'lisnownet_official' needs the raw 32-bit labels "
                             f"(scan.meta['raw_label']), raw intensities and a sensor profile")
        if len(raw_label) != len(scan):
            raise InputError(f"{scan.source_id}: scan.meta['raw_label'] has {len(raw_label)} entries for {len(scan)} points "
                             f"(a subset of a scan keeps stale meta; score the scan as read)")
        win = official_pixel_winners(scan.xyz, scan.profile.elevation_table(), scan.profile.range_image_width)
        pix = win[win >= 0]  # (M,) winner point of every scored pixel, row-major as image2points
        label = official_pixel_labels(np.asarray(raw_label)[pix], scan.intensity_as("raw255")[pix])
        return ScoredView(mask[pix], label, scan.range[pix], None if score is None else score[pix], "pixels")
    raise ConfigError(f"unknown eval_protocol {protocol!r}; known: {', '.join(EVAL_PROTOCOLS)}")


def official_per_frame(counts) -> dict[str, dict]:
    """Per-frame mean and std as the official ``eval.py`` prints them.

    ``counts`` a list of :class:`snowbench.metrics.Counts` (one per frame). precision = tp/(tp+fp),
    recall = tp/(tp+fn), IoU = tp/(tp+fp+fn), score = P*R*IoU; mean with ``np.mean`` (a frame
    whose ratio is 0/0 gives NaN and so does the mean) and ``np.std`` (ddof = 0).
    """
    def ratio(a, b):
        return a / b if b else math.nan

    rows = {"precision": [], "recall": [], "iou": [], "score": []}
    for c in counts:
        p, r, j = ratio(c.tp, c.tp + c.fp), ratio(c.tp, c.tp + c.fn), ratio(c.tp, c.tp + c.fp + c.fn)
        rows["precision"].append(p)
        rows["recall"].append(r)
        rows["iou"].append(j)
        rows["score"].append(p * r * j)
    return {k: {"mean": float(np.mean(v)), "std": float(np.std(v))} for k, v in rows.items()}
