"""Tests added by mutation testing of the algorithm layer: each one fails on a plausible
mutant of the code that the older tests let through (see the comment above each test)."""

import copy
import math
from typing import Any

import numpy as np
import pytest
import torch

from optexp.algos.cem import CrossEntropyMethod
from optexp.algos.population import PopulationEvaluator
from optexp.algos.problem import PolicyGradientProblem, standardize
from optexp.algos.steps import TrustRegionRule
from optexp.config import make_config
from optexp.core.advantages import gae
from optexp.core.networks import flat_params, trainable
from optexp.core.normalization import Identity, RunningNormalizer
from optexp.core.optim.conjugate_gradient import conjugate_gradient
from optexp.core.optim.fisher import analytic_fvp, empirical_fvp, subsample_indices
from optexp.core.optim.trust_region import trust_region_step
from optexp.data import UpdateBatch
from optexp.envs.make import make_env
from optexp.models.policies import CategoricalPolicy, GaussianPolicy
from optexp.run.build import build
from optexp.sampling.vine import VineSampler


def _gaussian(seed=0, hidden=(), log_std=-0.5, obs_dim=3, act_dim=2):
    torch.manual_seed(seed)
    pol = GaussianPolicy(obs_dim=obs_dim, act_dim=act_dim, hidden=hidden, log_std=log_std).double()
    with torch.no_grad():
        for p in pol.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return pol


def _batch(pol, n=40, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, pol.mean_net[0].in_features, generator=g, dtype=torch.float64)
    with torch.no_grad():
        a = pol(obs).sample(g)
    return UpdateBatch(obs=obs, actions=a, scores=torch.randn(n, generator=g).double())


# --- problem.py ---------------------------------------------------------------------------
# Mutant: the self-normalized ratio divides by π_old instead of the behaviour q.
def test_self_normalized_ratio_uses_the_behavior_distribution_q():
    """Uniform q over a large discrete space (sec. 3.5.2): r_k = π_θ(a_k)/q, so at θ_old the
    gradient is Σ_k w_k ∇log π(a_k) (Q̂_k − Σ_j w_j Q̂_j) per state with w_k = π(a_k)/Σ_j π(a_j)
    (q cancels); dividing by π_old instead would give w_k = 1/K."""
    torch.manual_seed(0)
    n_states, K, n_act = 5, 4, 30
    pol = CategoricalPolicy(obs_dim=2, n=n_act, hidden=()).double()
    with torch.no_grad():
        for p in pol.parameters():
            p.copy_(1.5 * torch.randn_like(p))
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(n_states, 2, generator=g, dtype=torch.float64).repeat_interleave(K, 0)
    actions = torch.randint(n_act, (n_states * K,), generator=g)
    q = torch.randn(n_states * K, generator=g, dtype=torch.float64)
    logq = torch.full((n_states * K,), -math.log(n_act), dtype=torch.float64)
    b = UpdateBatch(
        obs=obs, actions=actions, scores=q, behavior_log_prob=logq, group_size=K,
        estimator="self_normalized",
    )  # fmt: skip
    prob = PolicyGradientProblem(policy=pol, batch=b, normalize_scores=False)
    grad = prob.gradient()
    logp = pol(obs).log_prob(actions)
    with torch.no_grad():
        w = torch.exp(logp).view(n_states, K)
        w = w / w.sum(1, keepdim=True)
        Q = q.view(n_states, K)
        coef = (w * (Q - (w * Q).sum(1, keepdim=True))).reshape(-1) / n_states
    ref = torch.autograd.grad((logp * coef).sum(), trainable(pol))
    torch.testing.assert_close(grad, torch.cat([r.reshape(-1) for r in ref]))


