"""Optional inference backends of the learned filters: ONNX Runtime and OpenVINO (imports torch).

A learned filter with ``backend="onnxruntime"`` or ``backend="openvino"`` exports its float32
network to ONNX at ``prepare()`` (LIORNet: its inference copy; LiSnowNet: the trained model in
eval mode, whose plain ``F.pad`` paddings export with dynamic sizes where the inference copy's
single-copy padding fixed the image size in the graph) (torch's ``torch.onnx.export`` with ``dynamo=True``:
batch, image height and width dynamic, so one file serves every sensor) and runs it with that
runtime instead of torch:

- ONNX Runtime (``onnxruntime``, CPU execution provider, all graph optimisations, ``threads``
  intra-op threads, one inter-op thread);
- OpenVINO (``openvino``, the ``CPU`` device reading the same ONNX file, latency hint,
  ``INFERENCE_PRECISION_HINT="f32"`` so that CPUs with bfloat16 units still compute in float32,
  ``threads`` inference threads, compiled networks cached on disk: :func:`ov_cache_dir`);
- ``openvino-int8``: that ONNX file quantised to int8 (:func:`quantize_onnx`, static, QDQ)
  and run by OpenVINO as above (OpenVINO runs the convolutions between quantise / dequantise
  pairs with its int8 kernels; the rest stays float32).

The float backends compute in float32 from the same weights as the torch path; they order the
arithmetic differently (other convolution kernels), so scores agree to rounding, not bit for
bit (``tests/test_backends.py`` bounds the difference on the wads-mini frames and compares the
masks). The int8 backend is numerically different (8-bit weights and activations): its bound
is on decisions and pooled F1, not on scores (same file). Speed figures and the CPU they were
measured on: ``docs/learned-speed.md``.

Export cache: ``$SNOWBENCH_CACHE/exports-v1/`` (beside the scan cache, same base directory,
see :mod:`snowbench.cache`), one ``.onnx`` file per network and weights: the name holds the
SHA-256 of the weights file, the network kind, the torch version and :data:`EXPORT_FORMAT`, so
other weights or another torch export again. Exporting takes tens of seconds (once per
machine); a file that is already there is used as it is. The int8 file sits beside its float
file (:func:`quantize_onnx` gives its name).

The runtimes are optional: ``pip install 'snowbench[onnx]'`` (ONNX Runtime plus the exporter's
``onnx`` and ``onnxscript``) or ``'snowbench[openvino]'``; ``openvino-int8`` needs both
(``'snowbench[onnx,openvino]'``: ONNX Runtime's quantisation tool writes the int8 file).
Without them, choosing the backend raises :class:`~snowbench.errors.MissingDependencyError`
naming the extra.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import warnings
from pathlib import Path

import numpy as np

from snowbench.errors import ConfigError, MissingDependencyError

__all__ = ["check_backend", "EXPORTED_BACKENDS", "EXPORT_FORMAT", "QUANT_FORMAT", "quantize_onnx", "ExportedNet", "export_dir",
           "file_digest", "require_backend", "ov_cache_dir",
           "export_onnx", "exported_network", "lisnownet_residual", "liornet_probability", "example_image"]

#: backend name -> (runtime module, extra that installs it)
EXPORTED_BACKENDS = {"onnxruntime": ("onnxruntime", "onnx"), "openvino": ("openvino", "openvino"),
                     "openvino-int8": ("openvino", "onnx,openvino")}
#: int8 backends -> the extra modules they need at ``prepare()`` (ONNX Runtime's quantisation tool)
_QUANTISER_MODULES = {"openvino-int8": ("onnxruntime",)}
#: Bumped when the quantisation recipe (:func:`quantize_onnx`) changes, so old files are not reused.
QUANT_FORMAT = "int8-q1"
#: Bumped when the export (wrappers, opset, dynamic axes) changes, so old files are not reused.
EXPORT_FORMAT = "onnx-v2"
_OPSET = 18
# the exporter's own dependencies (torch.onnx.export(dynamo=True))
_EXPORTER_MODULES = ("onnx", "onnxscript")


def check_backend(backend: str, device, who: str) -> None:
    """For an exported ``backend``: a :class:`~snowbench.base.FilterParamError` unless ``device``
    is ``"cpu"``, then :func:`require_backend`. Other backends pass unchecked."""
    if backend not in EXPORTED_BACKENDS:
        return
    if device != "cpu":
        from snowbench.base import FilterParamError

        raise FilterParamError(f"{who}: backend={backend!r} runs on the CPU only, got device={device!r}")
    require_backend(backend, who)


def require_backend(backend: str, who: str) -> None:
    """Raise :class:`MissingDependencyError` (one line naming the extra) when ``backend``'s
    runtime or the ONNX exporter's libraries are not installed."""
    runtime, extra = EXPORTED_BACKENDS[backend]
    for mod in (runtime, *_EXPORTER_MODULES, *_QUANTISER_MODULES.get(backend, ())):
        try:
            importlib.import_module(mod)
        except ImportError:
            raise MissingDependencyError(
                f"{who}: backend={backend!r} needs the Python package {mod!r}; install it with "
                f"pip install 'snowbench[{extra}]'") from None


