"""Value fitting: the Gauss-Newton product of Eq. (34) and the trust-region constraint (Eq. 33)."""

import pytest
import torch
from torch import nn
from torch.func import functional_call, jacrev

from optexp.core.networks import flat_params
from optexp.models.values import ValueFitter, ValueFunction, explained_variance, gauss_newton_fvp


def _data(seed=0, n=200):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=g)
    return obs, torch.sin(obs[:, 0]) + 0.5 * obs[:, 1] ** 2


def _jacobian(vf, obs):
    params = {k: p.detach() for k, p in vf.named_parameters()}
    J = jacrev(lambda p: functional_call(vf, p, (obs,)))(params)
    return torch.cat([J[k].reshape(obs.shape[0], -1) for k in params], 1)


def test_gauss_newton_product_is_jtj():
    """The fitter's own product is (JᵀJ/N + damping·I)/σ² (Eq. 34, damping scaled by 1/σ²),
    against an explicit Jacobian."""
    torch.manual_seed(1)
    vf = ValueFunction(3, hidden=(4,)).double()
    obs, _ = _data(1, 30)
    obs = obs.double()
    J = _jacobian(vf, obs)
    sigma2, damping = 0.7, 0.05
    fvp, v_old = gauss_newton_fvp(vf, obs, sigma2, damping)
    torch.testing.assert_close(v_old, vf(obs).detach())
    GN = (J.T @ J / 30 + damping * torch.eye(J.shape[1], dtype=torch.float64)) / sigma2
    for seed in range(3):
        v = torch.randn(J.shape[1], generator=torch.Generator().manual_seed(seed)).double()
        torch.testing.assert_close(fvp(v), GN @ v)


@pytest.mark.parametrize("scale", [1.0, 50.0, 1000.0])
def test_trust_region_fit_uses_most_of_epsilon_at_any_return_scale(scale):
    """One solve from φ_old: D(φ_old, φ_new) of Eq. (33), measured here from the predictions,
    is ≤ ε and uses most of it whether returns are O(1) or O(1000)."""
    torch.manual_seed(0)
    vf = ValueFunction(3, hidden=(16,))
    obs, y = _data()
    y = scale * y
    with torch.no_grad():
        v0 = vf(obs)
    sigma2 = float((v0 - y).pow(2).mean())
    eps = 0.05
    stats = ValueFitter(vf, method="trust_region", max_kl=eps, cg_iters=10).fit(obs, y)
    with torch.no_grad():
        d = float((vf(obs) - v0).pow(2).mean() / (2 * sigma2))  # Eq. (33), from scratch
    assert stats.vf_loss_after < stats.vf_loss_before
    assert d == pytest.approx(stats.vf_divergence, rel=1e-3)
    assert 0.6 * eps <= d <= eps * (1 + 1e-6)


def test_trust_region_fit_is_one_solve_from_phi_old():
    """vf_iters does not multiply the trust region: the divergence from φ_old stays ≤ ε."""
    torch.manual_seed(0)
    vf = ValueFunction(3, hidden=(16,))
    obs, y = _data()
    with torch.no_grad():
        v0 = vf(obs)
    sigma2 = float((v0 - y).pow(2).mean())
    ValueFitter(vf, method="trust_region", max_kl=0.05, iters=5).fit(obs, y)
    with torch.no_grad():
        d = float((vf(obs) - v0).pow(2).mean() / (2 * sigma2))
    assert d <= 0.05 * (1 + 1e-6)


def test_adam_fit_learns():
    torch.manual_seed(0)
    vf = ValueFunction(3, hidden=(32,))
    obs, y = _data()
    fitter = ValueFitter(vf, method="adam", iters=150, lr=3e-3, batch_size=50)
    fitter.fit(obs, y)
    with torch.no_grad():
        assert explained_variance(vf(obs), y) > 0.8


def test_explained_variance():
    y = torch.tensor([1.0, 2.0, 3.0])
    assert explained_variance(y, y) == 1.0
    assert explained_variance(torch.full((3,), 2.0), y) == pytest.approx(0.0)


def test_unknown_method():
    with pytest.raises(ValueError, match="trust_region or adam"):
        ValueFitter(ValueFunction(2), method="lbfgs")


def test_fit_is_deterministic():
    outs = []
    for _ in range(2):
        torch.manual_seed(0)
        vf = ValueFunction(3, hidden=(8,))
        obs, y = _data()
        ValueFitter(vf, method="adam", iters=2, seed=4).fit(obs, y)
        outs.append(flat_params(vf))
    assert torch.equal(*outs)


