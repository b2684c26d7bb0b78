"""The trust-region step: β = sqrt(2δ/sᵀAs), the KL-checked line search, restore on failure."""

import math

import pytest
import torch
from torch import nn

from optexp.algos.trpo import TRPO
from optexp.networks import flat_params, set_flat_params
from optexp.optim.fisher import kl_hessian_fvp
from optexp.optim.trust_region import trust_region_step
from optexp.policies import CategoricalPolicy, GaussianPolicy


class Vec(nn.Module):
    def __init__(self, n):
        super().__init__()
        self.x = nn.Parameter(torch.zeros(n, dtype=torch.float64))


def test_full_step_lands_on_quadratic_boundary():
    """Linear objective gᵀx, quadratic divergence ½xᵀAx: the first try is exactly on D = δ and
    equals β A⁻¹g."""
    g = torch.Generator().manual_seed(0)
    Q = torch.randn(5, 5, generator=g, dtype=torch.float64)
    A = Q @ Q.T + torch.eye(5, dtype=torch.float64)
    b = torch.randn(5, generator=g, dtype=torch.float64)
    m = Vec(5)
    res = trust_region_step(
        m, lambda: (b @ m.x, 0.5 * m.x @ A @ m.x), b, lambda v: A @ v, 0.02, cg_iters=20
    )
    s = torch.linalg.solve(A, b)
    beta = math.sqrt(2 * 0.02 / float(s @ A @ s))
    assert res.accepted and res.line_search_steps == 1 and res.step_fraction == 1.0
    torch.testing.assert_close(m.x.detach(), beta * s, rtol=1e-6, atol=1e-9)
    assert res.divergence == pytest.approx(0.02, rel=1e-6)


def test_line_search_shrinks_until_divergence_satisfied():
    """A divergence 8× steeper than its quadratic model forces backtracking; the accepted
    step satisfies D ≤ δ."""
    A = torch.eye(3, dtype=torch.float64)
    b = torch.ones(3, dtype=torch.float64)
    m = Vec(3)
    res = trust_region_step(
        m,
        lambda: (b @ m.x, 4.0 * m.x @ m.x),
        b,
        lambda v: A @ v,
        0.01,
        backtrack_ratio=0.8,
        max_backtracks=15,
    )
    assert res.accepted and res.line_search_steps > 1
    assert res.divergence <= 0.01
    assert 4.0 * float(m.x.detach() @ m.x.detach()) <= 0.01


def test_failed_search_restores_parameters_exactly():
    m = Vec(4)
    with torch.no_grad():
        m.x.copy_(torch.tensor([0.1, -0.2, 0.3, 0.4], dtype=torch.float64))
    before = flat_params(m).clone()
    b = torch.ones(4, dtype=torch.float64)
    # the objective never improves along the step: the search must give up and restore θ_old
    res = trust_region_step(
        m, lambda: (-(m.x - before).pow(2).sum(), 0.0 * m.x.sum()), b, lambda v: v, 0.01
    )
    assert not res.accepted
    assert torch.equal(flat_params(m), before)


@pytest.mark.parametrize(
    "make,act",
    [
        (lambda: GaussianPolicy(4, 2, (16,)), lambda n, g: torch.randn(n, 2, generator=g)),
        (
            lambda: CategoricalPolicy(4, 3, (16,)),
            lambda n, g: torch.randint(0, 3, (n,), generator=g),
        ),
    ],
)
def test_trpo_step_respects_kl_and_improves_surrogate(make, act):
    torch.manual_seed(0)
    policy = make()
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(512, 4, generator=g)
    actions = act(512, g)
    adv = torch.randn(512, generator=g)
    with torch.no_grad():
        old = policy(obs)
    algo = TRPO(policy, max_kl=0.01, fvp_subsample=0.2, normalize_advantages=False)
    stats = algo.update(obs, actions, adv)
    assert stats["step_accepted"] == 1.0
    with torch.no_grad():
        kl = float(old.kl(policy(obs)).mean())
    assert kl <= 0.01
    assert kl == pytest.approx(stats["kl"])
    assert stats["surrogate_gain"] > 0
    # the natural step uses a good part of the trust region
    assert kl > 0.001


def test_trpo_update_is_deterministic():
    results = []
    for _ in range(2):
        torch.manual_seed(0)
        policy = GaussianPolicy(4, 2, (8,))
        g = torch.Generator().manual_seed(1)
        obs, a, adv = (
            torch.randn(256, 4, generator=g),
            torch.randn(256, 2, generator=g),
            torch.randn(256, generator=g),
        )
        TRPO(policy, seed=3).update(obs, a, adv)
        results.append(flat_params(policy))
    assert torch.equal(results[0], results[1])


def test_set_flat_params_rejects_wrong_size():
    with pytest.raises(ValueError, match="entries"):
        set_flat_params(Vec(3), torch.zeros(4, dtype=torch.float64))


def test_hessian_fvp_positive_definite_with_damping():
    policy = GaussianPolicy(3, 1, (4,))
    fvp = kl_hessian_fvp(policy, torch.randn(20, 3), damping=0.1)
    v = torch.randn(flat_params(policy).numel())
    assert float(v @ fvp(v)) > 0
