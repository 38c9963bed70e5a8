"""LIORNet loss terms (Park & Shim, LIORNet paper, Eqs. 1-6) and the total with uncertainty weighting.

All terms take the network's *logits* (B, 1, H, W); the mask is ``M_hat = sigmoid(logits)``.
Per-pixel inputs come from :func:`liornet.data.prepare_sample` (all (B, 1, H, W) float):
``valid`` (pixel holds a point), ``target`` (M_final, the pseudo-label after Cond1..4),
``cand`` (Cond1 candidates), ``edge`` (Cond3 edge pixels), ``inv_dist`` (1 / dist_k of Cond1
candidates, Eq. 4, 0 elsewhere) and the signed violations ``d_int`` (I - I_thr, unit
intensity), ``d_range`` (r - d_max, metres), ``d_ground`` (ground level - z, metres; > 0 below
the ground surface).

Decisions (the paper gives the formulas but not every domain or scale)
---------------------------------------------------------------------
1. Intensity consistency (Eq. 1): BCE(M_hat, M_final) over all valid pixels; computed from the
   logits (``binary_cross_entropy_with_logits``), the same value, numerically stable.
2. Reflectivity discrimination (Eq. 2): the paper writes the same BCE(M_hat, M_final); to give
   it its own role ("learn the zero-reflectivity rule") we restrict it to the Cond1 candidates,
   the pixels on which Cond2 decides.
3. Edge suppression (Eq. 3): BCE-with-logits toward 0 on the edge pixels E; 0 when E is empty.
4. Density-aware sparsity (Eq. 4): (1/N) sum_i w_i / dist_k(p_i) over the N Cond1 candidates
   with ``w_i = stopgrad(M_hat(p_i))``: as the paper says, the term passes no gradient to the
   network; under uncertainty weighting only its log sigma learns from it (a statistical
   prior). ``dist_k`` is clipped below at 1 cm so one duplicate-like pair cannot dominate.
5. Threshold penalty (Eq. 5): alpha*sigma(dI/t_I) + beta*sigma(dd/t_d) + gamma*sigma(dz/t_z),
   weighted per pixel by M_hat (only *predicted* snow is penalised; the paper: "predicted snow
   points are penalized when ...") and averaged over valid pixels. Temperatures: t_I = one raw
   count (1/255), t_d = 1 m, t_z = 5 cm; alpha = beta = gamma = 1 (**unverified**: the paper
   gives no values).
6. Total (Eq. 6): sum_i lambda_i (L_i / (2 exp(log sigma_i)) + log sigma_i / 2) with learnable
   log sigma_i (init 0); the fixed-weight mode is sum_i lambda_i w_i L_i (w_i = 1). Lambda_i in
   {0, 1} switch terms on and off for the ablation.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from snowbench.errors import ConfigError

__all__ = [
    "TERMS",
    "intensity_loss",
    "reflectivity_loss",
    "edge_loss",
    "sparsity_loss",
    "threshold_penalty",
    "LIORNetLoss",
]

TERMS = ("intensity", "reflectivity", "edge", "sparsity", "threshold")


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    den = mask.sum()
    if float(den) == 0.0:
        return values.sum() * 0.0  # keeps the graph, value 0
    return (values * mask).sum() / den


def intensity_loss(logits, target, valid):
    """Eq. 1: BCE(M_hat, M_final) over valid pixels."""
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return _masked_mean(bce, valid)


def reflectivity_loss(logits, target, cand):
    """Eq. 2: BCE(M_hat, M_final) over the Cond1 candidates (where Cond2 decides)."""
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return _masked_mean(bce, cand)


def edge_loss(logits, edge):
    """Eq. 3: BCE_logit(M_hat|_E, 0)."""
    bce = F.binary_cross_entropy_with_logits(logits, torch.zeros_like(logits), reduction="none")
    return _masked_mean(bce, edge)


def sparsity_loss(logits, inv_dist, cand):
    """Eq. 4: mean over candidates of stopgrad(M_hat) / dist_k (no gradient to the network)."""
    w = torch.sigmoid(logits).detach()
    return _masked_mean(w * inv_dist, cand)


def threshold_penalty(logits, d_int, d_range, d_ground, valid, *, alpha=1.0, beta=1.0, gamma=1.0,
                      t_int=1.0 / 255.0, t_range=1.0, t_ground=0.05):
    """Eq. 5, weighted by the predicted snow probability, averaged over valid pixels."""
    pen = (alpha * torch.sigmoid(d_int / t_int) + beta * torch.sigmoid(d_range / t_range)
           + gamma * torch.sigmoid(d_ground / t_ground))
    return _masked_mean(torch.sigmoid(logits) * pen, valid)


class LIORNetLoss(nn.Module):
    """Eq. 6. ``lambdas`` (5,) switch terms; ``weighting`` "uncertainty" or "fixed".

    ``forward(outputs, batch, use_uncertainty)``: ``outputs`` is the list of head logits (deep
    supervision: every head gets the full loss, averaged over heads); returns
    ``(total, {term: value})`` with term values averaged over heads (detached floats).
    """

    def __init__(self, lambdas=(1, 1, 1, 1, 1), fixed_weights=(1, 1, 1, 1, 1), alpha=1.0, beta=1.0,
                 gamma=1.0, t_int=1.0 / 255.0, t_range=1.0, t_ground=0.05) -> None:
        super().__init__()
        if len(lambdas) != 5 or len(fixed_weights) != 5:
            raise ConfigError("LIORNetLoss: lambdas and fixed_weights need 5 entries (one per term)")
        self.register_buffer("lambdas", torch.tensor([float(v) for v in lambdas]))
        self.register_buffer("fixed_weights", torch.tensor([float(v) for v in fixed_weights]))
        self.log_sigma = nn.Parameter(torch.zeros(5))
        self.pen = dict(alpha=alpha, beta=beta, gamma=gamma, t_int=t_int, t_range=t_range, t_ground=t_ground)

    def terms(self, logits, b) -> torch.Tensor:
        return torch.stack([
            intensity_loss(logits, b["target"], b["valid"]),
            reflectivity_loss(logits, b["target"], b["cand"]),
            edge_loss(logits, b["edge"]),
            sparsity_loss(logits, b["inv_dist"], b["cand"]),
            threshold_penalty(logits, b["d_int"], b["d_range"], b["d_ground"], b["valid"], **self.pen),
        ])  # (5,)

    def combine(self, L: torch.Tensor, use_uncertainty: bool) -> torch.Tensor:
        if use_uncertainty:
            s = self.log_sigma
            return (self.lambdas * (L / (2.0 * torch.exp(s)) + s / 2.0)).sum()
        return (self.lambdas * self.fixed_weights * L).sum()

    def forward(self, outputs, batch, use_uncertainty: bool = False):
        if isinstance(outputs, torch.Tensor):
            outputs = [outputs]
        Ls = torch.stack([self.terms(o, batch) for o in outputs]).mean(dim=0)  # (5,)
        total = self.combine(Ls, use_uncertainty)
        return total, {t: float(v) for t, v in zip(TERMS, Ls.detach(), strict=True)}