# Mutant: D ignores ``kl="max"`` (always the mean).
def test_divergence_is_the_mean_or_the_max_over_states():
    pol = _gaussian(hidden=(4,))
    b = _batch(pol)
    other = copy.deepcopy(pol)
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.1)
        dist = other(b.obs)
    for kind in ("mean", "max"):
        prob = PolicyGradientProblem(policy=pol, batch=b, kl=kind)
        with torch.no_grad():
            klv = prob.dist_old.kl(dist)
        assert float(klv.max()) > 1.5 * float(klv.mean())  # the two differ here
        expect = klv.mean() if kind == "mean" else klv.max()
        with torch.no_grad():
            assert float(prob.divergence(dist)) == float(expect)


# Mutant: standardize drops the centering (only divides by the std).
def test_normalized_scores_are_centered_and_scaled():
    x = torch.tensor([1.0, 2.0, 4.0, 9.0], dtype=torch.float64)
    z = standardize(x)
    torch.testing.assert_close(z, (x - 4.0) / x.std())
    pol = _gaussian()
    b = _batch(pol)
    b = UpdateBatch(obs=b.obs, actions=b.actions, scores=b.scores + 5.0)
    prob = PolicyGradientProblem(policy=pol, batch=b)
    assert abs(float(prob.scores.mean())) < 1e-12
    assert float(prob.scores.std()) == pytest.approx(1.0, rel=1e-6)


# Mutant: the Fisher product ignores ``fvp_subsample`` (uses every state).
@pytest.mark.parametrize("fisher", ["analytic", "empirical"])
def test_fisher_product_uses_the_subsample_of_states(fisher):
    pol = _gaussian(hidden=(4,))
    b = _batch(pol, n=50)
    prob = PolicyGradientProblem(
        policy=pol, batch=b, fisher=fisher, damping=0.02, fvp_subsample=0.2,
        generator=torch.Generator().manual_seed(7),
    )  # fmt: skip
    fvp = prob.fisher_product()
    idx = subsample_indices(50, 0.2, torch.Generator().manual_seed(7))
    assert idx is not None and idx.numel() == 10
    ref = (
        analytic_fvp(pol, b.obs[idx], 0.02)
        if fisher == "analytic"
        else empirical_fvp(pol, b.obs[idx], b.actions[idx], 0.02)
    )
    v = torch.randn(flat_params(pol).numel(), generator=torch.Generator().manual_seed(0)).double()
    torch.testing.assert_close(fvp(v), ref(v))


# --- steps.py -----------------------------------------------------------------------------
# Mutant: the logged KL is KL(π_new ‖ π_old) instead of KL(π_old ‖ π_new).
def test_logged_kl_is_kl_old_to_new():
    """With a trainable log σ the KL is asymmetric; the statistics report D̄_KL(π_old ‖ π_new)
    (Eq. 14's direction) and its maximum over states, in closed form for diagonal Gaussians."""
    pol = _gaussian(hidden=(4,))
    b = _batch(pol, n=60)
    with torch.no_grad():
        d0 = pol(b.obs)
        m0, ls0 = (t.clone() for t in d0.params)
    prob = PolicyGradientProblem(policy=pol, batch=b, damping=0.0)
    stats = TrustRegionRule(max_kl=0.05).step(prob)
    assert stats.step_accepted == 1.0
    with torch.no_grad():
        m1, ls1 = (t.clone() for t in pol(b.obs).params)

    def kl(ma, la, mb, lb):  # KL(N(ma, e^2la) ‖ N(mb, e^2lb)), summed over action dims
        return (lb - la + (torch.exp(2 * la) + (ma - mb) ** 2) / (2 * torch.exp(2 * lb)) - 0.5).sum(
            -1
        )

    fwd = kl(m0, ls0.expand_as(m0), m1, ls1.expand_as(m1))
    rev = kl(m1, ls1.expand_as(m1), m0, ls0.expand_as(m0))
    assert abs(float(fwd.mean() - rev.mean())) > 1e-3 * float(fwd.mean())  # asymmetric here
    assert stats.kl == pytest.approx(float(fwd.mean()), rel=1e-9)
    assert stats.kl_max == pytest.approx(float(fwd.max()), rel=1e-9)


