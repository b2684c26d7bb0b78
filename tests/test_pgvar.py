"""The policy-gradient bias/variance meter on problems whose gradients are known in closed form."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from optexp.envs.base import StepResult
from optexp.envs.cartpole import ContinuousCartPole
from optexp.experiments.pgvar import measure_pg_bias_variance, plot_pgvar
from optexp.models.policies import GaussianPolicy

Z = 4.5  # tolerance in standard errors (fixed seeds; a false failure has probability ~1e-5)


class SumChain:
    """Episodes of H steps (H drawn at each reset from ``horizons``, independently of the actions),
    observation (1, t/D); the only reward, at the last step, is −(Σ_t a_t − c)².

    With a linear Gaussian policy μ_t = w0 + w1·t/D + b, σ = exp(r), and S = Σ_t μ_t, for a given
    H: η_H = −(S − c)² − Hσ², so ∂η_H/∂μ_t = −2(S − c) and ∂η_H/∂r = −2Hσ². V(s_t) depends on t
    only, which is independent of the actions, so it adds nothing to E[ĝ]; GAE with any V gives
    Â_t = (γλ)^(H−1−t) r_{H−1} + (terms with zero mean against ∇log π(a_t)), hence
    E[ĝ(γ, λ) | H] = Σ_t (γλ)^(H−1−t) ∇_θ μ_t ∂η_H/∂μ_t (the same weights on the σ part), and
    the meter's target averages these over H.
    """

    def __init__(self, num_envs, horizons, target, denominator=4, seed=0):
        self.num_envs, self.horizons, self.target, self.den = (
            num_envs,
            horizons,
            target,
            denominator,
        )
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.single_action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.rng = np.random.default_rng(seed)
        self.t = np.zeros(num_envs, np.int64)
        self.h = np.zeros(num_envs, np.int64)
        self.total = np.zeros(num_envs)

    def _obs(self) -> np.ndarray:
        return np.stack([np.ones(self.num_envs), self.t / self.den], 1).astype(np.float32)

    def _reset_rows(self, rows):
        self.t[rows], self.total[rows] = 0, 0.0
        self.h[rows] = self.rng.choice(self.horizons, size=int(rows.sum()))

    def reset(self, seed=None):
        self._reset_rows(np.ones(self.num_envs, bool))
        return self._obs()

    def step(self, actions):
        self.total += np.asarray(actions, np.float64).reshape(self.num_envs)
        self.t += 1
        final = self._obs()
        done = self.t == self.h
        rew = np.where(done, -((self.total - self.target) ** 2), 0.0)
        self._reset_rows(done)
        return StepResult(self._obs(), rew, done, np.zeros(self.num_envs, bool), final)

    def get_state(self):  # pragma: no cover - not used by the meter
        raise NotImplementedError

    def set_state(self, state):  # pragma: no cover
        raise NotImplementedError

    def close(self) -> None:
        pass


def _policy(w0=0.3, w1=-0.5, b=0.2, sigma=0.7):
    pi = GaussianPolicy(obs_dim=2, act_dim=1, hidden=())
    with torch.no_grad():
        pi.mean_net[0].weight.copy_(torch.tensor([[w0, w1]]))
        pi.mean_net[0].bias.fill_(b)
        pi.log_std.fill_(math.log(sigma))
    return pi


def _value(obs):  # a fixed, state-dependent V (adds variance, not bias)
    return 0.4 - 1.3 * obs[:, 1]


def _expected(horizons, gamma_lam, w0=0.3, w1=-0.5, b=0.2, sigma=0.7, target=1.0, den=4):
    """Closed-form E[ĝ] over (r, w0, w1, b), averaged over H, weights ω_t = (γλ)^(H−1−t)."""
    out = []
    for horizon in horizons:
        t = np.arange(horizon)
        S = float(np.sum(w0 + w1 * t / den + b))
        omega = gamma_lam ** (horizon - 1 - t)
        dmu = -2.0 * (S - target)
        out.append(  # policy.parameters() order: log_std, then the mean's weight and bias
            [
                -2.0 * sigma**2 * omega.sum(),
                dmu * omega.sum(),
                dmu * (omega * t / den).sum(),
                dmu * omega.sum(),
            ]
        )
    return np.mean(out, axis=0)


def test_bias_matches_closed_form_on_delayed_reward_chain():
    H = (2, 6)  # ragged: half the episodes end after 2 steps, half after 6
    gammas, lams = [1.0, 0.8], [1.0, 0.5, 0.0]
    sigma = 0.3  # small noise: the reference resolves a discount of 0.9 on the σ part
    res = measure_pg_bias_variance(
        policy=_policy(sigma=sigma),
        value_fn=_value,
        env=SumChain(100, H, 1.0),
        gammas=gammas,
        lams=lams,
        num_batches=60,
        reference_batches=400,
        seed=0,
    )
    exact = _expected(H, 1.0, sigma=sigma)  # ∇η
    assert np.all(np.abs(res.reference_grad - exact) <= Z * res.reference_se)
    assert abs(res.mean_episode_length - 4.0) < 0.15
    for i, g in enumerate(gammas):
        for j, lm in enumerate(lams):
            want = _expected(H, g * lm, sigma=sigma)
            assert np.all(np.abs(res.mean_grad[i, j] - want) <= Z * res.mean_grad_se[i, j]), (g, lm)
            # the reported bias is the closed-form bias, up to noise
            true_bias = np.linalg.norm(want - exact)
            assert abs(res.bias[i, j] - true_bias) <= Z * res.bias_noise[i, j], (g, lm)
    assert res.bias[0, 0] <= Z * res.bias_noise[0, 0]  # γ = λ = 1 is unbiased
    assert res.bias[1, 2] > Z * res.bias_noise[1, 2]  # λ = 0 is clearly biased


def test_variance_matches_closed_form_one_step():
    """H = 1: Â = r − V(s0), ĝ = (1/M) Σ_n ∇log π(a_n) Â_n; per-sample moments of a Gaussian."""
    mu, c, sigma, v, M = 0.5, 1.0, 0.7, 0.3, 50
    d, K, s2 = mu - c, (mu - c) ** 2 + v, sigma**2
    var_mu = (K * K + 12 * d * d * s2 + 15 * s2 * s2 + 6 * K * s2) / s2 - 4 * d * d
    var_r = 2 * K * K + 10 * (4 * d * d * s2 + 2 * K * s2) + 74 * s2 * s2
    res = measure_pg_bias_variance(
        policy=_policy(w0=0.25, w1=0.0, b=0.25, sigma=sigma),  # μ = w0 + b = 0.5
        value_fn=lambda obs: torch.full((obs.shape[0],), v),
        env=SumChain(M, (1,), c),
        gammas=[0.5, 1.0],
        lams=[0.0],
        num_batches=1000,
        reference_batches=2,
        seed=1,
    )
    want = (2 * var_mu + var_r) / M  # w0 and b carry the same score; w1's feature is 0 at t = 0
    np.testing.assert_allclose(res.variance, res.variance[0, 0])  # one step: γ, λ play no part
    assert abs(res.variance[0, 0] - want) <= Z * res.variance_se[0, 0]


def test_cartpole_runs_and_plots(tmp_path):
    torch.manual_seed(0)
    pi = GaussianPolicy(obs_dim=4, act_dim=1, hidden=(), log_std=0.0)
    res = measure_pg_bias_variance(
        policy=pi,
        value_fn=lambda obs: torch.zeros(obs.shape[0]),
        env=ContinuousCartPole(num_envs=5, max_steps=50),
        gammas=[0.9, 0.99],
        lams=[0.5, 1.0],
        num_batches=4,
        reference_batches=4,
        seed=0,
    )
    assert res.bias.shape == res.variance.shape == (2, 2)
    assert res.mean_grad.shape == (2, 2, 6)
    out = plot_pgvar(res, tmp_path / "pgvar.png")
    assert out.stat().st_size > 10_000


def test_bad_arguments_raise():
    kw = dict(policy=_policy(), value_fn=_value, env=SumChain(2, (2,), 1.0), lams=[1.0])
    with pytest.raises(ValueError, match=r"gammas must be .* in \[0, 1\], got \[1.2\]"):
        measure_pg_bias_variance(gammas=[1.2], **kw)
    with pytest.raises(ValueError, match="num_batches must be >= 2"):
        measure_pg_bias_variance(gammas=[1.0], num_batches=1, **kw)
    with pytest.raises(ValueError, match="ran past max_episode_steps=1"):
        measure_pg_bias_variance(gammas=[1.0], max_episode_steps=1, **kw)


def test_batch_gradient_equals_per_trajectory_sum():
    """One cart-pole batch of ragged episodes (terminations and time-limit cuts): the meter's ĝ
    is (1/M) Σ_n Σ_t ∇log π(a_nt|s_nt) Â_nt over each trajectory's own steps only, with Â the
    explicit sum Σ_l (γλ)^l δ_{t+l} (Eq. 26) bootstrapped from V(s_T) at a cut only."""
    from optexp.experiments.pgvar import _surrogate_gradients, _values, sample_episodes

    torch.manual_seed(3)
    pi = GaussianPolicy(obs_dim=4, act_dim=1, hidden=(), log_std=1.5)
    w = torch.tensor([0.5, -1.0, 2.0, 0.3])

    def vf(obs):
        return 3.0 + obs @ w

    env = ContinuousCartPole(num_envs=6, max_steps=40)
    env.reset(seed=5)
    traj = sample_episodes(env, pi, torch.Generator().manual_seed(0), 100)
    lengths = traj.alive.sum(0)
    assert len(set(lengths.tolist())) > 1 and traj.truncated.any() and traj.terminated.any()
    v, nv = _values(vf, traj.obs), _values(vf, traj.next_obs)
    from optexp.core.advantages import gae

    gamma, lam = 0.95, 0.8
    adv = gae(traj.rewards, v, nv, traj.terminated, traj.truncated, gamma, lam)
    got = _surrogate_gradients(pi, traj, [adv])[0]
    params = [p for p in pi.parameters()]
    want = torch.zeros(sum(p.numel() for p in params), dtype=torch.float64)
    M = traj.alive.shape[1]
    for n in range(M):
        L = int(lengths[n])
        last = L - 1
        boot = 0.0 if traj.terminated[last, n] else float(nv[last, n])
        r = traj.rewards[:L, n]
        vals = [float(v[t, n]) for t in range(L)] + [boot]
        for t in range(L):
            a_hat = sum(
                (gamma * lam) ** (k - t) * (float(r[k]) + gamma * vals[k + 1] - vals[k])
                for k in range(t, L)
            )
            logp = pi(traj.obs[t, n][None]).log_prob(traj.actions[t, n][None]).sum()
            g = torch.autograd.grad(logp, params)
            want += a_hat * torch.cat([x.reshape(-1) for x in g]).double() / M
    np.testing.assert_allclose(got, want.numpy(), rtol=1e-4, atol=1e-5)
    # next_obs is the state each step reached (the bootstrap state at a time-limit cut), not the
    # reset state: replay every step from the recorded state on a restored cart-pole
    one = ContinuousCartPole(num_envs=1, max_steps=10**6)
    for n in range(M):
        for t in range(int(lengths[n])):
            one.set_state(
                {
                    "state": traj.obs[t, n][None].double().numpy(),
                    "elapsed": [0],
                    "rngs": [np.random.default_rng(0).bit_generator.state],
                }
            )
            reached = one.step(traj.actions[t, n][None].numpy()).final_obs[0]
            np.testing.assert_allclose(traj.next_obs[t, n].numpy(), reached, atol=1e-5)
