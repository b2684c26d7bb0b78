"""The TRPO update reuses what it has already computed, and the reused values are the ones a
fresh computation gives, bit for bit: the forward pass at θ_old serves π_old, g and L(θ_old); the
line search's accepted pass serves the logged KL and entropy."""

from __future__ import annotations

import math

import pytest
import torch

from optexp.algos.problem import PolicyGradientProblem
from optexp.algos.steps import NaturalGradientRule, TrustRegionRule
from optexp.core.networks import flat_grad
from optexp.data import UpdateBatch
from optexp.models.policies import GaussianPolicy


def _setup(n: int = 64, hidden=(8, 8)):
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=4, act_dim=2, hidden=hidden, log_std=-0.5)
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(n, 4, generator=g)
    with torch.no_grad():
        act = pol(obs).sample(g)
    return pol, UpdateBatch(obs=obs, actions=act, scores=torch.randn(n, generator=g))


def _count_full_passes(pol: GaussianPolicy, n: int) -> list[int]:
    calls: list[int] = []
    pol.register_forward_hook(lambda m, inp, out: calls.append(int(inp[0].shape[0] == n)))
    return calls


def test_gradient_and_objective_old_equal_fresh_passes():
    pol, b = _setup()
    prob = PolicyGradientProblem(policy=pol, batch=b, fvp_subsample=0.25)
    g = prob.gradient()
    fresh = flat_grad(prob.surrogate(pol(b.obs)), prob.params)
    assert torch.equal(g, fresh)
    with torch.no_grad():
        assert prob.objective_old == float(prob.evaluate()[0])


@pytest.mark.parametrize("rule", [TrustRegionRule(max_kl=0.01), NaturalGradientRule()])
def test_step_makes_one_full_pass_per_line_search_try_plus_one(rule):
    pol, b = _setup()
    calls = _count_full_passes(pol, b.size)
    prob = PolicyGradientProblem(policy=pol, batch=b, fvp_subsample=0.25)
    stats = rule.step(prob)
    assert stats.step_accepted == 1.0
    # θ_old (π_old, g, L(θ_old)) + one per candidate step; the logged KL and entropy reuse
    # the accepted candidate's pass
    # npg has no line search (line_search_steps NaN): its one fixed step is one candidate
    tries = 1 if math.isnan(stats.line_search_steps) else int(stats.line_search_steps)
    assert sum(calls) == 1 + tries
    with torch.no_grad():
        new = pol(b.obs)
        kl = prob.dist_old.kl(new)
        assert stats.kl == float(kl.mean()) and stats.kl_max == float(kl.max())
        assert stats.entropy == float(new.entropy().mean())


def test_rejected_step_logs_statistics_at_theta_old():
    pol, b = _setup()
    prob = PolicyGradientProblem(policy=pol, batch=b)
    stats = TrustRegionRule(max_kl=1e-30, max_backtracks=1).step(prob)
    assert stats.step_accepted == 0.0 and stats.kl == 0.0
    with torch.no_grad():
        assert stats.entropy == float(pol(b.obs).entropy().mean())
