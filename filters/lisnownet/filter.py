"""LiSnowNet: self-supervised snow removal on the range image (registered as ``lisnownet``).

Paper: M.-Y. Yu, R. Vasudevan, M. Johnson-Roberson, "LiSnowNet: Real-time Snow Removal for
LiDAR Point Clouds", IROS 2022, pp. 6820-6826, doi:10.1109/IROS47612.2022.9982248.
Official code: https://github.com/umautobots/lisnownet (``tools/models.py``, ``eval.py``).

This module imports no torch at import time (the registry imports it to list filters); the
network lives in :mod:`snowbench.filters.lisnownet.model` and the training command in
:mod:`snowbench.filters.lisnownet.train`, both imported on use.

How it decides
--------------
The scan is projected to a 2-channel range image (cbrt(range), cbrt(intensity/255), empty
pixels -1; rows from the ring table, columns floor((1 - (atan2(y, x)/pi + 1)/2) W)). The
network reconstructs a "snow-free" image y; the residual (Delta_d, Delta_i) = y - x (in cbrt
space) is large where a point does not fit the sparse (in wavelet and Fourier domain) scene.
A point is snow when (official ``eval.py``)::

    (Delta_d * Delta_i^3 > tau  and  z > z_min_m  and  I < intensity_max_unit)  or  range < near_range_m

The per-point score is Delta_d * Delta_i^3 of the point's pixel. Every input point gets a
decision: points that collided in the projection (another, nearer point won their pixel) get
their pixel's score and, by default, their *own* z, intensity and range in the other three
tests (``collided="own"``); ``collided="pixel"`` gives them the winning point's decision
instead (what scoring only the projected image amounts to).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from snowbench.base import FilterCard, FilterParamError, NotFittedError, SnowFilter

__all__ = ["LiSnowNet", "snow_rule", "default_tau", "FEATURE_CHANNELS", "DEFAULT_WEIGHTS", "BACKENDS"]

#: Input channels of the network, as :mod:`snowbench.nn.rangeimage` names them.
FEATURE_CHANNELS = ("range_cbrt", "intensity_cbrt")

#: The checkpoint shipped with the package: self-supervised on wads-mini frames 36/042223-042230
#: (labels never read), epoch and tau chosen on the validation frames 36/042231-042234
#: (``filters/weights/lisnownet-wads-mini.md``). The earlier synthetic weights stay beside it.
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "lisnownet-wads-mini.pt"

# tau per sensor profile: README of umautobots/lisnownet (eval.py --threshold 8e-3 for WADS,
# 1.2e-2 for CADC, whose sensor is the VLP-32C).
TAU_BY_PROFILE = {"wads64": 8e-3, "vlp32c": 1.2e-2}
_TAU_FALLBACK = 8e-3  # other sensors: the WADS value (unverified for them)

#: Inference backends; the first is the default.
BACKENDS = ("torch", "torch-reference", "onnxruntime")  # the last: snowbench.nn.backends


def default_tau(profile) -> float:
    """tau for a sensor profile: 8e-3 (wads64), 1.2e-2 (vlp32c), else 8e-3 (**unverified**)."""
    name = getattr(profile, "name", None)
    return TAU_BY_PROFILE.get(name, _TAU_FALLBACK)


def snow_rule(score: np.ndarray, z: np.ndarray, intensity_unit: np.ndarray, range_m: np.ndarray, *, tau: float,
              z_min_m: float = -1.8, intensity_max_unit: float = 2.0 / 255.0, near_range_m: float = 2.5) -> np.ndarray:
    """LiSnowNet's decision: ``(score > tau & z > z_min_m & I < intensity_max_unit) | range < near_range_m``.

    All inputs (N,); ``score`` = Delta_d * Delta_i^3, ``intensity_unit`` on the [0, 1] scale.
    Returns (N,) bool. Larger ``tau`` never adds a point (the mask for a larger tau is a subset).
    """
    snow = (score > tau) & (z > z_min_m) & (intensity_unit < intensity_max_unit)
    return snow | (range_m < near_range_m)


class LiSnowNet(SnowFilter):
    """LiSnowNet (Yu, Vasudevan, Johnson-Roberson, IROS 2022): residual of a self-supervised MWCNN.

    Official code: umautobots/lisnownet. See the module docstring for the decision rule.

    Parameters
    ----------
    tau : float or None
        Threshold on Delta_d * Delta_i^3 (unitless, cbrt-space residuals). ``None`` takes the
        checkpoint's ``tau_by_profile`` entry for ``scan.profile`` when it has one (chosen on
        the checkpoint's validation split, see ``docs/lisnownet.md``), else the per-sensor
        default: 8e-3 WADS, 1.2e-2 CADC/VLP-32C (official README ``eval.py --threshold``);
        other sensors 8e-3 (**unverified**).
    z_min_m : float
        Snow must lie above this height in the sensor frame, metres (default -1.8, ``eval.py
        --z_ground``; a ground-plane cut for a roof-mounted sensor).
    intensity_max_unit : float
        Snow must be darker than this, on the [0, 1] intensity scale (default 2/255, ``eval.py``
        ``i_thresh``; strict ``<``, so raw WADS intensities 0 and 1 pass).
    near_range_m : float
        Every point closer than this is snow, metres (default 2.5, ``eval.py`` ``d_thresh``).
    weights : str or None
        Checkpoint file: one written by ``snowbench train lisnownet --out``/``--export``, or
        one written by the official ``train.py`` (e.g. ``logs/wads_alpha=5.5/0020.pth``,
        converted on load, read with ``weights_only=True``). ``None`` = the shipped
        ``filters/weights/lisnownet-wads-mini.pt`` (self-supervised on wads-mini 36/042223-042230; epoch
        and tau = 1e-3 for wads64 chosen on 36/042231-042234, so figures on those 12 frames are
        training or selection figures, not test figures).
        ``filters/weights/lisnownet-synthetic.pt`` holds the earlier weights trained on
        ``synthetic-default``.
    width : int or None
        Range-image columns (multiple of 16); ``None`` = ``scan.profile.range_image_width``
        (2048, as the official code).
    device : str
        ``"cpu"`` (default), ``"cuda"``/``"cuda:N"``, or ``"auto"`` (CUDA when available).
    collided : str
        How points that lost their pixel in the projection are decided: ``"own"`` (default; the
        pixel's score with the point's own z, intensity and range) or ``"pixel"`` (the winning
        point's decision).
    threads : int or None
        torch CPU threads for the forward pass (set for the call, then restored); ``None``
        (default) = the thread policy of :mod:`snowbench.threads`: usable cores // concurrent
        workers (``$SNOWBENCH_WORKERS``, set by ``snowbench run --jobs N``), never torch's default.
    backend : str
        ``"torch"`` (default): an inference copy of the network
        (:func:`~snowbench.filters.lisnownet.model.inference_model`: BatchNorm folded into the
        convolutions, no dropout, in-place ReLU and sums, one copy per padding), float32;
        ``"torch-reference"``: the trained modules unchanged (the reference path);
        ``"onnxruntime"``: the trained model (eval mode) exported to ONNX at ``prepare()`` and run
        by ONNX Runtime on the CPU in float32, which folds the BatchNorm itself (optional extra
        ``snowbench[onnx]``; scores agree with ``"torch"`` to rounding, see
        :mod:`snowbench.nn.backends` and ``docs/learned-speed.md``).
    """

    #: Mask and score come from one forward pass; runs time ``predict_with_score``.
    score_is_free = True

    card = FilterCard(
        name="lisnownet",
        title="LiSnowNet",
        citation="M.-Y. Yu, R. Vasudevan, M. Johnson-Roberson, LiSnowNet: Real-time Snow Removal for LiDAR Point Clouds, IROS 2022",
        code="https://github.com/umautobots/lisnownet",
        inputs=("intensity", "profile"),
        family="learned",
        requires_training=True,
        deterministic=True,
        permutation_equivariant=False,
        devices=("cpu", "cuda"),
        training_datasets=("wads",),
        version="2",
        notes=("self-supervised MWCNN (c0 = 8) on the range image; shipped weights trained on wads-mini 36/042223-042230 "
               "(labels never read), epoch and tau (1e-3 for wads64) chosen on 36/042231-042234"),
    )
    uses_numba = True  # the process executor warms numba in its workers (SnowFilter.uses_numba)

    def __init__(self, tau: float | None = None, z_min_m: float = -1.8, intensity_max_unit: float = 2.0 / 255.0,
                 near_range_m: float = 2.5, weights: str | None = None, width: int | None = None,
                 device: str = "cpu", collided: str = "own", threads: int | None = None,
                 backend: str = "torch") -> None:
        self.tau = tau
        self.z_min_m = z_min_m
        self.intensity_max_unit = intensity_max_unit
        self.near_range_m = near_range_m
        self.weights = weights
        self.width = width
        self.device = device
        self.collided = collided
        self.threads = threads
        self.backend = backend

    # SnowFilter defines ``device`` as a read-only property; this filter takes it as a parameter.
    device = None  # type: ignore[assignment]

    def validate_params(self) -> None:
        name = self.card.name
        self._validate_rule_params(name)
        dev = self.device
        if not isinstance(dev, str) or not (dev in ("cpu", "cuda", "auto") or dev.startswith("cuda:")):
            raise FilterParamError(f"{name}: device must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {dev!r}")
        if self.collided not in ("own", "pixel"):
            raise FilterParamError(f"{name}: collided must be 'own' or 'pixel', got {self.collided!r}")
        if self.threads is not None and (isinstance(self.threads, bool) or not isinstance(self.threads, (int, np.integer))
                                         or self.threads < 1):
            raise FilterParamError(f"{name}: threads must be a positive integer or None, got {self.threads!r}")
        if self.backend not in BACKENDS:
            raise FilterParamError(f"{name}: backend must be one of {BACKENDS}, got {self.backend!r}")
        self._check_exported_backend()
        if self.weights is not None and not isinstance(self.weights, (str, Path)):
            raise FilterParamError(f"{name}: weights must be a checkpoint path or None, got {self.weights!r}")

    def _validate_rule_params(self, name: str) -> None:
        """The decision rule's numbers (tau, heights, intensity, range) and the image width."""
        if self.tau is not None and (not isinstance(self.tau, (int, float)) or not np.isfinite(self.tau)):
            raise FilterParamError(f"{name}: tau must be a finite number or None (per-sensor default), got {self.tau!r}")
        for p in ("z_min_m", "intensity_max_unit", "near_range_m"):
            v = getattr(self, p)
            if not isinstance(v, (int, float)) or not np.isfinite(v):
                raise FilterParamError(f"{name}: {p} must be a finite number, got {v!r}")
        if not 0.0 <= self.intensity_max_unit <= 1.0:
            raise FilterParamError(f"{name}: intensity_max_unit is on the [0, 1] scale, got {self.intensity_max_unit!r}")
        if self.near_range_m < 0:
            raise FilterParamError(f"{name}: near_range_m must be >= 0 m, got {self.near_range_m!r}")
        if self.width is not None and (not isinstance(self.width, (int, np.integer)) or self.width < 16 or self.width % 16):
            raise FilterParamError(f"{name}: width must be a positive multiple of 16 (four Haar levels), got {self.width!r}")

    def _check_exported_backend(self) -> None:
        """onnxruntime / openvino: the runtime installed (else MissingDependencyError), device cpu."""
        if self.backend in ("onnxruntime", "openvino"):
            from snowbench.nn.backends import check_backend  # (snowbench.nn imports torch)

            check_backend(self.backend, self.device, self.card.name)

    # ---- weights ------------------------------------------------------------------------
    def _torch_device(self) -> str:
        import torch

        if self.device == "auto":
            return "cuda" if torch.cuda.is_available() else "cpu"
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise FilterParamError(f"{self.card.name}: device {self.device!r} requested but CUDA is not available")
        return self.device

    def weights_path(self) -> Path:
        """The checkpoint this filter loads."""
        return Path(self.weights) if self.weights is not None else DEFAULT_WEIGHTS

    def prepare(self) -> None:
        """Load the checkpoint onto the device (called before timing starts; cached).

        Raises :class:`snowbench.nn.checkpoint.CheckpointError` (a ValueError naming the file)
        for a missing, corrupt or truncated file, or one of another architecture.
        """
        self.validate_params()
        path = self.weights_path()
        dev = self._torch_device()
        key = (str(path), dev, self.backend)
        if getattr(self, "_loaded_key_", None) == key:
            return
        from snowbench.filters.lisnownet.model import inference_model, load_model

        if self.weights is None and not path.is_file():
            raise NotFittedError(
                f"{self.card.name}: the shipped weights {path} are missing; train some with "
                f"`snowbench train lisnownet --dataset synthetic-default --out ckpt.pt` and pass weights=ckpt.pt"
            )
        model, ckpt = load_model(path, in_channels=len(FEATURE_CHANNELS))  # snowbench or official train.py file
        arch = ckpt.arch
        model.to(dev).eval()
        self.model_ = model
        self.infer_model_ = model if self.backend == "torch-reference" else inference_model(model)
        if self.backend == "onnxruntime":  # the trained model exported (snowbench.nn.backends)
            from snowbench.nn import backends
            from snowbench.threads import resolve_threads

            self.infer_model_ = backends.exported_network(self.backend, backends.lisnownet_residual(model),
                                                          backends.example_image(len(FEATURE_CHANNELS)), "lisnownet",
                                                          path, resolve_threads(self.threads))
        # A checkpoint may carry tau per sensor chosen on its validation split (train --select-min-precision).
        tau_ck = ckpt.extra.get("tau_by_profile") or {}
        self.checkpoint_tau_ = {str(k): float(v) for k, v in tau_ck.items()}
        self.checkpoint_info_ = {"path": str(path), "arch": dict(arch), "epoch": ckpt.epoch,
                                 "dataset": ckpt.extra.get("dataset")}
        self.checkpoint_seen_ = ckpt.seen_data()
        if not self.checkpoint_seen_ and isinstance(ckpt.extra.get("provenance"), dict):
            # Checkpoints written before provenance became a top-level field kept it in extra.
            from snowbench.seen import seen_from_provenance

            self.checkpoint_seen_ = seen_from_provenance(ckpt.extra["provenance"])
        self._loaded_key_ = key

    def resolved_tau(self, profile) -> float:
        """The tau used on scans of ``profile``: ``tau`` if given, else the checkpoint's validated
        tau for that sensor (``tau_by_profile``), else the official per-sensor default."""
        if self.tau is not None:
            return float(self.tau)
        name = getattr(profile, "name", None)
        ck = getattr(self, "checkpoint_tau_", {})
        return ck[name] if name in ck else default_tau(profile)

    def seen_data(self) -> tuple:
        """The card's records plus the loaded checkpoint's ``provenance["seen"]`` (what the
        weights were trained on; known after :meth:`prepare`)."""
        return tuple(self.card.seen_data) + tuple(getattr(self, "checkpoint_seen_", ()))

    def __getstate__(self):
        # Copies and pickles carry the parameters only; the weights are reloaded by prepare().
        state = dict(self.__dict__)
        for k in ("model_", "infer_model_", "checkpoint_info_", "checkpoint_tau_", "checkpoint_seen_", "_loaded_key_",
                  "_last_score_"):
            state.pop(k, None)
        return state

    # ---- prediction -----------------------------------------------------------------------
    def _residual_score(self, scan):
        """(score (N,) float32, projection): Delta_d * Delta_i^3 of each point's pixel."""
        from snowbench.filters.lisnownet.model import residual_image

        from snowbench.nn.rangeimage import scan_to_range_image

        self.prepare()
        img, proj = scan_to_range_image(scan, FEATURE_CHANNELS, width=self.width)  # (2, H, W) float32
        h = img.shape[1]
        pad = (-h) % 16
        if pad:  # ring counts that are not a multiple of 16: add empty rows at the bottom, crop after
            img = np.concatenate([img, np.full((img.shape[0], pad, img.shape[2]), -1.0, np.float32)], axis=1)
        if img.shape[2] % 16:
            raise FilterParamError(f"{self.card.name}: range-image width {img.shape[2]} is not a multiple of 16; pass width=")
        from snowbench.threads import resolve_threads, torch_threads

        with torch_threads(resolve_threads(self.threads)):
            if self.backend == "onnxruntime":  # snowbench.nn.backends.ExportedNet
                res = self.infer_model_(img[None])[0]
            else:
                res = residual_image(self.infer_model_, img, self._torch_device())
        res = res[:, :h]  # (2, H, W) float32
        pix_score = res[0] * res[1] ** 3  # (H, W) float32
        return proj.back_project(pix_score).astype(np.float32), proj

    def _decide(self, scan):
        score, proj = self._residual_score(scan)
        tau = self.resolved_tau(scan.profile)
        z = scan.xyz[:, 2]
        inten = scan.intensity_as("unit")
        rng = scan.range
        if self.collided == "pixel":
            owner = proj.pixel_index[proj.row, proj.col]  # (N,) int64: the point that won each point's pixel
            z, inten, rng = z[owner], inten[owner], rng[owner]
        mask = snow_rule(score, z, inten, rng, tau=tau, z_min_m=self.z_min_m,
                         intensity_max_unit=self.intensity_max_unit, near_range_m=self.near_range_m)
        return mask, score

    def _predict(self, scan):
        mask, score = self._decide(scan)
        # Keep the score of this very Scan object (scans are immutable) so that a score_snow()
        # right after predict_snow() -- what the runner does -- costs no second forward pass.
        # predict_snow() itself is never served from this cache, so its timing stays honest.
        import weakref

        self._last_score_ = (weakref.ref(scan), self.params_hash(), score)
        return mask

    def _score(self, scan):
        last = getattr(self, "_last_score_", None)
        if last is not None and last[0]() is scan and last[1] == self.params_hash():
            return last[2]
        return self._residual_score(scan)[0]

    def _predict_and_score(self, scan):
        """Mask and score from one forward pass."""
        return self._decide(scan)