def file_digest(path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def export_dir() -> Path:
    """``$SNOWBENCH_CACHE/exports-v1`` (the base directory of :func:`snowbench.cache.cache_root`)."""
    from snowbench.cache import cache_root

    return cache_root().parent / "exports-v1"


def export_onnx(module, example, name: str, weights_digest: str) -> Path:
    """The ONNX file of ``module`` (an eval-mode torch module of one input (B, C, H, W)),
    exported with dynamic batch, height and width, cached under :func:`export_dir`.

    ``example`` is an input tensor of the right channel count; ``name`` says which network.
    """
    import torch

    tag = f"{name}-{weights_digest[:16]}-torch{torch.__version__.split('+')[0]}-{EXPORT_FORMAT}.onnx"
    path = export_dir() / tag
    if path.is_file():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    # DYNAMIC, not AUTO: an export that would fix the height or width in the graph fails here
    # instead of giving a file that refuses other sensors' images later
    dims = {0: torch.export.Dim("batch", max=64), 2: torch.export.Dim.DYNAMIC, 3: torch.export.Dim.DYNAMIC}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
        warnings.simplefilter("ignore")
        prog = torch.onnx.export(module, (example,), dynamo=True, input_names=["x"], output_names=["y"],
                                 opset_version=_OPSET, dynamic_shapes=(dims,), verbose=False)
    prog.save(str(tmp))
    os.replace(tmp, path)  # atomic: a concurrent process sees the whole file or none
    return path


def quantize_onnx(float_path: Path, calibration, calibration_tag: str) -> Path:
    """The int8 copy of the float32 ONNX file ``float_path``, cached beside it
    (the tool and runtime facts used: docs/sources.md#onnx-runtime-and-openvino).

    Static post-training quantisation with ONNX Runtime's tool
    (``onnxruntime.quantization.quantize_static``): QDQ format (QuantizeLinear /
    DequantizeLinear pairs around every convolution, which OpenVINO executes as int8),
    convolution weights int8 symmetric per output channel, activations uint8 with ranges from
    the minimum and maximum seen on the calibration inputs (``CalibrationMethod.MinMax``),
    after ``quant_pre_process`` (shape inference and ONNX Runtime's graph optimisation).

    ``calibration`` is a callable returning an iterable of float32 arrays (B, C, H, W), the
    network's inputs on unlabelled scans; it is called only when the file is not cached.
    ``calibration_tag`` names those inputs in the file name
    (``<float file>-int8-q1-<tag>-ort<version>.onnx``): other calibration data, another
    recipe (:data:`QUANT_FORMAT`) or another ONNX Runtime quantise again.
    """
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    float_path = Path(float_path)
    path = float_path.with_name(f"{float_path.stem}-{QUANT_FORMAT}-{calibration_tag}-ort{ort.__version__}.onnx")
    if path.is_file():
        return path

    class _Reader(CalibrationDataReader):
        def __init__(self):
            self._it = iter(calibration())

        def get_next(self):
            x = next(self._it, None)
            return None if x is None else {"x": np.ascontiguousarray(x, dtype=np.float32)}

    pre = path.with_name(f".{path.stem}.{os.getpid()}.pre.onnx")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quant_pre_process(str(float_path), str(pre), skip_symbolic_shape=True)
            quantize_static(str(pre), str(tmp), _Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax)
        os.replace(tmp, path)  # atomic, as export_onnx
    finally:
        for leftover in (pre, tmp):
            leftover.unlink(missing_ok=True)
    return path


class ExportedNet:
    """An exported network run by ONNX Runtime or OpenVINO: ``net(x)`` maps a float32 array
    (B, C, H, W) to the network's output as float32 numpy, on ``threads`` CPU threads (default:
    ``torch.get_num_threads()``, which the filters set from their ``threads`` parameter for the
    call). One compiled session per thread count, built on first use (:meth:`session`)."""

    def __init__(self, backend: str, onnx_path: Path) -> None:
        if backend not in EXPORTED_BACKENDS:
            raise ConfigError(f"unknown exported backend {backend!r}; choose {', '.join(EXPORTED_BACKENDS)}")
        self.backend = backend
        self.onnx_path = Path(onnx_path)
        self._sessions: dict[int, object] = {}

    def session(self, threads: int):
        """The compiled network for ``threads`` CPU threads (built once per thread count)."""
        threads = int(threads)
        if threads not in self._sessions:
            self._sessions[threads] = (_ort_session if self.backend == "onnxruntime" else _ov_model)(self.onnx_path, threads)
        return self._sessions[threads]

    def __call__(self, x: np.ndarray, threads: int | None = None) -> np.ndarray:
        if threads is None:
            import torch

            threads = torch.get_num_threads()
        x = np.ascontiguousarray(x, dtype=np.float32)
        s = self.session(threads)
        if self.backend == "onnxruntime":
            return s.run(None, {"x": x})[0]
        return s(x)[0]

    def __getstate__(self):
        # compiled sessions do not pickle; a copy compiles its own on first use
        return {"backend": self.backend, "onnx_path": self.onnx_path, "_sessions": {}}

    def runtime_version(self) -> str:
        mod = importlib.import_module(EXPORTED_BACKENDS[self.backend][0])
        return f"{self.backend} {getattr(mod, '__version__', '?')}"


def exported_network(backend: str, module, example, name: str, weights_path, threads: int | None = None, *,
                     calibration=None, calibration_tag: str | None = None) -> ExportedNet:
    """Export ``module`` (cached, :func:`export_onnx`), for an int8 backend quantise it
    (cached, :func:`quantize_onnx` with ``calibration`` and ``calibration_tag``), and compile it
    for ``backend`` on ``threads`` threads (the session a filter's first scan would otherwise build)."""
    path = export_onnx(module, example, name, file_digest(weights_path))
    if backend in _QUANTISER_MODULES:
        if calibration is None or not calibration_tag:
            raise ConfigError(f"backend {backend!r} needs calibration inputs and their tag")
        path = quantize_onnx(path, calibration, calibration_tag)
    net = ExportedNet(backend, path)
    if threads is not None:
        net.session(threads)
    return net


def lisnownet_residual(model):
    """LiSnowNet's residual as one module: x (B, C, H, W) -> (y - x) * valid, as
    :func:`snowbench.filters.lisnownet.model.residual_image` computes it."""
    from torch import nn

    class Residual(nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            valid, y = self.m(x)
            return (y - x) * valid.to(y.dtype)

    return Residual(model).eval()


def liornet_probability(net):
    """LIORNet's snow probability as one module: x (P, 4, H, W) -> sigmoid(main head) (P, H, W),
    as :func:`liornet.inference.forward_probabilities` computes it."""
    import torch
    from torch import nn

    class Probability(nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            return torch.sigmoid(self.m(x, main_only=True)[-1])[:, 0]

    return Probability(net).eval()


def example_image(channels: int, batch: int = 2, height: int = 64, width: int = 2048):
    """An export example (B, C, H, W): batch 2 (a batch of 1 would fix the batch size in the
    graph), values in [-1, 1) so that both empty (< 0) and valid pixels occur."""
    import torch

    g = torch.Generator().manual_seed(0)
    return torch.rand((batch, channels, height, width), generator=g) * 2.0 - 1.0


def _ort_session(path: Path, threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _ov_model(path: Path, threads: int):
    import openvino as ov

    # CACHE_DIR: OpenVINO keeps the compiled network there and loads it in the next process
    # (0.08-0.11 s instead of 0.4-0.7 s on the 2-core AVX2 EPYC; the same outputs bit for bit)
    cfg = {"INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY",
           "CACHE_DIR": str(ov_cache_dir())}
    return ov.Core().compile_model(str(path), "CPU", cfg)


def ov_cache_dir() -> Path:
    """``$SNOWBENCH_CACHE/exports-v1/openvino-cache``: OpenVINO's compiled-model cache
    (``CACHE_DIR``; OpenVINO names its files by the network and the device settings)."""
    return export_dir() / "openvino-cache"
