"""LIORNet inference: every range image of a scan in one batched forward (imports torch).

:func:`predict_points_reference` is the plain path (one projection and one forward of the
trained modules per pass, in turn) and the reference the others are tested against.
:func:`predict_points` gives the same per-point probabilities with less work:

- the range images of all passes are built before any forward: which points go into pass
  ``p + 1`` depends only on the projection of pass ``p`` (collided, not on the chosen point's
  surface; :func:`liornet.data.second_pass_points`), never on the network's output. Features are
  computed once per point and indexed per pass, and a pass's projection is re-decided among its
  points (:func:`snowbench.projection.project_subset`) instead of projecting a new scan;
- the images go through the network as one batch (one forward call per scan);
- the network is an inference copy (:func:`inference_network`): BatchNorm folded into the
  convolutions, ReLU and the shortcut sum in place, channels-last memory layout, and only the
  main head computed (the deep-supervision heads are training-only).

Backends (the filter's ``backend`` parameter):

- ``"torch"`` (default): the inference copy in float32. Folding BatchNorm reorders floating
  point operations, so probabilities differ from the reference by rounding (about 1e-6); masks
  on the 12 wads-mini frames were identical (README, "Learned filters on a CPU").
- ``"torch-reference"``: :func:`predict_points_reference` with the trained modules unchanged.
- ``"torch-bf16"``: the inference copy under ``torch.autocast`` in bfloat16. Numerically
  different: a few points near the threshold change their decision (bound measured in the
  README). Fast only on CPUs with bfloat16 instructions (AVX512_BF16 / AMX-BF16); elsewhere
  torch emulates it (network 10x slower than float32 on an AVX2 AMD EPYC), so the filter refuses
  it there (:class:`liornet.filter.LIORNetFilter`). :func:`forward_probabilities` itself does
  not check, so the accuracy bound can be measured on any CPU.
- ``"onnxruntime"``, ``"openvino"``: the inference copy exported to ONNX and run by that
  runtime in float32 (:mod:`snowbench.nn.backends`; ``net`` is then the
  :class:`~snowbench.nn.backends.ExportedNet`).
- ``"openvino-int8"``: that export quantised to int8 (static, QDQ,
  :func:`snowbench.nn.backends.quantize_onnx`) with activation ranges calibrated on the pass
  images of the first :data:`INT8_CALIBRATION_SCANS` scans of ``synthetic-default`` (the
  shipped weights' own training scans, labels stripped; :func:`calibration_images`), run by
  OpenVINO. Numerically different from float32: its own accuracy row and bound
  (``docs/learned-speed.md``).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from liornet.model import BACKENDS
from liornet.networks import ResidualBlock
from snowbench.nn.backends import EXPORTED_BACKENDS

__all__ = ["BACKENDS", "inference_network", "build_pass_images", "predict_points", "predict_points_reference",
           "forward_probabilities", "calibration_images", "calibration_tag", "INT8_CALIBRATION_SCANS"]

#: ``backend="openvino-int8"`` calibrates on the pass images of this many ``synthetic-default`` scans (0, 1, ...).
INT8_CALIBRATION_SCANS = 8


class FusedResidualBlock(nn.Module):
    """A :class:`~liornet.networks.ResidualBlock` in eval mode with BatchNorm folded into its convolutions."""

    def __init__(self, block: ResidualBlock) -> None:
        super().__init__()
        self.conv1 = fuse_conv_bn_eval(block.conv1, block.bn1)
        self.conv2 = fuse_conv_bn_eval(block.conv2, block.bn2)
        self.short = None if isinstance(block.short, nn.Identity) else fuse_conv_bn_eval(block.short[0], block.short[1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.conv1(x), inplace=True)
        y = self.conv2(y)
        y += x if self.short is None else self.short(x)
        return F.relu(y, inplace=True)


def _fuse_blocks(module: nn.Module) -> None:
    for name, child in module.named_children():
        if isinstance(child, ResidualBlock):
            setattr(module, name, FusedResidualBlock(child))
        else:
            _fuse_blocks(child)


def inference_network(net: nn.Module, channels_last: bool = True) -> nn.Module:
    """An eval-only copy of a LIORNet backbone: BatchNorm folded, channels-last (the original is untouched)."""
    inf = copy.deepcopy(net).eval()
    _fuse_blocks(inf)
    for p in inf.parameters():
        p.requires_grad_(False)
    if channels_last:
        inf = inf.to(memory_format=torch.channels_last)
    return inf


def _features(scan, reflectivity: str) -> np.ndarray:
    from liornet.data import input_features
    from liornet.pseudolabels import reflectivity_standin

    return input_features(scan, reflectivity_standin(scan, reflectivity))  # (N, 4) float32


def build_pass_images(scan, *, width=None, reflectivity: str = "auto", collision: str = "second_pass",
                      collision_tol_log: float = 0.05, max_passes: int = 2):
    """The range images of every pass and which points each pass decides.

    Returns ``(images, passes)``: ``images`` (P, 4, H, W) float32; ``passes`` a list of
    ``(projection, members, decided)`` per pass with ``members`` (M_p,) int64 the scan indices in
    the pass's image and ``decided`` (M_p,) bool the members that take this pass's probability
    (all of them on the last pass).
    """
    from liornet.data import second_pass_points
    from snowbench.projection import project_scan, project_subset

    proj0 = project_scan(scan, width=width)
    feats = _features(scan, reflectivity)  # (N, 4) float32
    rng = scan.range  # (N,) float32
    members = np.arange(len(scan), dtype=np.int64)
    proj = proj0
    images, passes = [], []
    n_passes = 1 if collision == "pixel" else int(max_passes)
    for p in range(n_passes):
        images.append(proj.image(feats[members] if p else feats, fill=np.float32(0.0)))  # (4, H, W)
        if p == n_passes - 1:
            passes.append((proj, members, np.ones(members.size, dtype=bool)))
            break
        later = second_pass_points(proj, rng[members], collision_tol_log)  # (M_p,) bool
        passes.append((proj, members, ~later))
        if not later.any():
            break
        members = members[later]
        proj = project_subset(proj0, scan.xyz, members)
    return np.stack(images), passes  # (P, 4, H, W)


def calibration_images(n_scans: int = INT8_CALIBRATION_SCANS, **image_kw):
    """The int8 calibration inputs: for each of the first ``n_scans`` ``synthetic-default``
    scans (labels stripped), its pass images (P, 4, H, W) as :func:`build_pass_images` builds
    them with ``image_kw`` (the filter's width, reflectivity and collision settings)."""
    import snowbench
    from snowbench.nn.training import strip_labels

    ds = snowbench.create_dataset("synthetic-default")
    for i in range(int(n_scans)):
        yield build_pass_images(strip_labels(ds.load(i)), **image_kw)[0]


def calibration_tag(n_scans: int = INT8_CALIBRATION_SCANS, **image_kw) -> str:
    """A file-name tag of :func:`calibration_images` ``(n_scans, **image_kw)``: the dataset, the
    scan count and a digest of the image settings and of the generator's version and seeded
    set (which fix the scans' bytes, so no scan is generated or read to compute it)."""
    import hashlib
    import json

    from snowbench.datasets import synthetic

    spec = json.dumps({"set": [synthetic.DEFAULT_VERSION, synthetic.GENERATOR_VERSION, synthetic.DEFAULT_SET],
                       "kw": image_kw}, sort_keys=True, default=str)
    return f"synthetic-default{int(n_scans)}-{hashlib.sha256(spec.encode()).hexdigest()[:8]}"


def forward_probabilities(net: nn.Module, images: np.ndarray, device: str = "cpu", backend: str = "torch") -> np.ndarray:
    """Sigmoid of the main head for a batch of images (P, 4, H, W) -> (P, H, W) float32, one forward."""
    if backend in EXPORTED_BACKENDS:  # net: the exported network (snowbench.nn.backends.ExportedNet)
        return net(images)
    x = torch.from_numpy(np.ascontiguousarray(images)).to(device)
    if backend != "torch-reference":
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        if backend == "torch-bf16":
            with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16):
                logits = net(x, main_only=True)[-1]
        else:
            logits = net(x, main_only=True)[-1]
        prob = torch.sigmoid(logits.float())[:, 0]
        return prob.cpu().numpy()  # (P, H, W)