# Bug found by the test above: π_old's log σ was the policy's parameter itself, so the
# in-place step moved π_old too, and D̄_KL (line search and logs) ignored changes of log σ.
def test_old_distribution_does_not_move_with_the_parameters():
    """Moving only log σ in place: D(θ_old, θ) is the closed-form KL of the σ change,
    Σ_d [Δ + ½ e^{−2Δ} − ½] with Δ = log σ_new − log σ_old (the means are unchanged)."""
    pol = _gaussian(hidden=(4,))
    b = _batch(pol)
    prob = PolicyGradientProblem(policy=pol, batch=b)
    delta = torch.tensor([0.2, -0.1], dtype=torch.float64)
    with torch.no_grad():
        pol.log_std.add_(delta)
        d = float(prob.divergence(pol(b.obs)))
    expect = float((delta + 0.5 * torch.exp(-2 * delta) - 0.5).sum())
    assert d == pytest.approx(expect, rel=1e-12)


# --- policy_gradient.py -------------------------------------------------------------------
# Mutant: the value targets are Â instead of the TD(λ) returns V̂ = V_φi + Â.
def test_value_targets_are_td_lambda_returns():
    cfg = make_config({"steps_per_iter": 1000, "num_envs": 2, "progress": False})
    c = build(cfg)
    algo = c.algo
    seen: dict[str, Any] = {}
    collect, fit = algo.source.sampler.collect, algo.fitter.fit

    def spy_collect(policy, n):
        seen["batch"] = collect(policy, n)
        return seen["batch"]

    def spy_fit(obs, targets):
        seen["targets"] = targets.clone()
        return fit(obs, targets)

    algo.source.sampler.collect = spy_collect
    algo.fitter.fit = spy_fit
    vf_before = copy.deepcopy(algo.vf)
    algo.iteration()
    b = seen["batch"]
    with torch.no_grad():
        T, N = b.rewards.shape
        v = vf_before(b.flat(b.obs)).view(T, N)
        nv = vf_before(b.flat(b.next_obs)).view(T, N)
    adv = gae(b.rewards, v, nv, b.terminated, b.truncated, cfg.gamma, cfg.lam)
    torch.testing.assert_close(seen["targets"], (adv + v).reshape(-1), rtol=0, atol=0)
    c.env.close()


# --- population.py ------------------------------------------------------------------------
# Mutants: rewards after an episode's end still counted; the normalizer updated while the
# population is being evaluated (not frozen).
def test_population_returns_stop_at_episode_end_and_normalizer_is_frozen():
    """The cart-pole pays 1 per step: each candidate's return is its episode length (which
    differ across random candidates), and the steps taken are their sum. The normalizer sees
    every observation acted on, but only after the whole population has run."""
    env = make_env("cartpole", 4, seed=0)
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=4, act_dim=1, hidden=())
    norm = RunningNormalizer(4)
    norm.update(np.random.default_rng(0).normal(size=(10, 4)))
    ev = PopulationEvaluator(env=env, policy=pol, normalizer=norm)
    states: list[tuple[float, np.ndarray]] = []
    call = norm.__call__

    class Spy:
        def __call__(self, x):
            states.append((norm.count, norm.mean.copy()))
            return call(x)

        def __getattr__(self, k):
            return getattr(norm, k)

    ev.normalizer = Spy()
    thetas = np.random.default_rng(1).normal(scale=2.0, size=(7, ev.dim))
    count0 = norm.count
    returns, lengths, steps = ev.evaluate(thetas, np.random.default_rng(2))
    np.testing.assert_array_equal(returns, lengths.astype(float))
    assert len(set(lengths.tolist())) > 2  # episodes of different lengths: the mask matters
    assert steps == int(lengths.sum())
    assert all(c == count0 and np.array_equal(m, states[0][1]) for c, m in states)
    assert norm.count == count0 + steps


