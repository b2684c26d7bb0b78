"""Both Fisher-vector products against the explicit Hessian of the mean KL on small networks."""

import pytest
import torch
from torch.autograd.functional import hessian
from torch.func import functional_call

from optexp.core.networks import flat_params
from optexp.core.optim.fisher import analytic_fvp, kl_hessian_fvp, subsample_indices
from optexp.models.policies import CategoricalPolicy, FactoredCategoricalPolicy, GaussianPolicy


def _explicit_kl_hessian(policy, obs):
    names = [n for n, _ in policy.named_parameters()]
    shapes = [p.shape for _, p in policy.named_parameters()]
    theta0 = flat_params(policy)
    with torch.no_grad():
        old = policy(obs)

    def kl(theta):
        d, i = {}, 0
        for n, s in zip(names, shapes, strict=True):
            k = int(torch.tensor(s).prod()) if len(s) else 1
            d[n] = theta[i : i + k].view(s)
            i += k
        return old.kl(functional_call(policy, d, (obs,))).mean()

    return hessian(kl, theta0)


@pytest.mark.parametrize(
    "make",
    [
        lambda: GaussianPolicy(obs_dim=3, act_dim=2, hidden=(5,), log_std=-0.3),
        lambda: CategoricalPolicy(obs_dim=3, n=4, hidden=(5,)),
        lambda: FactoredCategoricalPolicy(obs_dim=3, sizes=(3, 3, 2), hidden=(4,)),
    ],
)
@pytest.mark.parametrize("kind", ["analytic", "hessian"])
def test_fvp_equals_explicit_hessian(make, kind):
    torch.manual_seed(0)
    torch.set_default_dtype(torch.float64)
    try:
        policy = make()
        # perturb the small output init so the Jacobian is not degenerate
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(0.3 * torch.randn_like(p))
        obs = torch.randn(7, 3)
        H = _explicit_kl_hessian(policy, obs)
        fvp = (analytic_fvp if kind == "analytic" else kl_hessian_fvp)(policy, obs, damping=0.05)
        for seed in range(3):
            v = torch.randn(H.shape[0], generator=torch.Generator().manual_seed(seed))
            torch.testing.assert_close(fvp(v), H @ v + 0.05 * v, rtol=1e-7, atol=1e-9)
    finally:
        torch.set_default_dtype(torch.float32)


def test_subsample_fraction():
    g = torch.Generator().manual_seed(0)
    idx = subsample_indices(1000, 0.1, g)
    assert idx is not None and idx.numel() == 100 and idx.unique().numel() == 100
    assert subsample_indices(1000, 1.0, g) is None
    assert subsample_indices(3, 0.01, g).numel() == 1
    with pytest.raises(ValueError, match="fvp_subsample"):
        subsample_indices(10, 0.0, g)


@pytest.mark.parametrize(
    "make",
    [
        lambda: GaussianPolicy(obs_dim=3, act_dim=2, hidden=(5, 4), log_std=-0.3),
        lambda: GaussianPolicy(obs_dim=3, act_dim=2, hidden=(), log_std=0.2),
        lambda: CategoricalPolicy(obs_dim=3, n=4, hidden=(5,)),
    ],
)
def test_fused_fvp_is_taken_and_equals_autograd(make):
    """The layer-by-layer Eq. (21) product equals autograd's double-vjp construction."""
    torch.manual_seed(1)
    torch.set_default_dtype(torch.float64)
    try:
        from optexp.core.optim.fisher import fused_analytic_fvp

        policy = make()
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(0.3 * torch.randn_like(p))
        obs = torch.randn(9, 3)
        fused = fused_analytic_fvp(policy, obs, damping=0.05)
        assert fused is not None
        ref = analytic_fvp(policy, obs, damping=0.05, fused=False)
        for seed in range(3):
            v = torch.randn(
                sum(p.numel() for p in policy.parameters()),
                generator=torch.Generator().manual_seed(seed),
            )
            torch.testing.assert_close(fused(v), ref(v), rtol=1e-12, atol=1e-14)
        if hasattr(policy, "log_std"):  # a frozen log σ is left out of v and of the product
            policy.log_std.requires_grad_(False)
            fz = fused_analytic_fvp(policy, obs, damping=0.05)
            assert fz is not None
            v = torch.randn(sum(p.numel() for p in policy.parameters() if p.requires_grad))
            torch.testing.assert_close(fz(v), analytic_fvp(policy, obs, 0.05, fused=False)(v))
    finally:
        torch.set_default_dtype(torch.float32)


def test_fused_fvp_declines_other_networks():
    from torch import nn

    from optexp.core.optim.fisher import fused_analytic_fvp

    policy = GaussianPolicy(obs_dim=3, act_dim=2, hidden=(5,))
    policy.mean_net[1] = nn.ReLU()
    assert fused_analytic_fvp(policy, torch.randn(4, 3)) is None
    assert (
        fused_analytic_fvp(FactoredCategoricalPolicy(obs_dim=3, sizes=(2, 2)), torch.randn(4, 3))
        is None
    )


def test_fused_fvp_results_are_not_overwritten_by_later_calls():
    """The product writes Jᵀw into one buffer kept between calls: each returned A v must be
    its own tensor (CG keeps A p across iterations)."""
    from optexp.core.optim.fisher import fused_analytic_fvp

    torch.manual_seed(2)
    policy = GaussianPolicy(obs_dim=3, act_dim=2, hidden=(5, 4), log_std=-0.3)
    fvp = fused_analytic_fvp(policy, torch.randn(6, 3), damping=0.05)
    assert fvp is not None
    n = sum(p.numel() for p in policy.parameters())
    v1, v2 = torch.randn(n), torch.randn(n)
    first = fvp(v1)
    kept = first.clone()
    fvp(v2)
    assert torch.equal(first, kept)
    assert torch.equal(fvp(v1), kept)
