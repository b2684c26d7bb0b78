"""``bound_mean``: the Gaussian's mean kept inside the action box, c + h·tanh(net(s)).

On InvertedDoublePendulum-v5 a policy whose mean left the bounds (−3.4 against ±1, σ ≈ 0.1)
fell from some reset states and could not learn back: no draw lands inside the box
(docs/tuning.md). Every path that computes the mean must apply the same squashing.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch

import optexp
from optexp.agent import load
from optexp.core.optim.fisher import analytic_fvp, fused_analytic_fvp
from optexp.models.policies import GaussianPolicy, make_policy
from optexp.sampling.numpy_actor import NumpyActor

BOUNDS = [
    (np.array([-1.0, -1.0]), np.array([1.0, 1.0])),
    (np.array([0.0, -3.0]), np.array([2.0, 1.0])),
]


def _perturbed(bounds, scale=3.0):
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=3, act_dim=2, hidden=(8,), log_std=-0.5, mean_bounds=bounds)
    with torch.no_grad():
        for p in pol.mean_net.parameters():
            p.add_(scale * torch.randn_like(p))
    return pol


@pytest.mark.parametrize("bounds", BOUNDS)
def test_the_mean_is_c_plus_h_tanh_and_stays_inside(bounds):
    pol = _perturbed(bounds, scale=30.0)  # outputs far beyond ±1 before the squashing
    obs = torch.randn(256, 3) * 10
    with torch.no_grad():
        raw = pol.mean_net(obs).double()
        mean = pol(obs).mean.double()
    low, high = (torch.from_numpy(b) for b in bounds)
    expected = (high + low) / 2 + (high - low) / 2 * torch.tanh(raw)
    torch.testing.assert_close(mean, expected, rtol=1e-6, atol=1e-6)
    assert raw.abs().max() > 5  # the test reaches the saturated region
    assert (mean >= low).all() and (mean <= high).all()


@pytest.mark.parametrize("bounds", BOUNDS)
def test_the_numpy_actor_applies_the_same_bound(bounds):
    pol = _perturbed(bounds)
    actor = NumpyActor.from_policy(pol)
    assert actor is not None
    obs = np.random.default_rng(0).standard_normal((64, 3)).astype(np.float32) * 3
    noise = actor.noise(np.random.default_rng(1), (64,))
    a, logp = actor.act_with(obs, noise)
    with torch.no_grad():
        dist = pol(torch.from_numpy(obs))
        ref_a = dist.mean + torch.from_numpy(noise).float() * dist.log_std.exp()
        ref_logp = dist.log_prob(torch.from_numpy(a))
    np.testing.assert_allclose(a, ref_a.numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(logp, ref_logp.numpy(), rtol=1e-4, atol=1e-4)


def test_the_fisher_product_of_a_bounded_mean_is_the_explicit_one():
    """The fused (hand-written) product does not know the tanh: it declines, and autograd's
    product equals the explicit Hessian of the mean KL."""
    from tests.test_fisher import _explicit_kl_hessian

    torch.set_default_dtype(torch.float64)
    try:
        pol = _perturbed(BOUNDS[1]).double()
        obs = torch.randn(7, 3)
        assert fused_analytic_fvp(pol, obs) is None
        H = _explicit_kl_hessian(pol, obs)
        fvp = analytic_fvp(pol, obs, damping=0.05)
        v = torch.randn(H.shape[0], generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(fvp(v), H @ v + 0.05 * v, rtol=1e-7, atol=1e-9)
    finally:
        torch.set_default_dtype(torch.float32)


def test_an_unbounded_action_space_is_refused():
    obs = gym.spaces.Box(-1.0, 1.0, (3,))
    act = gym.spaces.Box(-np.inf, np.inf, (2,))
    with pytest.raises(ValueError, match="bound_mean needs a bounded action space"):
        make_policy(obs, act, (4,), bound_mean=True)


def test_a_run_acts_inside_the_bounds_and_resumes(tmp_path):
    kw = {"progress": False, "num_envs": 4, "steps_per_iter": 800, "bound_mean": True}
    optexp.train(out=str(tmp_path / "r"), iters=2, **kw)
    agent = load(tmp_path / "r")
    assert agent.net.policy.bounded
    x = torch.randn(64, agent.observation_space.shape[0]) * 5
    with torch.no_grad():
        m = agent.net.policy(agent.net.normalized(x)).mean
    low = torch.as_tensor(agent.action_space.low)
    high = torch.as_tensor(agent.action_space.high)
    assert (m >= low).all() and (m <= high).all()