# --- cem.py / cma_es.py -------------------------------------------------------------------
def _population_algo(cls, **kw):
    env = make_env("cartpole", 2, seed=0)
    torch.manual_seed(0)
    pol = GaussianPolicy(
        obs_dim=4, act_dim=1, hidden=()
    )  # 5 searched parameters (W, b); log σ is not searched
    return cls(env=env, policy=pol, normalizer=Identity(), seed=0, **kw)


# Mutants: the elite set is the lowest returns; the [SL06] extra variance is dropped, or
# never decays.
def test_cem_refits_to_the_top_returns_plus_decaying_extra_variance():
    """Algorithm 1: μ, σ² are the mean and variance of the top ⌈p·n⌉ candidates, plus
    Z_t = Z_0·max(1 − t/T, 0) ([SL06]); checked exactly at t = 0, T/2 and T."""
    cem = _population_algo(
        CrossEntropyMethod, population=10, elite_frac=0.3, extra_var=0.4, extra_decay_iters=4
    )
    assert cem.n_elite == 3
    rng = np.random.default_rng(0)
    for t, z in [(0, 0.4), (2, 0.2), (4, 0.0), (9, 0.0)]:
        cem.iter = t
        thetas = rng.normal(size=(10, cem.evaluator.dim))
        returns = rng.permutation(10).astype(float)
        top = thetas[np.argsort(returns)[-3:]]
        cem.learn(thetas, returns)
        np.testing.assert_allclose(cem.mean(), top.mean(0), rtol=1e-6, atol=1e-7)  # float32 θ
        np.testing.assert_allclose(cem.std**2, top.var(0) + z, rtol=1e-12)


# Mutants: CMA-ES told +R (so it minimizes the return); numpy's global random state not
# restored after ``ask``.
def test_cma_maximizes_the_return_and_keeps_numpy_global_state():
    """On R(θ) = −‖θ − θ*‖² the mean approaches θ* (it would run away if CMA minimized R);
    proposing and learning leave numpy's global random state as they found it."""
    from optexp.algos.cma_es import CMAES

    cma = _population_algo(CMAES, population=8, sigma0=0.5, cma_seed=3)
    target = np.full(cma.evaluator.dim, 1.0)
    d0 = np.linalg.norm(cma.mean() - target)
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    for _ in range(25):
        thetas = cma.propose()
        cma.learn(thetas, -((thetas - target) ** 2).sum(1))
    assert np.array_equal(np.random.get_state()[1], before)
    assert np.linalg.norm(cma.mean() - target) < 0.2 * d0


# Mutant: CEM samples θ_i with σ² where Algorithm 1 has σ (N(μ, diag(σ²))).
def test_cem_proposals_are_drawn_from_n_mu_sigma_squared():
    """4000 candidates: per component the sample mean is within 4 standard errors of μ and
    the sample std within 4 standard errors (σ/√(2n)) of σ, for σ from 0.3 to 3."""
    n = 4000
    cem = _population_algo(CrossEntropyMethod, population=n)
    std = np.array([0.3, 0.7, 1.5, 2.0, 3.0])
    assert std.size == cem.evaluator.dim
    cem.std = std.copy()
    mu = cem.mean()
    thetas = cem.propose()
    assert thetas.shape == (n, 5)
    assert (np.abs(thetas.mean(0) - mu) < 4 * std / np.sqrt(n)).all()
    assert (np.abs(thetas.std(0) - std) < 4 * std / np.sqrt(2 * n)).all(), thetas.std(0)


# Mutant: the elite set has ⌊p·n⌋ members instead of ⌈p·n⌉ (the top p%, at least one).
def test_cem_elite_count_rounds_up():
    for frac, n, k in [(0.25, 10, 3), (0.2, 10, 2), (0.01, 10, 1), (1.0, 7, 7), (0.34, 3, 2)]:
        assert _population_algo(CrossEntropyMethod, population=n, elite_frac=frac).n_elite == k


