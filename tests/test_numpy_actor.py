"""The numpy acting path agrees with the PyTorch policy it copies."""

import numpy as np
import torch

from optexp.models.policies import CategoricalPolicy, FactoredCategoricalPolicy, GaussianPolicy
from optexp.sampling.numpy_actor import NumpyActor


def _perturb(policy):
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.5 * torch.randn_like(p))
    return policy


def test_gaussian_log_probs_and_moments():
    torch.manual_seed(0)
    policy = _perturb(GaussianPolicy(obs_dim=5, act_dim=2, hidden=(16, 16), log_std=-0.5))
    actor = NumpyActor.from_policy(policy)
    obs = np.random.default_rng(0).standard_normal((4, 5)).astype(np.float32)
    a, logp = actor.act(obs, np.random.default_rng(1))
    with torch.no_grad():
        dist = policy(torch.from_numpy(obs))
        ref = dist.log_prob(torch.from_numpy(a))
    np.testing.assert_allclose(logp, ref.numpy(), rtol=1e-4, atol=1e-4)
    # many draws at one state: the sample mean is within 4 standard errors of the mean
    rep = np.repeat(obs[:1], 20000, 0)
    a, _ = actor.act(rep, np.random.default_rng(2))
    std = np.exp(policy.log_std.detach().numpy())
    se = std / np.sqrt(20000)
    assert (np.abs(a.mean(0) - dist.mean[0].numpy()) < 4 * se).all()


def test_categorical_log_probs_and_frequencies():
    torch.manual_seed(0)
    policy = _perturb(CategoricalPolicy(obs_dim=3, n=4, hidden=(8,)))
    actor = NumpyActor.from_policy(policy)
    obs = np.random.default_rng(0).standard_normal((1, 3)).astype(np.float32)
    rep = np.repeat(obs, 40000, 0)
    a, logp = actor.act(rep, np.random.default_rng(3))
    with torch.no_grad():
        dist = policy(torch.from_numpy(obs))
        probs = torch.softmax(dist.logits, -1)[0].numpy()
        ref = policy(torch.from_numpy(rep[:50])).log_prob(torch.from_numpy(a[:50]))
    np.testing.assert_allclose(logp[:50], ref.numpy(), rtol=1e-4, atol=1e-5)
    freq = np.bincount(a, minlength=4) / a.size
    se = np.sqrt(probs * (1 - probs) / a.size)
    assert (np.abs(freq - probs) < 4 * se).all(), (freq, probs)


def test_unsupported_policy_falls_back():
    assert (
        NumpyActor.from_policy(FactoredCategoricalPolicy(obs_dim=3, sizes=(3, 2), hidden=(4,)))
        is None
    )