# Mutant: the fitter ignores its cg_iters (CG always runs the default 10 iterations).
@pytest.mark.parametrize("cg_iters", [1, 4])
def test_trust_region_fit_of_a_linear_v_is_the_closed_form_step(cg_iters):
    """V linear in φ: Eq. (33)'s divergence is exactly quadratic with Hessian
    A = (JᵀJ/N + d·I)/σ², J = [s, 1]. The step is β s_k on the boundary sᵀAs = 2ε, with s_k
    the k-iteration CG solution of A s = g (g = ∇ of −MSE): k = 1 is the gradient direction
    (Cauchy point), k = P = 4 is A⁻¹g."""
    torch.manual_seed(0)
    vf = ValueFunction(3, hidden=()).double()
    obs, y = _data(2, 100)
    obs = obs.double() * torch.tensor([1.0, 3.0, 0.3], dtype=torch.float64)  # ill-conditioned
    y = y.double()
    phi0 = flat_params(vf)
    with torch.no_grad():
        v0 = vf(obs)
    n, eps, d = obs.shape[0], 0.01, 1e-3
    sigma2 = float((v0 - y).pow(2).mean()) + 1e-8
    J = torch.cat([obs, torch.ones(n, 1, dtype=obs.dtype)], 1)  # params order: weight, bias
    A = (J.T @ J / n + d * torch.eye(4, dtype=obs.dtype)) / sigma2
    g = -2.0 / n * J.T @ (v0 - y)
    s = g * float(g @ g) / float(g @ A @ g) if cg_iters == 1 else torch.linalg.solve(A, g)
    expect = s * (2 * eps / float(s @ A @ s)) ** 0.5
    stats = ValueFitter(vf, method="trust_region", max_kl=eps, cg_iters=cg_iters, damping=d).fit(
        obs, y
    )
    torch.testing.assert_close(flat_params(vf) - phi0, expect, rtol=1e-7, atol=1e-12)
    exact_d = float(0.5 * expect @ (J.T @ J / n) @ expect / sigma2)
    assert stats.vf_divergence == pytest.approx(exact_d, rel=1e-9)
    other = torch.linalg.solve(A, g) if cg_iters == 1 else g
    cos = float(other @ expect) / float(other.norm() * expect.norm())
    assert cos < 0.99  # the two CG budgets give clearly different steps here


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("hidden", [(16, 8), (5,), ()])
@pytest.mark.parametrize(("n", "batch_size"), [(300, 64), (77, 10), (1, 5)])
def test_fused_adam_fit_equals_the_autograd_fit_bit_for_bit(dtype, hidden, n, batch_size):
    """The hand-written Eq. (32) gradient and the foreach Adam give the parameters that
    autograd with the per-parameter Adam gives, bit for bit, over epochs with a short last
    minibatch."""
    import copy

    from optexp.models.values import fused_mse_gradient

    torch.manual_seed(0)
    vf = ValueFunction(obs_dim=3, hidden=hidden).to(dtype)
    g = torch.Generator().manual_seed(1)
    obs, targets = torch.randn(n, 3, dtype=dtype, generator=g), torch.randn(n, generator=g)
    targets = (3.0 * targets).to(dtype)
    fast_vf, ref_vf = copy.deepcopy(vf), copy.deepcopy(vf)
    fast = ValueFitter(fast_vf, method="adam", iters=3, batch_size=batch_size, lr=1e-2, seed=4)
    assert fast._fused_gradient is not None
    fast.fit(obs, targets)
    # the textbook loop: autograd's graph, the per-tensor Adam, an index per minibatch
    opt = torch.optim.Adam(ref_vf.parameters(), lr=1e-2, foreach=False)
    order = torch.Generator().manual_seed(4)
    for _ in range(3):
        perm = torch.randperm(n, generator=order)
        for i in range(0, n, batch_size):
            idx = perm[i : i + batch_size]
            loss = (ref_vf(obs[idx]) - targets[idx]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    for a, b in zip(fast_vf.parameters(), ref_vf.parameters(), strict=True):
        assert torch.equal(a, b)
    # and the gradient alone, against autograd's
    fused_mse_gradient(fast_vf)(obs, targets)
    mine = [p.grad.clone() for p in fast_vf.parameters()]
    loss = (fast_vf(obs) - targets).pow(2).mean()
    for m, r in zip(mine, torch.autograd.grad(loss, list(fast_vf.parameters())), strict=True):
        assert torch.equal(m, r)


def test_fused_gradient_declines_other_networks():
    from optexp.models.values import fused_mse_gradient

    vf = ValueFunction(obs_dim=3, hidden=(4,))
    vf.net[1] = nn.ReLU()
    assert fused_mse_gradient(vf) is None
    frozen = ValueFunction(obs_dim=3, hidden=(4,))
    frozen.net[0].weight.requires_grad_(False)
    assert fused_mse_gradient(frozen) is None