# Mutant: CEM ignores the config's [SL06] schedule (or another of its options).
def test_cem_and_cma_options_follow_the_config():
    from optexp.algos.cma_es import CMAES

    base = {"env": "cartpole", "num_envs": 2, "progress": False}
    cem_opts = {"population": 12, "elite_frac": 0.4, "dfo_init_std": 0.6, "cem_extra_var": 0.3}
    cfg = make_config({**base, "algo": "cem", **cem_opts, "cem_extra_decay_iters": 7})
    c = build(cfg)
    cem = c.algo
    assert isinstance(cem, CrossEntropyMethod) and cem.population == 12 and cem.n_elite == 5
    assert cem.extra_var == 0.3 and cem.extra_decay_iters == 7
    np.testing.assert_array_equal(cem.std, np.full(cem.evaluator.dim, 0.6))
    cem.iter = 2
    assert cem.extra_noise() == pytest.approx(0.3 * (1 - 2 / 7), rel=1e-15)
    c.env.close()
    c = build(make_config({**base, "algo": "cma", "population": 6, "dfo_init_std": 0.7}))
    assert isinstance(c.algo, CMAES) and c.algo.sigma0 == 0.7 and c.algo.es.popsize == 6
    c.env.close()


# Mutant: the policy is set to the best candidate instead of the CMA-ES distribution mean.
def test_cma_policy_holds_the_recombined_mean():
    """After one generation the mean is m + Σ_{i≤μ} w_i (x_{i:λ} − m) ([HO96]/Hansen's
    tutorial, c_m = 1), x_{i:λ} the candidates by decreasing return, w the positive weights."""
    from optexp.algos.cma_es import CMAES

    cma = _population_algo(CMAES, population=8, sigma0=0.5, cma_seed=3)
    m0 = cma.mean()
    thetas = cma.propose()
    returns = -((thetas - 1.0) ** 2).sum(1)
    cma.learn(thetas, returns)
    w = np.asarray(cma.es.sp.weights)
    w = w[w > 0]
    best = thetas[np.argsort(-returns)[: w.size]]
    expect = m0 + (w[:, None] * (best - m0)).sum(0)
    np.testing.assert_allclose(cma.mean(), expect, rtol=1e-6, atol=1e-7)  # float32 θ
    assert np.abs(expect - best[0]).max() > 1e-2  # not the best candidate


# --- vine.py and the environments' state restore ------------------------------------------
def _balancing_policy():
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=4, act_dim=1, hidden=(), log_std=0.5)
    with torch.no_grad():
        pol.mean_net[0].weight.copy_(torch.tensor([[0.5, 1.0, 3.0, 1.0]]))
    return pol


