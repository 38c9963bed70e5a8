"""LIORNet as a snowbench filter (a built-in of the registry, ``snowbench/registry.py``).

Paper: J.-i. Park and I. Shim, "LIORNet: Self-Supervised LiDAR Snow Removal Framework for
Autonomous Driving under Adverse Weather Conditions" (manuscript; docs/sources.md#liornet).
Official code: none public; this is a reimplementation (package ``liornet``; decisions are
written in each module's docstring: :mod:`liornet.pseudolabels`, :mod:`liornet.networks`,
:mod:`liornet.losses`, :mod:`liornet.postprocess`, :mod:`liornet.train`).

Inference: scan -> range image (range, intensity, reflectivity stand-in, validity; nearest
point wins a pixel) -> U-Net / U-Net++ -> sigmoid snow probability per pixel -> handed back to
*every* input point through the projection -> snow
where probability > ``threshold`` -> post-processing (snow beyond ``pp_range_m`` or at/below the
ground restored as non-snow). The per-point score is the probability, with post-processed
points set to 0 when ``postprocess`` is on, so thresholding the score reproduces the mask.

Collided points (decision, ``collision``): about 16 % of de-duplicated WADS points lose their pixel to a
nearer point. Handing them the pixel's decision (``"pixel"``) is wrong where the pixel's point
is a snowflake *in front of* a surface: the surface point behind inherits "snow". The default
was chosen after looking at wads-mini data, including the validation frames' labels (history in
docs/liornet.md; declared as seen data in ``LIORNET_DEFAULTS_SEEN``). ``"second_pass"`` keeps the
pixel's decision only for collided points on the same
surface as the chosen one (``|log r - log r_pixel| < collision_tol_log``, 0.05 as the Cond3
surface test) and re-projects the others into a new range image (nearest of *them* wins) for
another pass of the network, up to ``max_passes`` images; what remains after the last pass takes its
pixel's decision. The images of all passes are built first (which points go into the next pass
depends on the projection only) and go through the network as one batch: one forward call per
scan (:mod:`liornet.inference`, which also describes the ``backend`` options).

Score and mask come from that one inference (``score_is_free``): runs time
``predict_with_score``, and the timed figure includes the score.

This module imports no torch at import time (the registry imports it to list filters); torch
is loaded in :meth:`LIORNetFilter.prepare`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from liornet.model import BACKENDS, EXPORTED, load_model  # BACKENDS, load_model: re-exported (public names)
from snowbench.base import FilterCard, FilterParamError, SnowFilter
from snowbench.errors import ConfigError
from snowbench.provenance import cpu_isa, native_bf16
from snowbench.seen import WADS_MINI_VAL, SeenData, defaults_in_use, wads_frames

__all__ = ["LIORNetFilter", "SHIPPED_WEIGHTS", "STUDENT_WEIGHTS", "load_model", "predict_points", "COLLISION_MODES",
           "BACKENDS", "LIORNET_DEFAULTS_SEEN"]

# Inference defaults chosen while looking at wads-mini data (docs/liornet.md, "Model selection"):
# (param, default, record); a record applies only while its parameter keeps that default.
LIORNET_DEFAULTS_SEEN = (
    ("collision", "second_pass",
     SeenData("wads", WADS_MINI_VAL, "labels", "selected",
              "collision='second_pass' default, chosen after the first model's false positives on these "
              "validation frames were binned by range (95 % beyond 20 m)")),
    ("collision", "second_pass",
     SeenData("wads", wads_frames("36", 42223, 42223), "points", "selected",
              "collision='second_pass' default: the network's far 'snow' points on this frame were inspected "
              "(no labels): 7 of 2,008 were the chosen point of their pixel")),
)

COLLISION_MODES = ("second_pass", "pixel")

SHIPPED_WEIGHTS = Path(__file__).with_name("weights") / "liornet-unetpp-synthetic.pt"
#: A smaller network (U-Net, base width 4) distilled from SHIPPED_WEIGHTS: ``weights="student"``.
STUDENT_WEIGHTS = Path(__file__).with_name("weights") / "liornet-unet4-distilled.pt"


def predict_points(net, scan, *, width=None, reflectivity: str = "auto", device: str = "cpu",
                   collision: str = "second_pass", collision_tol_log: float = 0.05, max_passes: int = 2) -> np.ndarray:
    """Snow probability of every point (N,) float32 with the trained ``net`` as it is (the
    reference path, :func:`liornet.inference.predict_points_reference`; see the module
    docstring on collisions). The filter itself runs the faster :mod:`liornet.inference` path."""
    if collision not in COLLISION_MODES:
        raise ConfigError(f"collision must be one of {COLLISION_MODES}, got {collision!r}")
    from liornet.inference import predict_points_reference

    return predict_points_reference(net, scan, width=width, reflectivity=reflectivity, device=device,
                                    collision=collision, collision_tol_log=collision_tol_log, max_passes=max_passes)


class LIORNetFilter(SnowFilter):
    """LIORNet (U-Net++ with deep supervision and post-processing by default).

    Parameters
    ----------
    weights : str or None
        Checkpoint path; ``None`` = the shipped weights
        (``liornet/weights/liornet-unetpp-synthetic.pt``, trained self-supervised on
        ``synthetic-default``, recipe in ``liornet/weights/README.md``); ``"student"`` = the
        shipped student (``liornet/weights/liornet-unet4-distilled.pt``: a U-Net of base width 4
        distilled from those weights on the same unlabelled scans; faster, with its own
        accuracy, ``liornet/weights/README.md``).
    threshold : float
        Snow iff probability > threshold (default 0.5, the sigmoid mask head's natural cut).
    postprocess : bool
        Apply PP (default True: the paper's best configurations, IDs 4 and 12, use it).
    pp_range_m : float
        PP sensing limit, metres. Default 71.235 (the theoretical limit of Table model_compare);
        the paper's Table performance_compare uses 20 m.
    ground_margin_m : float
        PP ground test ``z <= ground_z + margin``, metres (default 0.25, as the pseudo-labels).
    ground_z_m : float or None
        Ground height in the sensor frame, metres; None = ``-profile.mounting_height_m``.
    reflectivity : str
        Reflectivity input: ``"auto"`` (the per-profile stand-in, see
        :mod:`liornet.pseudolabels`), ``"intensity_r2"``, ``"zero"``, ``"scan"``.
    width : int or None
        Range-image width; None = the profile's (2048 for WADS and VLP-32C).
    threads : int or None
        torch CPU threads during inference, set for the call and restored after. None (default)
        = the thread policy of :mod:`snowbench.threads`: usable cores // concurrent workers
        (``$SNOWBENCH_WORKERS``, set by ``snowbench run --jobs N``), never torch's default.
    device : str
        ``"cpu"`` or ``"cuda"``.
    collision : str
        ``"second_pass"`` (default) or ``"pixel"``: how points that lost their pixel to a
        nearer point get a decision (module docstring).
    collision_tol_log : float
        Same-surface test of a collided point, ``|log r - log r_pixel|`` (default 0.05).
    max_passes : int
        Range images per scan with ``"second_pass"`` (default 2).
    backend : str
        ``"torch"`` (default: BatchNorm folded, channels-last, float32), ``"torch-reference"``
        (the trained modules unchanged, one forward per pass: the reference path) or
        ``"torch-bf16"`` (bfloat16 autocast; numerically different; on the CPU refused with a
        one-line error unless the CPU has bfloat16 instructions, AVX512_BF16 or AMX-BF16, since
        torch emulates it otherwise, about 10x slower than float32 on an AVX2 AMD EPYC),
        ``"onnxruntime"`` or ``"openvino"`` (the float32 inference copy exported to ONNX at
        ``prepare()`` and run by ONNX Runtime or OpenVINO on the CPU; optional extras
        ``snowbench[onnx]`` / ``snowbench[openvino]``; scores agree with ``"torch"`` to rounding,
        see :mod:`snowbench.nn.backends` and ``docs/learned-speed.md``), or ``"openvino-int8"``
        (that export quantised to int8 at ``prepare()``, activation ranges calibrated on 8
        unlabelled ``synthetic-default`` scans, run by OpenVINO; needs both extras;
        numerically different from float32: a few points near the threshold change their
        decision, bound and accuracy row in ``docs/learned-speed.md``). See
        :mod:`liornet.inference`.
    """

    score_is_free = True

    card = FilterCard(
        name="liornet",
        title="LIORNet",
        citation=("Park & Shim, LIORNet: Self-Supervised LiDAR Snow Removal Framework for Autonomous Driving under "
                  "Adverse Weather Conditions (manuscript; venue unverified)"),
        code="none public (reimplementation in package liornet)",
        inputs=("intensity", "profile"),
        family="learned",
        requires_training=True,
        deterministic=True,
        permutation_equivariant=False,
        devices=("cpu", "cuda"),
        training_datasets=("synthetic-default",),
        seen_data=tuple(r for _, _, r in LIORNET_DEFAULTS_SEEN),
        version="1",
        notes="self-supervised on Algorithm 1 pseudo-labels; per-point decisions via range-image back-projection",
    )
    uses_numba = True  # the process executor warms numba in its workers (SnowFilter.uses_numba)

    def __init__(self, weights=None, threshold=0.5, postprocess=True, pp_range_m=71.235, ground_margin_m=0.25,
                 ground_z_m=None, reflectivity="auto", width=None, threads=None, device="cpu",
                 collision="second_pass", collision_tol_log=0.05, max_passes=2, backend="torch") -> None:
        self.weights = weights
        self.threshold = threshold
        self.postprocess = postprocess
        self.pp_range_m = pp_range_m
        self.ground_margin_m = ground_margin_m
        self.ground_z_m = ground_z_m
        self.reflectivity = reflectivity
        self.width = width
        self.threads = threads
        self.device = device
        self.collision = collision
        self.collision_tol_log = collision_tol_log
        self.max_passes = max_passes
        self.backend = backend

    # SnowFilter defines ``device`` as a read-only property; this filter takes it as a parameter.
    device = None  # type: ignore[assignment]

    def validate_params(self) -> None:
        self._validate_numbers()
        if self.reflectivity not in ("auto", "intensity_r2", "zero", "scan"):
            raise FilterParamError(f"liornet: reflectivity must be auto, intensity_r2, zero or scan, got {self.reflectivity!r}")
        if self.device not in ("cpu", "cuda"):
            raise FilterParamError(f"liornet: device must be 'cpu' or 'cuda', got {self.device!r}")
        if self.collision not in COLLISION_MODES:
            raise FilterParamError(f"liornet: collision must be one of {COLLISION_MODES}, got {self.collision!r}")
        if int(self.max_passes) < 1 or not float(self.collision_tol_log) > 0:
            raise FilterParamError("liornet: max_passes must be >= 1 and collision_tol_log > 0")
        if self.backend not in BACKENDS:
            raise FilterParamError(f"liornet: backend must be one of {BACKENDS}, got {self.backend!r}")
        self._check_exported_backend()
        if self.backend == "torch-bf16" and self.device == "cpu" and not native_bf16():
            raise FilterParamError(
                f"liornet: backend='torch-bf16' needs a CPU with bfloat16 instructions (AVX512_BF16 or AMX-BF16); "
                f"this one ({cpu_isa()}) has none, so torch would emulate bf16, about 10x slower than float32 "
                f"(measured on an AVX2 AMD EPYC): use backend='torch'")

    def _validate_numbers(self) -> None:
        """Threshold, post-processing range, threads and width (the other checks: :meth:`validate_params`)."""
        if not 0.0 <= float(self.threshold) <= 1.0:
            raise FilterParamError(f"liornet: threshold must be in [0, 1], got {self.threshold!r}")
        if not float(self.pp_range_m) > 0:
            raise FilterParamError(f"liornet: pp_range_m must be > 0 metres, got {self.pp_range_m!r}")
        if self.threads is not None and (isinstance(self.threads, bool) or not isinstance(self.threads, (int, np.integer))
                                         or self.threads < 1):
            raise FilterParamError(f"liornet: threads must be a positive integer or None, got {self.threads!r}")
        if self.width is not None and int(self.width) < 16:
            raise FilterParamError(f"liornet: width must be >= 16 columns, got {self.width!r}")

    def _check_exported_backend(self) -> None:
        """onnxruntime / openvino / openvino-int8: the runtime installed (else MissingDependencyError), device cpu."""
        if self.backend in EXPORTED:
            from snowbench.nn.backends import check_backend  # (snowbench.nn imports torch)

            check_backend(self.backend, self.device, "liornet")

    def weights_path(self) -> Path:
        if self.weights is None:
            return SHIPPED_WEIGHTS
        return STUDENT_WEIGHTS if self.weights == "student" else Path(self.weights)

    def prepare(self) -> None:
        """Load the weights and build the inference copy (once); raises CheckpointError with the file name on a bad file."""
        key = (self.weights_path(), self.backend, self.device)
        if getattr(self, "net_", None) is not None and getattr(self, "loaded_key_", None) == key:
            return
        import torch

        from liornet.inference import inference_network

        if self.device == "cuda" and not torch.cuda.is_available():  # torch's own refusal is an AssertionError
            raise FilterParamError("liornet: device 'cuda' requested but CUDA is not available")
        net, ckpt = load_model(self.weights_path())
        self.net_ = net.to(self.device)
        self.infer_net_ = None if self.backend == "torch-reference" else inference_network(self.net_)
        if self.backend in EXPORTED:  # the inference copy exported (snowbench.nn.backends)
            self.infer_net_ = self._exported(self.infer_net_)
        self.loaded_from_ = self.weights_path()
        self.loaded_key_ = key
        self.checkpoint_extra_ = ckpt.extra
        self.checkpoint_seen_ = ckpt.seen_data()

    def _exported(self, infer_net):
        """The exported (and for ``"openvino-int8"`` quantised) inference copy, compiled."""
        import functools

        from liornet.inference import calibration_images, calibration_tag
        from snowbench.nn import backends
        from snowbench.threads import resolve_threads

        kw = dict(width=self.width, reflectivity=self.reflectivity, collision=self.collision,
                  collision_tol_log=float(self.collision_tol_log), max_passes=int(self.max_passes))
        return backends.exported_network(self.backend, backends.liornet_probability(infer_net), backends.example_image(4),
                                         "liornet", self.weights_path(), resolve_threads(self.threads),
                                         calibration=functools.partial(calibration_images, **kw),
                                         calibration_tag=calibration_tag(**kw))

    def seen_data(self) -> tuple:
        """Records of the defaults in use, plus the loaded checkpoint's ``provenance["seen"]``
        (what the weights were trained on; known after :meth:`prepare`)."""
        return defaults_in_use(self, LIORNET_DEFAULTS_SEEN) + tuple(getattr(self, "checkpoint_seen_", ()))

    # ---- inference ----------------------------------------------------------------------
    def _probabilities(self, scan) -> np.ndarray:
        from liornet import inference
        from snowbench.threads import resolve_threads, torch_threads

        self.prepare()
        kw = dict(width=self.width, reflectivity=self.reflectivity, device=self.device, collision=self.collision,
                  collision_tol_log=float(self.collision_tol_log), max_passes=int(self.max_passes))
        with torch_threads(resolve_threads(self.threads)):
            if self.backend == "torch-reference":
                return inference.predict_points_reference(self.net_, scan, **kw)
            return inference.predict_points(self.infer_net_, scan, backend=self.backend, **kw)

    def _pp_keep(self, scan) -> np.ndarray:
        from liornet.postprocess import postprocess

        if self.ground_z_m is not None:
            gz = float(self.ground_z_m)
        else:
            gz = -float(scan.profile.mounting_height_m)
        ones = np.ones(len(scan), dtype=bool)
        return postprocess(ones, scan.range, scan.xyz[:, 2], range_limit_m=float(self.pp_range_m),
                           ground_z_m=gz, ground_margin_m=float(self.ground_margin_m))

    def _score(self, scan) -> np.ndarray:
        prob = self._probabilities(scan)
        if self.postprocess:
            prob = np.where(self._pp_keep(scan), prob, np.float32(0.0)).astype(np.float32)
        return prob

    def _predict(self, scan) -> np.ndarray:
        return self._score(scan) > float(self.threshold)

    def _predict_and_score(self, scan):
        score = self._score(scan)
        return score > float(self.threshold), score
