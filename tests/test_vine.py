"""Vine sampling (sec. 3.5.2): its gradient agrees with single path's, CRN shrinks Q̂ noise."""

import math

import numpy as np
import torch

from optexp.algos.problem import PolicyGradientProblem
from optexp.core.advantages import discounted_returns
from optexp.core.networks import flat_grad, trainable
from optexp.core.normalization import Identity
from optexp.envs.make import make_env
from optexp.models.policies import GaussianPolicy
from optexp.sampling.single_path import SinglePathSampler
from optexp.sampling.vine import VineSampler

GAMMA = 0.9
H = 150  # γ^H ≈ 1e-7: the branch rollouts see (almost) the whole discounted future


def _policy():
    torch.manual_seed(0)
    pol = GaussianPolicy(
        obs_dim=4, act_dim=1, hidden=(), log_std=0.5
    )  # balances for ≈ 100-step episodes
    with torch.no_grad():
        pol.mean_net[0].weight.copy_(torch.tensor([[0.5, 1.0, 3.0, 1.0]]))
    return pol


def _vine(seed, n_states=150, K=2, crn=True, trunk_len=300, envs=10):
    return VineSampler(
        env=make_env("cartpole", envs, seed=seed),
        branch_env=make_env("cartpole", 32, seed=seed + 1),
        normalizer=Identity(),
        n_states=n_states,
        actions_per_state=K,
        rollout_len=H,
        trunk_len=trunk_len,
        gamma=GAMMA,
        crn=crn,
        seed=seed,
    )


def _single_path_gradient(pol, seed, envs=10, T=400, drop=100, baseline=8.0):
    """(1/N) Σ ∇log π(a_t|s_t) (R_t − b) with R_t the discounted return and a constant b
    (unbiased; it only lowers the variance), leaving out the last ``drop`` steps of each
    environment, whose returns the batch cuts short. The states kept are those of the first
    T − drop steps, the vine's trunk length, so both see the same state distribution."""
    s = SinglePathSampler(
        env=make_env("cartpole", envs, seed=seed), normalizer=Identity(), seed=seed
    )
    b = s.collect(pol, envs * T)
    R = discounted_returns(b.rewards, torch.zeros_like(b.rewards), b.terminated, b.truncated, GAMMA)
    keep = slice(0, T - drop)
    logp = pol(b.flat(b.obs[keep])).log_prob(b.flat(b.actions[keep]))
    return flat_grad((logp * (R[keep].reshape(-1) - baseline)).mean(), trainable(pol))


def _vine_gradient(pol, seed, K=2):
    batch = _vine(seed, K=K).collect(pol).batch
    prob = PolicyGradientProblem(policy=pol, batch=batch, normalize_scores=False)
    return prob.gradient() * K / (K - 1)  # the self-normalized estimator's (K−1)/K


def test_vine_gradient_agrees_in_expectation_with_single_path():
    """Both estimate E_s E_a[∇log π(a|s) Q^γ(s, a)] over the same state distribution (states
    along π's trajectories); per component the means over 60 independent batches agree within
    4 combined standard errors. The comparison has power: without the K/(K−1) correction (a
    factor 2 at K = 2) some component is more than 4 standard errors off (about 6-7 at n = 60;
    at n = 20 the expected z is only ≈ 3-4, so the power check passed or failed by chance)."""
    pol = _policy()
    n = 60
    sp = torch.stack([_single_path_gradient(pol, 100 + i) for i in range(n)])
    vn = torch.stack([_vine_gradient(pol, 200 + i) for i in range(n)])
    m_sp, m_vn = sp.mean(0), vn.mean(0)
    se = torch.sqrt(sp.var(0) / n + vn.var(0) / n)
    z = (m_sp - m_vn) / se
    assert (z.abs() < 4).all(), (m_sp, m_vn, se)
    z_uncorrected = (m_sp - m_vn / 2) / torch.sqrt(sp.var(0) / n + vn.var(0) / (4 * n))
    assert (z_uncorrected.abs() > 4).any(), (m_sp, m_vn, se)


def test_common_random_numbers_shrink_the_variance_of_q_differences():
    """Var[Q̂(s, a_1) − Q̂(s, a_2)] over branch pairs from the same trunk states is smaller with
    common random numbers (same action noise for both branches) than with independent noise."""
    pol = _policy()

    def diff_var(crn):
        d = []
        for i in range(3):
            b = _vine(300 + i, n_states=300, K=2, crn=crn).collect(pol).batch
            q = b.scores.view(-1, 2)
            d.append((q[:, 0] - q[:, 1]).numpy())
        return float(np.var(np.concatenate(d)))

    with_crn, without = diff_var(True), diff_var(False)
    ratio = with_crn / without
    print(f"CRN variance ratio of Q̂ differences: {ratio:.3f}")
    assert ratio < 0.8, ratio


def test_vine_on_discrete_actions_enumerates_every_action():
    """CartPole-v1 has 2 actions: every rollout state gets both, and the exact sum is used."""
    env = make_env("CartPole-v1", 4, seed=0)
    branch = make_env("CartPole-v1", 8, seed=1)
    from optexp.models.policies import CategoricalPolicy

    torch.manual_seed(0)
    pol = CategoricalPolicy(obs_dim=4, n=2, hidden=())
    v = VineSampler(
        env=env, branch_env=branch, normalizer=Identity(), n_states=10, actions_per_state=4,
        rollout_len=20, trunk_len=50, gamma=0.99, seed=0,
    )  # fmt: skip
    s = v.collect(pol)
    assert s.batch.estimator == "exact_sum" and s.batch.group_size == 2
    np.testing.assert_array_equal(s.batch.actions.numpy(), np.tile([0, 1], 10))
    assert s.env_steps > 4 * 50
    q = s.batch.scores.view(-1, 2)
    assert (q > 0).all() and (q <= (1 - 0.99**20) / 0.01 + 1e-4).all()
    assert math.isfinite(float(q.sum()))


