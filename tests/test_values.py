"""Value fitting: the Gauss-Newton product of Eq. (34) and the trust-region constraint (Eq. 33)."""

import pytest
import torch
from torch.func import functional_call, jacrev

from optexp.networks import flat_params
from optexp.values import ValueFitter, ValueFunction, explained_variance


def _data(seed=0, n=200):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=g)
    return obs, torch.sin(obs[:, 0]) + 0.5 * obs[:, 1] ** 2


def test_trust_region_fit_reduces_loss_and_stays_in_region():
    torch.manual_seed(0)
    vf = ValueFunction(3, (16,))
    obs, y = _data()
    with torch.no_grad():
        v0 = vf(obs)
    sigma2 = float((v0 - y).pow(2).mean())
    fitter = ValueFitter(vf, "trust_region", max_kl=0.05, iters=1)
    stats = fitter.fit(obs, y)
    assert stats["vf_loss_after"] < stats["vf_loss_before"]
    with torch.no_grad():
        kl = float((vf(obs) - v0).pow(2).mean() / (2 * sigma2))  # Eq. (33)'s constraint
    assert 0 < kl <= 0.05 + 1e-9


def test_gauss_newton_product_is_jtj():
    """The divergence's Hessian at φ_old equals (1/(Nσ²)) Σ j_n j_nᵀ (Eq. 34)."""
    torch.manual_seed(1)
    vf = ValueFunction(3, (4,)).double()
    obs, y = _data(1, 30)
    obs, y = obs.double(), y.double()
    params = {k: p.detach() for k, p in vf.named_parameters()}
    J = jacrev(lambda p: functional_call(vf, p, (obs,)))(params)
    J = torch.cat([J[k].reshape(30, -1) for k in params], 1)
    sigma2 = 0.7
    GN = J.T @ J / (30 * sigma2)
    from optexp.networks import flat_grad

    plist = list(vf.parameters())
    with torch.no_grad():
        v_old = vf(obs)
    kl = (vf(obs) - v_old).pow(2).mean() / (2 * sigma2)
    kg = flat_grad(kl, plist, create_graph=True)
    v = torch.randn(J.shape[1], dtype=torch.float64)
    Hv = flat_grad(kg @ v, plist)
    torch.testing.assert_close(Hv, GN @ v)


def test_adam_fit_learns():
    torch.manual_seed(0)
    vf = ValueFunction(3, (32,))
    obs, y = _data()
    fitter = ValueFitter(vf, "adam", iters=150, lr=3e-3, batch_size=50)
    fitter.fit(obs, y)
    with torch.no_grad():
        assert explained_variance(vf(obs), y) > 0.8


def test_explained_variance():
    y = torch.tensor([1.0, 2.0, 3.0])
    assert explained_variance(y, y) == 1.0
    assert explained_variance(torch.full((3,), 2.0), y) == pytest.approx(0.0)


def test_unknown_method():
    with pytest.raises(ValueError, match="trust_region or adam"):
        ValueFitter(ValueFunction(2), "lbfgs")


def test_fit_is_deterministic():
    outs = []
    for _ in range(2):
        torch.manual_seed(0)
        vf = ValueFunction(3, (8,))
        obs, y = _data()
        ValueFitter(vf, "adam", iters=2, seed=4).fit(obs, y)
        outs.append(flat_params(vf))
    assert torch.equal(*outs)