# Mutants: Q̂ undiscounted; rewards after a branch's end still counted; truncation not ending
# a branch; the time-limit counter not restored in the branch environment.
def test_vine_q_is_the_discounted_sum_up_to_the_time_limit():
    """Cart-pole pays 1 per step, so a branch from a state at step e of a 20-step episode has
    Q̂ = Σ_{t<L} γ^t with L = min(H, 20 − e) unless the pole falls first (then L is smaller).
    With H = 8 and states drawn from 40 trunk steps, many branches meet the time limit."""
    H, gamma, max_steps = 8, 0.9, 20
    sampler = VineSampler(
        env=make_env("cartpole", 4, seed=0, max_steps=max_steps),
        branch_env=make_env("cartpole", 8, seed=1, max_steps=max_steps),
        normalizer=Identity(), n_states=60, actions_per_state=2, rollout_len=H,
        trunk_len=40, gamma=gamma, seed=0,
    )  # fmt: skip
    pol = _balancing_policy()
    states, raw, _, _ = sampler._trunk(pol)
    _, q, _, _ = sampler._branches(pol, states, raw)
    length = np.array([min(H, max_steps - s["elapsed"]) for s in states]).repeat(2)
    bound = (1 - gamma**length) / (1 - gamma)
    assert (length < H).mean() > 0.3  # the time limit binds for many branches
    assert (q <= bound + 1e-9).all()
    full = np.isclose(q, bound, rtol=0, atol=1e-9)
    assert full.mean() > 0.9, full.mean()  # the balancing policy rarely drops the pole
    # the rest ended early by termination: Q̂ is a partial geometric sum
    partial = (1 - gamma ** np.arange(1, H + 1)) / (1 - gamma)
    assert all(np.isclose(partial, x).any() for x in q[~full])


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "cartpole"])
def test_restored_state_keeps_time_limit_and_reset_rng(env_id):
    """A state saved 3 steps before the time limit and restored into another copy truncates on
    the same step, and (Gymnasium envs) the reset that follows draws the same initial state:
    the time-limit counter and the environment's RNG travel with the state."""
    kw = {"max_steps": 10} if env_id == "cartpole" else {}
    limit = 10 if env_id == "cartpole" else 200
    env = make_env(env_id, 2, seed=3, **kw)
    space = env.single_action_space
    rng = np.random.default_rng(0)
    act = lambda: np.zeros((2, *space.shape), dtype=space.dtype)
    for _ in range(limit - 3):
        env.step(act())
    saved = env.get_env_state(1)
    other = make_env(env_id, 2, seed=99, **kw)
    other.set_env_state(0, saved)
    trunc_a, trunc_b, obs_a, obs_b = [], [], [], []
    for _ in range(6):
        a = rng.uniform(space.low, space.high, size=(1, *space.shape)).astype(space.dtype)
        r1 = env.step(np.concatenate([a, a]))
        r2 = other.step(np.concatenate([a, a]))
        trunc_a.append(bool(r1.truncated[1]))
        trunc_b.append(bool(r2.truncated[0]))
        obs_a.append(r1.obs[1])
        obs_b.append(r2.obs[0])
    assert trunc_a == trunc_b and trunc_a[2], (trunc_a, trunc_b)
    if env_id != "cartpole":  # the custom cart-pole shares one reset RNG across copies
        np.testing.assert_array_equal(np.stack(obs_a), np.stack(obs_b))
    env.close()
    other.close()


# --- conjugate_gradient.py / trust_region.py ----------------------------------------------
# Mutant: only pᵀAp < 0 counts as non-positive (pᵀAp = 0 then divides by zero).
def test_cg_stops_on_zero_curvature():
    A = torch.diag(torch.tensor([1.0, -1.0], dtype=torch.float64))
    res = conjugate_gradient(lambda v: A @ v, torch.tensor([1.0, 1.0], dtype=torch.float64))
    assert res.nonpositive_curvature and res.iterations == 0
    assert torch.equal(res.x, torch.zeros(2, dtype=torch.float64))


# Mutant: the line search accepts a step that does not improve L (improvement ≥ 0).
def test_trust_region_rejects_a_step_that_does_not_improve():
    """A flat objective: no candidate improves, so θ stays exactly θ_old."""

    class Vec(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.x = torch.nn.Parameter(torch.tensor([0.3, -0.1], dtype=torch.float64))

    m = Vec()
    before = flat_params(m).clone()
    res = trust_region_step(
        m, lambda: (0.0 * m.x.sum(), 0.5 * (m.x - before).pow(2).sum()),
        torch.ones(2, dtype=torch.float64), lambda v: v, 0.01,
    )  # fmt: skip
    assert not res.accepted and res.line_search_steps == 10
    assert torch.equal(flat_params(m), before)


# Mutant: the branches' observations also update the normalizer.
def test_vine_normalizer_sees_only_the_trunk():
    """The branches restart from saved states and would over-weight them: the normalizer's
    count is the initial reset plus the trunk's steps, nothing from the branches."""
    norm = RunningNormalizer(4)
    sampler = VineSampler(
        env=make_env("cartpole", 3, seed=0), branch_env=make_env("cartpole", 4, seed=1),
        normalizer=norm, n_states=6, actions_per_state=2, rollout_len=5, trunk_len=10,
        gamma=0.9, seed=0,
    )  # fmt: skip
    assert norm.count == 3
    s = sampler.collect(_balancing_policy())
    assert s.env_steps > 3 * 10  # the branches did step
    assert norm.count == 3 + 3 * 10
