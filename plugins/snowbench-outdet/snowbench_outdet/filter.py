"""The ``outdet`` filter: 3D-OutDet's published WADS weights (or a ``snowbench train outdet``
checkpoint) through the official inference.

Inference, as the official ``eval_wads.py`` and ``dataset/_point_cloud_dataset.py`` of
sporsho/3D_OutDet (commit 49c1a1a) compute it:

1. the 9 nearest points of every point, the point itself included, exact Euclidean kNN over the
   scan itself (:func:`snowbench.neighbors.knn_self`, float32; equidistant neighbours ordered by
   index);
2. neighbour feature ``distance + 1`` (metres + 1);
3. x, y, z, intensity normalised per channel with the official constants
   (:data:`MEAN`, :data:`STD`; intensity on WADS's raw 0..255 scale);
4. the network (:mod:`snowbench_outdet.model`; evaluated on the CPU by
   :mod:`snowbench_outdet.fast`), argmax of two logits, class 1 = snow (WADS label 110; a tie
   goes to class 0, as ``torch.argmax``), computed as the sign of logit 1 minus logit 0 (one
   output channel, :func:`snowbench_outdet.fast.margins`). The score is the softmax
   probability of class 1, the logistic function of that difference.

The official evaluation scores de-duplicated WADS files (``dataset/remove_duplicate.py``:
``np.unique`` over x, y, z, intensity and label); snowbench's ``wads`` dataset de-duplicates
the same way by default.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from snowbench import FilterCard, FilterParamError, SeenData, SnowFilter

__all__ = ["OutDet", "MEAN", "STD", "PUBLISHED", "WEIGHTS_DIR", "OFFICIAL_TRAIN_SEQUENCES", "OFFICIAL_VALID_SEQUENCES",
           "published_seen_data", "features"]

#: Per-channel mean of x, y, z (m) and intensity (raw 0..255) of the official WADS dataset class.
MEAN = np.array([0.3420934, -0.01516175, -0.5889243, 9.875928])
#: Per-channel standard deviation, same source.
STD = np.array([25.845459, 18.93466, 1.5863657, 14.734034])

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
#: The published WADS checkpoints shipped with the plugin (sporsho/3D_OutDet 49c1a1a,
#: ``saved_models/bin_desnow_wads/``), by the name ``weights=`` accepts, with their sha256.
PUBLISHED = {
    "outdet.pt": "f83a87f964a93d5f61161279417de9466dc842a259ff6bb2cad0d72fa365271d",
    "penalized_outdet.pt": "d8527cf85841b52e7b2bdaadbdeef208fe34f145f49bce6127c589e0d0d83203",
}
#: WADS sequences of the official split file ``binary_desnow_wads.yaml``.
OFFICIAL_TRAIN_SEQUENCES = ("14", "15", "18", "20", "24", "28", "34", "36", "37")
OFFICIAL_VALID_SEQUENCES = ("11", "16")


def published_seen_data(name: str) -> tuple[SeenData, ...]:
    """What a published checkpoint saw: the official train sequences (points and labels) and the
    validation sequences (labels; the official ``train_wads.py`` keeps the epoch of best
    validation IoU, so they selected the weights)."""
    src = f"published 3D-OutDet checkpoint {name} (sporsho/3D_OutDet 49c1a1a, split of binary_desnow_wads.yaml)"
    return (SeenData("wads", (), "labels", "trained", f"{src}: train sequences", sequences=OFFICIAL_TRAIN_SEQUENCES),
            SeenData("wads", (), "labels", "selected", f"{src}: validation sequences", sequences=OFFICIAL_VALID_SEQUENCES))


def features(xyz: np.ndarray, intensity_raw255: np.ndarray, k: int = 9, *, grid_order: bool = False):
    """Network inputs of one cloud: (x (N, 4) float32 normalised, dist + 1 (N, k) float32,
    ind (N, k) int64), as the official dataset class computes them.

    With ``grid_order``, the rows come in the kNN's grid order and ``order`` (N,) int64 comes
    last: row r is point ``order[r]``, ``ind`` holds rows (:func:`snowbench.neighbors.knn_self`);
    the network gives each point the same result in either order."""
    from snowbench.neighbors import knn_self

    res = knn_self(xyz, k, return_index=True, grid_order=grid_order)  # (N, k) float32 metres, (N, k) int64
    dist, ind = res[0], res[1]
    if grid_order:
        xyz, intensity_raw255 = np.take(xyz, res[2], axis=0), np.take(intensity_raw255, res[2])
    if len(xyz) < k:  # fewer points than neighbours: repeat the farthest one found (never in WADS)
        last = np.maximum((ind >= 0).sum(1) - 1, 0)
        rows = np.arange(len(xyz))
        missing = ind < 0
        ind = np.where(missing, ind[rows, last][:, None], ind)
        dist = np.where(missing, dist[rows, last][:, None], dist)
    from . import fast

    dist = np.ascontiguousarray(dist, dtype=np.float32)
    x = fast.features(xyz, intensity_raw255, dist, MEAN, STD)  # float64 arithmetic, as the official code
    return (x, dist, ind, res[2]) if grid_order else (x, dist, ind)


class OutDet(SnowFilter):
    """3D-OutDet (Raisuddin et al., IEEE IV 2024): a point-wise network over 9-nearest-neighbour
    neighbourhoods, supervised, about 11 k parameters. Official code: sporsho/3D_OutDet.

    Parameters
    ----------
    weights : str
        Checkpoint: ``"outdet.pt"`` (default; the paper's WADS model) or
        ``"penalized_outdet.pt"`` (a later published variant, training setup undocumented),
        both shipped with the plugin and checked against their sha256; or the path of a
        checkpoint written by ``snowbench train outdet`` or an official state dict file (read
        with ``weights_only=True``).
    threads : int or None
        CPU threads of the forward pass (a pool of Python threads running the numba kernels
        and single-threaded ``torch.mm``); ``None`` (default) = the thread policy of
        :mod:`snowbench.threads` (usable cores // concurrent workers). The kNN follows
        ``OMP_NUM_THREADS`` (``snowbench run --threads``).
    """

    #: Mask and score come from one forward pass.
    score_is_free = True

    card = FilterCard(
        name="outdet",
        title="3D-OutDet",
        citation=("A. M. Raisuddin, T. Cortinhal, J. Holmblad, E. E. Aksoy, 3D-OutDet: A Fast and Memory Efficient "
                  "Outlier Detector for 3D LiDAR Point Clouds in Adverse Weather, IEEE IV 2024"),
        code="https://github.com/sporsho/3D_OutDet",
        inputs=("intensity",),
        family="learned",
        requires_training=True,
        deterministic=True,
        permutation_equivariant=False,
        devices=("cpu",),
        training_datasets=("wads",),
        version="1",
        notes=("supervised (trained with labels); published WADS weights trained on WADS sequences "
               + ", ".join(OFFICIAL_TRAIN_SEQUENCES) + ", validated on " + ", ".join(OFFICIAL_VALID_SEQUENCES)
               + "; not permutation-equivariant only where neighbours are equidistant (ranked by index)"),
    )
    uses_numba = True  # the process executor warms numba in its workers (SnowFilter.uses_numba)

    def __init__(self, weights: str = "outdet.pt", threads: int | None = None) -> None:
        self.weights = weights
        self.threads = threads

    def validate_params(self) -> None:
        name = self.card.name
        if not isinstance(self.weights, (str, Path)) or not str(self.weights):
            raise FilterParamError(f"{name}: weights must be 'outdet.pt', 'penalized_outdet.pt' or a checkpoint path, "
                                   f"got {self.weights!r}")
        if self.threads is not None and (isinstance(self.threads, bool) or not isinstance(self.threads, (int, np.integer))
                                         or self.threads < 1):
            raise FilterParamError(f"{name}: threads must be a positive integer or None, got {self.threads!r}")

    # ---- weights -----------------------------------------------------------------------
    def weights_path(self) -> Path:
        """The file this filter loads (a shipped checkpoint by name, else the path given)."""
        w = str(self.weights)
        return WEIGHTS_DIR / w if w in PUBLISHED else Path(w)

    def prepare(self) -> None:
        if getattr(self, "net_", None) is not None and getattr(self, "loaded_from_", None) == str(self.weights_path()):
            return
        self.validate_params()
        from . import fast

        self.net_, self.seen_ = _load(self.weights_path(), published=str(self.weights) in PUBLISHED)
        self.eval_weights_ = fast.EvalWeights(self.net_)
        self.loaded_from_ = str(self.weights_path())

    def seen_data(self) -> tuple:
        return tuple(self.card.seen_data) + tuple(getattr(self, "seen_", ()) or ())

    def __getstate__(self):  # pickles (Dask, process pools) carry parameters, not the loaded net
        return {k: v for k, v in self.__dict__.items() if not k.endswith("_")}

    # ---- inference -------------------------------------------------------------------------
    def _predict_and_score(self, scan):
        from snowbench.threads import resolve_threads

        from . import fast

        self.prepare()
        n_threads = resolve_threads(self.threads)
        # in the kNN's grid order (neighbours near in memory), mapped back to the scan's order once
        x, dist, ind, order = features(scan.xyz, scan.intensity_as("raw255"), grid_order=True)
        z = np.empty(len(order), dtype=np.float32)
        z[order] = fast.margins(self.eval_weights_, x, dist, ind, threads=n_threads)  # logit 1 - logit 0
        prob = 1.0 / (1.0 + np.exp(-z.astype(np.float64)))  # softmax probability of class 1
        return z > 0, prob.astype(np.float32)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _load(path: Path, *, published: bool):
    """(eval-mode OutDetNet, seen records) from a shipped, official or plugin checkpoint; any
    problem is one CheckpointError line naming the file. An official state dict whose sha256 is
    a published one gets that checkpoint's records; another state dict records nothing (its
    training data is unknown)."""
    import torch

    from snowbench.nn import Checkpoint, CheckpointError, load_checkpoint, load_state_into
    from snowbench.nn.checkpoint import torch_load_quiet

    from .model import ARCH, OutDetNet

    if path.is_dir():
        raise CheckpointError(f"checkpoint {path}: is a directory, not a checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: file not found (outdet weights are 'outdet.pt', "
                              "'penalized_outdet.pt' or a checkpoint path)")
    got = _sha256(path)
    if published:
        want = PUBLISHED[path.name]
        if got != want:
            raise CheckpointError(f"checkpoint {path}: sha256 {got[:12]}… is not the published {path.name} ({want[:12]}…)")
    net = OutDetNet()
    try:
        obj = torch_load_quiet(path)
    except Exception as exc:  # noqa: BLE001 - torch raises several types for bad files
        first = (str(exc).strip().splitlines() or [""])[0]
        raise CheckpointError(f"checkpoint {path}: cannot be read, the file is corrupt, truncated or not a safe "
                              f"torch checkpoint ({type(exc).__name__}: {first})") from None
    if isinstance(obj, dict) and "format" in obj:  # a snowbench checkpoint (snowbench train outdet)
        ckpt = load_checkpoint(path, ARCH, model=net)
        seen = ckpt.seen_data()
    elif isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        load_state_into(net, Checkpoint(path=path, arch=dict(ARCH), state_dict=obj))  # an official state dict
        # the published weights, wherever they lie, are known by their sha256
        known = {h: name for name, h in PUBLISHED.items()}.get(got)
        seen = published_seen_data(known) if known else ()
    else:
        raise CheckpointError(f"checkpoint {path}: neither a snowbench checkpoint nor a 3D-OutDet state dict")
    return net.eval(), tuple(seen)
