"""Scan -> LIORNet range-image sample (network input + per-pixel pseudo-label maps).

Input channels (decision; the paper names "range, intensity and reflectivity" and gives no
normalisation), all computed per point and projected with :mod:`snowbench.nn.rangeimage`
(nearest point wins a pixel, fill 0 where empty):

0. ``log1p(r) / log1p(r_max)`` (r_max = the profile's maximum range): bounded, and resolves the
   near field where snow lives;
1. ``cbrt(I_unit)`` (LiSnowNet's intensity encoding; spreads the low counts snow has);
2. ``log1p(R) / log1p(1e4)``, R = the reflectivity channel of Cond2 (for WADS / VLP-32C the
   stand-in ``I_unit * r^2``, see :mod:`liornet.pseudolabels`);
3. validity (1 where a point fell), so that empty pixels are not read as "range 0".

Pseudo-label maps (float32 (1, H, W)): ``target`` (M_final), ``cand`` (Cond1 candidates),
``edge`` (Cond3 edge pixels), ``inv_dist`` (1 / max(dist_k, 1 cm) on candidates), and the
signed violations ``d_int``, ``d_range``, ``d_ground`` of the threshold penalty (Eq. 5).
Nothing here reads ``scan.label``.

Second-pass images: at inference, points that lost their pixel to a nearer point on another
surface are re-projected into a second range image (:func:`liornet.filter.predict_points`).
That image is sparse and looks unlike a first-pass one, and a network never trained on it
over-predicts there (measurements, and how the validation frames' labels were involved in the
decision, in docs/liornet.md). ``prepare_sample(...,
second_pass=True)`` therefore also renders the second-pass image of the same scan with the
same per-point pseudo-labels, so training sees both kinds of images.
"""

from __future__ import annotations

import numpy as np

from liornet.pseudolabels import PseudoLabelConfig, cascade

__all__ = ["IN_CHANNELS", "input_features", "prepare_sample", "MAP_KEYS", "second_pass_points"]

IN_CHANNELS = 4
MAP_KEYS = ("valid", "target", "cand", "edge", "inv_dist", "d_int", "d_range", "d_ground")


def input_features(scan, reflectivity: np.ndarray) -> np.ndarray:
    """Per-point network inputs (N, 4) float32 (see the module docstring)."""
    r = scan.range.astype(np.float64)  # (N,)
    r_max = float(scan.profile.max_range_m) if scan.profile is not None else 200.0
    inten = scan.intensity_as("unit").astype(np.float64)
    refl = np.maximum(np.asarray(reflectivity, dtype=np.float64), 0.0)
    feats = np.stack([
        np.log1p(r) / np.log1p(r_max),
        np.cbrt(np.clip(inten, 0.0, None)),
        np.log1p(refl) / np.log1p(1e4),
        np.ones_like(r),
    ], axis=1)
    return feats.astype(np.float32)  # (N, 4)


def second_pass_points(projection, r: np.ndarray, tol_log: float = 0.05) -> np.ndarray:
    """(N,) bool: points that are not their pixel's chosen point and not on the chosen point's
    surface (``|log r - log r_pixel| >= tol_log``) -- the points of the next range image."""
    r = np.asarray(r, dtype=np.float64)
    r_pix = projection.back_project(projection.image(r, fill=0.0))
    same = np.abs(np.log(np.maximum(r, 1e-3) / np.maximum(r_pix, 1e-3))) < tol_log
    return ~(projection.chosen() | same)


def prepare_sample(scan, config: PseudoLabelConfig | None = None, *, with_labels: bool = True,
                   projection=None, second_pass: bool = False, collision_tol_log: float = 0.05) -> dict:
    """Everything training and inference need from one scan, as numpy arrays.

    Returns a dict with ``x`` (4, H, W) float32, the maps of :data:`MAP_KEYS` (1, H, W)
    float32 when ``with_labels`` (pseudo-labels; inference skips them), ``projection`` and,
    with pseudo-labels, ``pseudo`` (the :class:`~liornet.pseudolabels.PseudoLabels`). With
    ``second_pass`` (and labels), ``second`` holds the same keys for the second-pass image of
    the scan (None when no point needs one).
    """
    from snowbench.projection import project_scan

    cfg = config or PseudoLabelConfig()
    proj = projection if projection is not None else project_scan(scan)
    if with_labels:
        pl = cascade(scan, cfg, projection=proj)
        refl = pl.reflectivity
    else:
        from liornet.pseudolabels import reflectivity_standin

        pl = None
        refl = reflectivity_standin(scan, cfg.reflectivity)
    feats = input_features(scan, refl)  # (N, 4)
    out = {"x": proj.image(feats, fill=np.float32(0.0)), "projection": proj}  # (4, H, W)
    if pl is None:
        return out
    r = scan.range.astype(np.float64)
    z = np.asarray(scan.xyz[:, 2], dtype=np.float64)
    inten = scan.intensity_as("unit").astype(np.float64)
    dist = np.where(np.isfinite(pl.dist_k), pl.dist_k, np.inf)
    per_point = np.stack([
        np.ones(len(scan)),
        pl.final.astype(np.float64),
        pl.stage["cond1"].astype(np.float64),
        np.zeros(len(scan)),  # edges come from the pixel map below
        np.where(pl.stage["cond1"], 1.0 / np.maximum(dist, 0.01), 0.0),
        inten - pl.intensity_thr,
        r - cfg.range_limit_m,
        (pl.ground_z_m + cfg.ground_margin_m) - z,
    ], axis=1).astype(np.float32)  # (N, 8)
    maps = proj.image(per_point, fill=np.float32(0.0))  # (8, H, W)
    if pl.edge_pixels is not None:
        maps[3] = pl.edge_pixels.astype(np.float32)
    for i, k in enumerate(MAP_KEYS):
        out[k] = maps[i:i + 1]
    out["pseudo"] = pl
    out["second"] = None
    if second_pass:
        from snowbench.projection import project_scan

        idx = np.flatnonzero(second_pass_points(proj, r, collision_tol_log))
        if idx.size:
            sub = scan.subset(idx)
            proj2 = project_scan(sub, width=proj.width)
            if pl.edge is not None:
                per_point[:, 3] = pl.edge.astype(np.float32)  # per-point Cond3 decision
            maps2 = proj2.image(per_point[idx], fill=np.float32(0.0))  # (8, H, W)
            sec = {"x": proj2.image(feats[idx], fill=np.float32(0.0)), "projection": proj2}
            for i, k in enumerate(MAP_KEYS):
                sec[k] = maps2[i:i + 1]
            out["second"] = sec
    return out