def predict_points(net, scan, *, width=None, reflectivity: str = "auto", device: str = "cpu",
                   collision: str = "second_pass", collision_tol_log: float = 0.05, max_passes: int = 2,
                   backend: str = "torch") -> np.ndarray:
    """Snow probability of every point (N,) float32 from one forward of all pass images.

    ``net`` is :func:`inference_network` of the trained backbone (any module with a
    ``forward(x, main_only=True)`` works; the trained one gives the reference's values).
    """
    images, passes = build_pass_images(scan, width=width, reflectivity=reflectivity, collision=collision,
                                       collision_tol_log=collision_tol_log, max_passes=max_passes)
    probs = forward_probabilities(net, images, device, backend)  # (P, H, W)
    out = np.zeros(len(scan), dtype=np.float32)
    for prob_img, (proj, members, decided) in zip(probs, passes, strict=True):
        pp = proj.back_project(prob_img)  # (M_p,)
        out[members[decided]] = pp[decided]
    return out


def _forward_one(net, scan, proj, reflectivity: str, device: str) -> np.ndarray:
    from liornet.data import prepare_sample
    from liornet.pseudolabels import PseudoLabelConfig

    sample = prepare_sample(scan, PseudoLabelConfig(reflectivity=reflectivity), with_labels=False, projection=proj)
    x = torch.from_numpy(np.ascontiguousarray(sample["x"]))[None].to(device)  # (1, 4, H, W)
    with torch.inference_mode():
        return torch.sigmoid(net(x)[-1])[0, 0].float().cpu().numpy()  # (H, W)


def predict_points_reference(net, scan, *, width=None, reflectivity: str = "auto", device: str = "cpu",
                             collision: str = "second_pass", collision_tol_log: float = 0.05,
                             max_passes: int = 2) -> np.ndarray:
    """The plain path: per pass, project the remaining points as a new scan and run the trained net."""
    from liornet.data import second_pass_points
    from snowbench.projection import project_scan

    n = len(scan)
    prob = np.zeros(n, dtype=np.float32)
    todo = np.arange(n)
    for p in range(int(max_passes)):
        sub = scan if p == 0 else scan.subset(todo)
        proj = project_scan(sub, width=width)
        pp = proj.back_project(_forward_one(net, sub, proj, reflectivity, device))  # (n_sub,)
        if collision == "pixel" or p == int(max_passes) - 1:
            prob[todo] = pp
            break
        done = ~second_pass_points(proj, sub.range, collision_tol_log)
        prob[todo[done]] = pp[done]
        todo = todo[~done]
        if todo.size == 0:
            break
    return prob