# Mutants: the Gaussian branch action uses log σ as σ; the categorical inverse CDF is reversed.
def test_act_with_noise_is_mean_plus_sigma_z_and_the_inverse_cdf():
    """Gaussian: exactly mean + σ·z. Categorical: u ↦ the a with F(a−1) ≤ u < F(a), so u on a
    stratified grid of 1000 points picks each action with frequency π(a) to within 1/1000."""
    from optexp.core.distributions import Categorical, DiagGaussian, FactoredCategorical
    from optexp.sampling.vine import act_with_noise

    g = torch.Generator().manual_seed(0)
    mean = torch.randn(5, 3, generator=g, dtype=torch.float64)
    log_std = torch.randn(5, 3, generator=g, dtype=torch.float64)
    z = np.random.default_rng(0).standard_normal((5, 3))
    a = act_with_noise(DiagGaussian(mean, log_std), z)
    np.testing.assert_allclose(a, mean.numpy() + log_std.exp().numpy() * z, rtol=1e-12)

    n = 1000
    u = (np.arange(n) + 0.5) / n
    logits = torch.tensor([0.3, -1.0, 1.2, 0.0], dtype=torch.float64)
    p = torch.softmax(logits, -1).numpy()
    a = act_with_noise(Categorical(logits.expand(n, 4)), u)
    assert a.dtype == np.int64
    np.testing.assert_allclose(np.bincount(a, minlength=4) / n, p, atol=1.0 / n)
    assert (np.diff(a) >= 0).all()  # monotone in u: the inverse CDF, not any map onto A
    # u just below 1 where the float CDF ends just below 1 too: still the last action
    last = torch.tensor([[0.0, 1.0, 2.0]], dtype=torch.float64)
    assert torch.softmax(last, -1).cumsum(-1)[0, -1] < np.nextafter(1.0, 0.0)
    assert act_with_noise(Categorical(last), np.array([np.nextafter(1.0, 0.0)]))[0] == 2
    # factored: each factor reads its own column of u
    fac = FactoredCategorical(torch.cat([logits, logits.flip(0)]).expand(n, 8), (4, 4))
    a = act_with_noise(fac, np.stack([u, u[::-1]], 1))
    np.testing.assert_allclose(np.bincount(a[:, 0], minlength=4) / n, p, atol=1.0 / n)
    np.testing.assert_allclose(np.bincount(a[:, 1], minlength=4) / n, p[::-1], atol=1.0 / n)


# Mutant: every branch step reuses the first step's noise (noise[0] instead of noise[t]).
def test_branch_q_replays_a_one_branch_reference_rollout():
    """Each Q̂(s_n, a_{n,k}) equals a rollout simulated on its own: restore s_n in a fresh
    copy, take a_{n,k}, then for t < H − 1 take mean + σ·z_t with z_t the state's t-th common
    noise draw, summing γ^t r_t. Pendulum's reward depends on every action, so a branch that
    followed other noise (or another state, or another discount) gives another Q̂. The noise
    is one standard-normal draw of shape [H − 1, m, 1, d] per round of m states."""
    Hs, K, gamma = 6, 2, 0.9
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=3, act_dim=1, hidden=(), log_std=0.0)
    v = VineSampler(
        env=make_env("Pendulum-v1", 2, seed=0), branch_env=make_env("Pendulum-v1", 6, seed=1),
        normalizer=Identity(), n_states=4, actions_per_state=K, rollout_len=Hs, trunk_len=10,
        gamma=gamma, seed=0,
    )  # fmt: skip
    states, raw, _, _ = v._trunk(pol)
    rng = np.random.default_rng()
    rng.bit_generator.state = v.rng.bit_generator.state
    a0, q, _, _ = v._branches(pol, states, raw)
    per_round = 6 // K  # rounds of 3 states, then 1 (the last round pads the branch env)
    noise = [rng.standard_normal((Hs - 1, min(per_round, 4 - s), 1, 1)) for s in (0, 3)]
    one = make_env("Pendulum-v1", 1, seed=5)
    ref = np.zeros(4 * K)
    for n in range(4):
        z = noise[n // per_round][:, n % per_round, 0]
        for k in range(K):
            one.set_env_state(0, states[n])
            a = a0[n * K + k][None]
            for t in range(Hs):
                res = one.step(a)
                ref[n * K + k] += gamma**t * res.rewards[0]
                if res.terminated[0] or res.truncated[0] or t == Hs - 1:
                    break
                with torch.inference_mode():
                    d = pol(torch.from_numpy(res.obs))
                    mean, log_std = d.params
                    a = (mean + torch.from_numpy(z[t]).float() * log_std.exp()).numpy()
    assert np.abs(q[0::2] - q[1::2]).min() > 1e-3  # the two first actions matter
    np.testing.assert_allclose(q, ref, rtol=1e-5, atol=1e-6)
