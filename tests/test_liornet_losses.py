"""LIORNet loss terms (Eqs. 1-6): values against numpy formulas, gradients against autograd /
closed forms, the stop-gradient of the sparsity term, and the uncertainty weighting."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from liornet.losses import (  # noqa: E402
    LIORNetLoss,
    edge_loss,
    intensity_loss,
    reflectivity_loss,
    sparsity_loss,
    threshold_penalty,
)


def _np_sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def _np_bce(logit, t):
    p = _np_sigmoid(logit)
    return -(t * np.log(p) + (1 - t) * np.log(1 - p))


@pytest.fixture
def batch():
    g = torch.Generator().manual_seed(0)
    shape = (2, 1, 4, 6)
    valid = (torch.rand(shape, generator=g) > 0.2).float()
    cand = valid * (torch.rand(shape, generator=g) > 0.5).float()
    target = cand * (torch.rand(shape, generator=g) > 0.4).float()
    edge = valid * (torch.rand(shape, generator=g) > 0.8).float()
    return {
        "valid": valid, "cand": cand, "target": target, "edge": edge,
        "inv_dist": cand * torch.rand(shape, generator=g) * 5,
        "d_int": (torch.rand(shape, generator=g) - 0.5) * 0.02,
        "d_range": (torch.rand(shape, generator=g) - 0.5) * 4,
        "d_ground": (torch.rand(shape, generator=g) - 0.5) * 0.2,
        "logits": (torch.randn(shape, generator=g) * 2).requires_grad_(True),
    }


def test_intensity_and_reflectivity_bce(batch):
    lg = batch["logits"].detach().numpy().astype(np.float64)
    t = batch["target"].numpy()
    v = batch["valid"].numpy().astype(bool)
    c = batch["cand"].numpy().astype(bool)
    L1 = intensity_loss(batch["logits"], batch["target"], batch["valid"])
    assert float(L1.detach()) == pytest.approx(_np_bce(lg, t)[v].mean(), rel=1e-5)
    L2 = reflectivity_loss(batch["logits"], batch["target"], batch["cand"])
    assert float(L2.detach()) == pytest.approx(_np_bce(lg, t)[c].mean(), rel=1e-5)
    # gradient of mean BCE-with-logits: (sigmoid(l) - t) / n on the domain, 0 elsewhere
    (g,) = torch.autograd.grad(L1, batch["logits"])
    want = np.where(v, (_np_sigmoid(lg) - t) / v.sum(), 0.0)
    np.testing.assert_allclose(g.numpy(), want, rtol=1e-4, atol=1e-7)


def test_edge_suppression_toward_zero(batch):
    lg = batch["logits"].detach().numpy().astype(np.float64)
    e = batch["edge"].numpy().astype(bool)
    L3 = edge_loss(batch["logits"], batch["edge"])
    assert float(L3.detach()) == pytest.approx(np.log1p(np.exp(lg))[e].mean(), rel=1e-5)  # BCE(l, 0) = softplus(l)
    (g,) = torch.autograd.grad(L3, batch["logits"])
    np.testing.assert_allclose(g.numpy(), np.where(e, _np_sigmoid(lg) / e.sum(), 0.0), rtol=1e-4, atol=1e-7)
    # no edge pixels -> 0, graph kept
    z = edge_loss(batch["logits"], torch.zeros_like(batch["edge"]))
    assert float(z.detach()) == 0.0 and z.requires_grad


def test_sparsity_value_and_stop_gradient(batch):
    lg = batch["logits"].detach().numpy().astype(np.float64)
    c = batch["cand"].numpy().astype(bool)
    L4 = sparsity_loss(batch["logits"], batch["inv_dist"], batch["cand"])
    want = (_np_sigmoid(lg) * batch["inv_dist"].numpy())[c].mean()
    assert float(L4.detach()) == pytest.approx(want, rel=1e-5)
    assert not L4.requires_grad  # w_i = stopgrad(M_hat): no path back to the logits
    # through a network: a sparsity-only objective gives the network zero gradient, while under
    # uncertainty weighting its log sigma still learns
    net = torch.nn.Conv2d(1, 1, 3, padding=1)
    crit = LIORNetLoss(lambdas=(0, 0, 0, 1, 0))
    x = torch.randn(2, 1, 4, 6)
    b = {k: v for k, v in batch.items() if k != "logits"}
    total, _ = crit(net(x), b, use_uncertainty=True)
    total.backward()
    assert all(p.grad is None or float(p.grad.abs().max()) == 0.0 for p in net.parameters())
    assert float(crit.log_sigma.grad[3].abs()) > 0


def test_threshold_penalty_value_and_gradient(batch):
    lg = batch["logits"].detach().numpy().astype(np.float64)
    v = batch["valid"].numpy().astype(bool)
    a, b_, g_ = 1.0, 2.0, 0.5
    pen = (a * _np_sigmoid(batch["d_int"].numpy() / (1 / 255.0)) + b_ * _np_sigmoid(batch["d_range"].numpy() / 1.0)
           + g_ * _np_sigmoid(batch["d_ground"].numpy() / 0.05))
    L5 = threshold_penalty(batch["logits"], batch["d_int"], batch["d_range"], batch["d_ground"], batch["valid"],
                           alpha=a, beta=b_, gamma=g_)
    assert float(L5.detach()) == pytest.approx((_np_sigmoid(lg) * pen)[v].mean(), rel=1e-5)
    (g,) = torch.autograd.grad(L5, batch["logits"])
    s = _np_sigmoid(lg)
    np.testing.assert_allclose(g.numpy(), np.where(v, s * (1 - s) * pen / v.sum(), 0.0), rtol=1e-4, atol=1e-7)


def test_total_uncertainty_and_fixed_modes(batch):
    b = {k: v for k, v in batch.items() if k != "logits"}
    crit = LIORNetLoss(lambdas=(1, 1, 0, 1, 1), fixed_weights=(2, 1, 1, 1, 3))
    with torch.no_grad():
        crit.log_sigma.copy_(torch.tensor([0.1, -0.2, 0.3, 0.0, 0.5]))
    L = crit.terms(batch["logits"], b).detach().numpy()
    s = crit.log_sigma.detach().numpy()
    lam = np.array([1, 1, 0, 1, 1.0])
    tot_uw, terms = crit(batch["logits"], b, use_uncertainty=True)
    assert float(tot_uw.detach()) == pytest.approx((lam * (L / (2 * np.exp(s)) + s / 2)).sum(), rel=1e-5)
    tot_fx, _ = crit(batch["logits"], b, use_uncertainty=False)
    assert float(tot_fx.detach()) == pytest.approx((lam * np.array([2, 1, 1, 1, 3]) * L).sum(), rel=1e-5)
    assert set(terms) == {"intensity", "reflectivity", "edge", "sparsity", "threshold"}
    # deep supervision: terms averaged over heads
    two = [batch["logits"], batch["logits"] * 0.5]
    _, t2 = crit(two, b)
    L_half = crit.terms(batch["logits"] * 0.5, b).detach().numpy()
    assert t2["intensity"] == pytest.approx((L[0] + L_half[0]) / 2, rel=1e-5)
    with pytest.raises(ValueError, match="5 entries"):
        LIORNetLoss(lambdas=(1, 1))
