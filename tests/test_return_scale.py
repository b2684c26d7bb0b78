"""Reward scaling by the running std of the discounted return (``normalize_rewards``).

Checked against brute force: every batch's rewards are the raw ones times one factor,
``1/sqrt(Var[d] + 1e-8)`` over every forward discounted sum ``d_t = γ d_{t-1} + r_t`` seen up to
the batch's end. The per-step factor this replaced multiplied a run's first rewards by ~1e4 on
Hopper-v5 with 8 environments (their first ``d`` are all ≈ 1, variance ≈ 0).
"""

import numpy as np
import pytest
import torch

from optexp.envs.make import make_env
from optexp.models.policies import make_policy
from optexp.sampling.return_scale import ReturnScale
from optexp.sampling.single_path import SinglePathSampler

pytest.importorskip("mujoco", reason="the mujoco extra is not installed")

GAMMA = 0.99


def _pair(n: int, seed: int = 0):
    raw = SinglePathSampler(env=make_env("Hopper-v5", n, seed=seed), seed=seed)
    scaled = SinglePathSampler(
        env=make_env("Hopper-v5", n, seed=seed), seed=seed, reward_scale_gamma=GAMMA
    )
    torch.manual_seed(0)
    policy = make_policy(raw.env.single_observation_space, raw.env.single_action_space)
    return raw, scaled, policy


def _brute_factor(batches) -> float:
    """1/sqrt(Var + eps) of every d_t over ``batches`` (raw, time-major, in order)."""
    n = batches[0].rewards.shape[1]
    d = np.zeros(n)
    seen = []
    for b in batches:
        done = (b.terminated | b.truncated).numpy()
        for t in range(b.rewards.shape[0]):
            d = GAMMA * d + b.rewards[t].numpy().astype(np.float64)
            seen.append(d.copy())
            d[done[t]] = 0.0
    return float(1.0 / np.sqrt(np.var(np.concatenate(seen)) + 1e-8))


def test_each_batch_is_scaled_by_one_factor_from_every_return_seen():
    raw, scaled, policy = _pair(8)
    raw_batches = []
    for _ in range(3):
        r = raw.collect(policy, 800)
        s = scaled.collect(policy, 800)
        raw_batches.append(r)
        want = r.rewards.double() * _brute_factor(raw_batches)
        torch.testing.assert_close(s.rewards.double(), want, rtol=2e-6, atol=0.0)
        assert s.episode_returns == r.episode_returns  # the logged returns stay raw
    assert sum(len(b.episode_returns) for b in raw_batches) > 8  # resets inside the batches


def test_the_first_rewards_of_a_run_are_not_amplified():
    """8 Hopper copies start alike: a per-step factor would scale the first step by ~1e4."""
    raw, scaled, policy = _pair(8)
    r, s = raw.collect(policy, 400), scaled.collect(policy, 400)
    ratio = s.rewards / r.rewards
    assert float(ratio.max() / ratio.min()) < 1 + 1e-5  # one factor for the whole batch
    assert 0.05 < float(ratio[0, 0]) < 20.0  # Var[d] over 50 steps, not over one


def test_return_scale_reports_the_raw_std_or_one_and_survives_a_state_round_trip():
    rs = ReturnScale(num_envs=2, gamma=0.5, scale_rewards=False)
    assert rs.return_scale is None  # nothing seen yet
    rs.step(np.array([1.0, 3.0]), np.array([False, True]))
    rs.step(np.array([1.0, 1.0]), np.array([False, False]))
    seen = np.array([1.0, 3.0, 1.5, 1.0])  # d: (1, 3), then (0.5·1 + 1, 0 + 1): env 1 reset
    assert rs.return_scale == pytest.approx(np.std(seen), rel=1e-12)
    copy = ReturnScale(num_envs=2, gamma=0.5, scale_rewards=True)
    copy.load_state_dict(rs.state_dict())
    assert copy.return_scale == 1.0  # the units of scaled rewards
    x = np.ones((1, 2), np.float32)
    np.testing.assert_allclose(copy.scale_batch(x), 1 / np.sqrt(np.var(seen) + 1e-8), rtol=1e-6)
    with pytest.raises(ValueError, match="γ"):
        ReturnScale(num_envs=2, gamma=None, scale_rewards=True)
