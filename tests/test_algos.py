"""The algorithm layer: estimators, Fisher products and step rules against closed forms."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from optexp.algos.base import REGISTRY, EpisodeStats, IterationStats, register
from optexp.algos.problem import PolicyGradientProblem
from optexp.algos.steps import FirstOrderRule, NaturalGradientRule, TrustRegionRule
from optexp.core.distributions import Categorical
from optexp.core.networks import flat_params, trainable
from optexp.core.optim.fisher import empirical_fvp, per_state_kl_curvature
from optexp.data import UpdateBatch
from optexp.models.policies import CategoricalPolicy, GaussianPolicy
from optexp.run.build import build_algorithm


def _linear_gaussian(obs_dim=3, act_dim=2, log_std=-0.5, seed=0):
    """π(a|s) = N(Ws + b, σ²) with a *frozen* log σ: the KL is exactly quadratic in θ."""
    torch.manual_seed(seed)
    pol = GaussianPolicy(obs_dim=obs_dim, act_dim=act_dim, hidden=(), log_std=log_std).double()
    with torch.no_grad():
        for p in pol.mean_net.parameters():
            p.copy_(0.5 * torch.randn_like(p))
    pol.log_std.requires_grad_(False)
    return pol


def _batch(pol, n=64, seed=1, **kw):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, pol.mean_net[0].in_features, generator=g, dtype=torch.float64)
    with torch.no_grad():
        a = pol(obs).sample(g)
    return UpdateBatch(obs=obs, actions=a, scores=torch.randn(n, generator=g).double(), **kw)


def _explicit_fisher(pol, obs):
    """A = (1/N) Σ_n J_nᵀ M J_n for the mean parameters of a linear Gaussian (M = 1/σ²)."""
    sigma2 = float(torch.exp(2 * pol.log_std[0]))
    X = torch.cat([obs, torch.ones(obs.shape[0], 1, dtype=obs.dtype)], 1)  # [N, d+1]
    d_act = pol.log_std.numel()
    # θ = (W [d_act, d] row-major, b [d_act]); ∂μ_i/∂W_ij = s_j, ∂μ_i/∂b_i = 1
    blocks = []
    for n in range(obs.shape[0]):
        Jw = torch.kron(torch.eye(d_act, dtype=obs.dtype), obs[n : n + 1])  # [d_act, d_act·d]
        Jb = torch.eye(d_act, dtype=obs.dtype)
        blocks.append(torch.cat([Jw, Jb], 1))
    J = torch.stack(blocks)  # [N, d_act, P]
    del X
    return torch.einsum("nip,niq->pq", J, J) / (obs.shape[0] * sigma2)


# --- estimators ---------------------------------------------------------------------------
def test_importance_surrogate_is_eq35_and_weights_reweight():
    pol = _linear_gaussian()
    b = _batch(pol)
    prob = PolicyGradientProblem(policy=pol, batch=b, normalize_scores=False)
    with torch.no_grad():
        for p in trainable(pol):
            p.add_(0.05)
        dist = pol(b.obs)
        ratio = torch.exp(dist.log_prob(b.actions) - prob.logp_old)
        assert float(prob.surrogate(dist)) == pytest.approx(float((ratio * b.scores).mean()))
        w = torch.rand(b.size, generator=torch.Generator().manual_seed(3)).double()
        bw = UpdateBatch(obs=b.obs, actions=b.actions, scores=b.scores, weights=w)
        pw = PolicyGradientProblem(policy=pol, batch=bw, normalize_scores=False)
        pw.logp_old = prob.logp_old
        expect = float((w * ratio * b.scores).sum() / w.sum())
        assert float(pw.surrogate(dist)) == pytest.approx(expect)


def test_exact_sum_gradient_is_softmax_closed_form():
    """L_n = Σ_a π_θ(a|s_n) Q̂(s_n, a): ∂L/∂logits_a = π_a (Q̂_a − Σ_b π_b Q̂_b) / N_states."""
    torch.manual_seed(0)
    n_states, K = 5, 3
    pol = CategoricalPolicy(obs_dim=2, n=K, hidden=()).double()
    with torch.no_grad():
        for p in pol.parameters():
            p.copy_(torch.randn_like(p))
    s = torch.randn(n_states, 2, dtype=torch.float64)
    obs = s.repeat_interleave(K, 0)
    actions = torch.arange(K).repeat(n_states)
    q = torch.randn(n_states * K, dtype=torch.float64)
    b = UpdateBatch(obs=obs, actions=actions, scores=q, group_size=K, estimator="exact_sum")
    prob = PolicyGradientProblem(policy=pol, batch=b, normalize_scores=False)
    g = prob.gradient()
    # closed form through the linear logits z = W s + c
    p = torch.softmax(pol(s).logits.detach(), -1)
    Q = q.view(n_states, K)
    dz = p * (Q - (p * Q).sum(1, keepdim=True)) / n_states  # [n_states, K]
    gW = dz.T @ s
    gc = dz.sum(0)
    torch.testing.assert_close(g, torch.cat([gW.reshape(-1), gc]))
    # and the value at θ_old is the mean over states of Σ_a π_a Q_a
    with torch.no_grad():
        assert float(prob.evaluate()[0]) == pytest.approx(float((p * Q).sum(1).mean()))


def test_self_normalized_gradient_is_centered_score_form():
    """At θ_old, ∇ Σ_k r_k Q̂_k / Σ_k r_k = (1/K) Σ_k ∇log π(a_k) (Q̂_k − Q̄) per state (sec. 3.5.2);
    adding a constant to Q̂ changes nothing."""
    pol = _linear_gaussian()
    K, n_states = 4, 6
    base = _batch(pol, n=n_states, seed=2)
    obs = base.obs.repeat_interleave(K, 0)
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        a = pol(obs).sample(g)
    q = torch.randn(n_states * K, generator=g).double()
    mk = lambda qq: UpdateBatch(
        obs=obs, actions=a, scores=qq, group_size=K, estimator="self_normalized"
    )
    prob = PolicyGradientProblem(policy=pol, batch=mk(q), normalize_scores=False)
    grad = prob.gradient()
    Q = q.view(n_states, K)
    centered = (Q - Q.mean(1, keepdim=True)).reshape(-1) / K / n_states
    logp = pol(obs).log_prob(a)
    params = trainable(pol)
    ref = torch.autograd.grad((logp * centered).sum(), params)
    torch.testing.assert_close(grad, torch.cat([r.reshape(-1) for r in ref]))
    shifted = PolicyGradientProblem(policy=pol, batch=mk(q + 100.0), normalize_scores=False)
    torch.testing.assert_close(shifted.gradient(), grad)


# --- Fisher products ----------------------------------------------------------------------
def test_empirical_fvp_is_mean_outer_product_of_score_gradients():
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=3, act_dim=2, hidden=(4,), log_std=-0.2).double()
    b = _batch(pol, n=9)
    params = trainable(pol)
    rows = []
    for n in range(b.size):
        lp = pol(b.obs[n : n + 1]).log_prob(b.actions[n : n + 1]).sum()
        rows.append(torch.cat([g.reshape(-1) for g in torch.autograd.grad(lp, params)]))
    G = torch.stack(rows)
    F = G.T @ G / b.size
    fvp = empirical_fvp(pol, b.obs, b.actions, damping=0.03)
    for seed in range(3):
        v = torch.randn(F.shape[0], generator=torch.Generator().manual_seed(seed)).double()
        torch.testing.assert_close(fvp(v), F @ v + 0.03 * v)


def test_empirical_fim_matches_analytic_in_expectation():
    """At one state, E_a[∇log π ∇log πᵀ] is the analytic Fisher: compare the empirical product
    over many sampled actions with the exact one, within 4 standard errors per entry."""
    pol = _linear_gaussian(obs_dim=2, act_dim=1)
    s = torch.tensor([[0.3, -1.2]], dtype=torch.float64)
    n = 20000
    obs = s.expand(n, 2)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        a = pol(obs).sample(g)
    F = _explicit_fisher(pol, s)
    params = trainable(pol)
    # per-sample score of the linear Gaussian: (a − μ)/σ² · (s, 1)
    sigma2 = float(torch.exp(2 * pol.log_std[0]))
    mu = pol(obs).mean.detach()
    score = ((a - mu) / sigma2) * torch.cat([obs, torch.ones(n, 1, dtype=obs.dtype)], 1)
    outer = torch.einsum("np,nq->npq", score, score)
    se = outer.std(0) / math.sqrt(n)
    v = torch.tensor([1.0, -0.5, 0.25], dtype=torch.float64)
    emp = empirical_fvp(pol, obs, a, damping=0.0)(v)
    exact = F @ v
    se_v = torch.sqrt((se**2) @ (v**2))
    assert ((emp - exact).abs() <= 4 * se_v + 1e-12).all(), (emp, exact, se_v)
    assert len(params) == 2  # log σ is frozen: not in the search


def test_per_state_curvature_is_each_states_kl_hessian():
    pol = _linear_gaussian()
    b = _batch(pol, n=7)
    quad = per_state_kl_curvature(pol, b.obs)
    v = torch.randn(flat_params(pol).numel(), generator=torch.Generator().manual_seed(0)).double()
    expect = torch.stack([v @ _explicit_fisher(pol, b.obs[n : n + 1]) @ v for n in range(7)])
    torch.testing.assert_close(quad(v), expect)


# --- step rules ---------------------------------------------------------------------------
@pytest.mark.parametrize("kl", ["mean", "max"])
def test_trust_region_full_step_lands_on_the_constraint_it_names(kl):
    """The linear-Gaussian KL is exactly quadratic: the first try of the line search lands on
    D = δ for the divergence asked for (mean KL, or the max over states), and the step is
    β A⁻¹g with the explicit Fisher."""
    pol = _linear_gaussian()
    b = _batch(pol, n=40)
    theta0 = flat_params(pol)
    log_std0 = pol.log_std.detach().clone()
    prob = PolicyGradientProblem(policy=pol, batch=b, kl=kl, damping=0.0, normalize_scores=False)
    g = prob.gradient()
    stats = TrustRegionRule(max_kl=0.01, cg_iters=50).step(prob)
    assert stats.step_accepted == 1.0 and stats.step_fraction == 1.0
    with torch.no_grad():
        klv = prob.dist_old.kl(pol(b.obs))
    measured = float(klv.mean()) if kl == "mean" else float(klv.max())
    assert measured == pytest.approx(0.01, rel=1e-6)
    if kl == "max":
        assert float(klv.mean()) < 0.01 * 0.9  # the max constraint is the tighter one
    A = _explicit_fisher(pol, b.obs)
    s = torch.linalg.solve(A, g)
    step = flat_params(pol) - theta0
    cos = float(step @ s / (step.norm() * s.norm()))
    if kl == "mean":
        assert cos == pytest.approx(1.0, abs=1e-8)
    else:  # Eq. (13): the best step under every state's constraint, not the mean direction
        assert cos < 0.999
        from scipy.optimize import minimize

        from optexp.core.optim.fisher import per_state_kl_matrices

        an = per_state_kl_matrices(pol, b.obs).numpy()
        gn = g.numpy()
        cons = [{"type": "ineq", "fun": lambda x, m=m: 0.01 - 0.5 * x @ m @ x} for m in an]
        ref = minimize(lambda x: -gn @ x, 1e-4 * gn, constraints=cons, method="SLSQP",
                       options={"ftol": 1e-14, "maxiter": 1000})  # fmt: skip
        assert ref.success
        np.testing.assert_allclose(step.numpy(), ref.x, rtol=1e-3, atol=1e-5)
        mean_step = s * math.sqrt(2 * 0.01 / float(max(s @ m @ s for m in torch.tensor(an))))
        assert float(g @ step) > float(g @ mean_step)  # the mean direction, scaled, gains less
    assert torch.equal(pol.log_std.detach(), log_std0)  # frozen parameters never move


def test_natural_step_is_fixed_multiple_of_inverse_fisher_gradient():
    pol = _linear_gaussian()
    b = _batch(pol, n=40)
    theta0 = flat_params(pol)
    prob = PolicyGradientProblem(policy=pol, batch=b, damping=0.0, normalize_scores=False)
    g = prob.gradient()
    stats = NaturalGradientRule(step_size=0.3, cg_iters=50).step(prob)
    expect = 0.3 * torch.linalg.solve(_explicit_fisher(pol, b.obs), g)
    torch.testing.assert_close(flat_params(pol) - theta0, expect, rtol=1e-7, atol=1e-10)
    assert stats.step_accepted == 1.0
    # no line search: nothing that reads as one (issue 23)
    assert math.isnan(stats.line_search_steps) and stats.step_fraction == 1.0


# Mutant: the natural-gradient rule ignores its cg_iters (always the default 10).
def test_natural_step_runs_the_cg_iterations_it_is_given():
    """One CG iteration from 0 is the Cauchy point (gᵀg / gᵀAg) g: with cg_iters = 1 the step
    is exactly step_size times that, not the (different) converged A⁻¹g."""
    pol = _linear_gaussian()
    b = _batch(pol, n=40)
    theta0 = flat_params(pol)
    prob = PolicyGradientProblem(policy=pol, batch=b, damping=0.0, normalize_scores=False)
    g = prob.gradient()
    A = _explicit_fisher(pol, b.obs)
    stats = NaturalGradientRule(step_size=0.3, cg_iters=1).step(prob)
    expect = 0.3 * float(g @ g) / float(g @ A @ g) * g
    torch.testing.assert_close(flat_params(pol) - theta0, expect, rtol=1e-9, atol=1e-12)
    assert stats.cg_iterations == 1.0
    full = 0.3 * torch.linalg.solve(A, g)
    assert float((expect - full).norm()) > 0.1 * float(full.norm())  # the test can tell


# Mutant: a zero gradient (CG runs no iteration) is reported as an accepted natural step.
def test_natural_step_with_zero_gradient_is_not_taken():
    pol = _linear_gaussian()
    b = _batch(pol, n=10)
    b = UpdateBatch(obs=b.obs, actions=b.actions, scores=torch.zeros(10, dtype=torch.float64))
    theta0 = flat_params(pol)
    prob = PolicyGradientProblem(policy=pol, batch=b, damping=0.1, normalize_scores=False)
    stats = NaturalGradientRule(step_size=0.3).step(prob)
    assert stats.step_accepted == 0.0 and stats.step_fraction == 0.0
    assert stats.cg_iterations == 0.0 and stats.expected_gain == 0.0
    assert torch.equal(flat_params(pol), theta0)


# Mutant: a natural step with a non-finite result keeps the broken parameters.
def test_natural_step_with_non_finite_result_restores_theta_exactly():
    from optexp.core.optim.trust_region import natural_step

    lin = nn.Linear(2, 1).double()
    theta0 = flat_params(lin).clone()
    calls = []

    def evaluate():
        calls.append(0)
        x = lin.weight.sum() + lin.bias.sum()
        # finite at θ_old, NaN after the step
        return (x if len(calls) == 1 else x * float("nan")), torch.zeros((), dtype=x.dtype)

    res = natural_step(lin, evaluate, torch.ones(3, dtype=torch.float64), lambda v: v, 0.5)
    assert not res.accepted and res.cg_iterations >= 1 and len(calls) == 2
    assert torch.equal(flat_params(lin), theta0)


def test_first_order_sgd_step_is_lr_times_policy_gradient():
    """Algorithm 2: θ ← θ + ε ĝ, ĝ = (1/N) Σ ∇log π(a_n|s_n) Â_n (the surrogate's gradient)."""
    pol = _linear_gaussian()
    b = _batch(pol, n=30)
    theta0 = flat_params(pol)
    logp = pol(b.obs).log_prob(b.actions)
    ghat = torch.autograd.grad((logp * b.scores).mean(), trainable(pol))
    ghat = torch.cat([x.reshape(-1) for x in ghat])
    prob = PolicyGradientProblem(policy=pol, batch=b, normalize_scores=False)
    FirstOrderRule(params=trainable(pol), optimizer="sgd", lr=0.1, steps=1).step(prob)
    torch.testing.assert_close(flat_params(pol) - theta0, 0.1 * ghat)


# Mutant: FirstOrderRule takes one gradient step whatever ``steps`` says.
@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
def test_first_order_rule_takes_its_number_of_steps(optimizer):
    """``steps = 3`` on one problem is the same as three ``steps = 1`` calls of one rule (the
    surrogate keeps π_old, the optimizer keeps its state), and differs from one step."""
    lr = 0.1 if optimizer == "sgd" else 0.01
    pol_a, pol_b = _linear_gaussian(), _linear_gaussian()
    b = _batch(pol_a, n=30)
    theta0 = flat_params(pol_a)
    prob_a = PolicyGradientProblem(policy=pol_a, batch=b, normalize_scores=False)
    prob_b = PolicyGradientProblem(policy=pol_b, batch=b, normalize_scores=False)
    stats = FirstOrderRule(params=trainable(pol_a), optimizer=optimizer, lr=lr, steps=3).step(
        prob_a
    )
    assert stats.line_search_steps == 3.0
    one = FirstOrderRule(params=trainable(pol_b), optimizer=optimizer, lr=lr, steps=1)
    one.step(prob_b)
    after_one = flat_params(pol_b)
    one.step(prob_b)
    one.step(prob_b)
    torch.testing.assert_close(flat_params(pol_a), flat_params(pol_b), rtol=1e-12, atol=1e-14)
    d1, d3 = after_one - theta0, flat_params(pol_a) - theta0
    assert float((d3 - d1).norm()) > 0.5 * float(d1.norm())
    if optimizer == "sgd":  # Algorithm 2 exactly: θ ← θ + ε ∇L(θ), no momentum
        pol_c = _linear_gaussian()
        prob_c = PolicyGradientProblem(policy=pol_c, batch=b, normalize_scores=False)
        for _ in range(3):
            g = torch.autograd.grad(prob_c.surrogate(pol_c(b.obs)), trainable(pol_c))
            with torch.no_grad():
                for p, gp in zip(trainable(pol_c), g, strict=True):
                    p.add_(lr * gp)
        torch.testing.assert_close(flat_params(pol_a), flat_params(pol_c), rtol=1e-12, atol=1e-14)


# Mutants: vpg / npg ignore the config's optimizer, step size, steps or CG iterations.
def test_vpg_and_npg_rules_follow_the_config():
    from optexp.config import make_config
    from optexp.run.build import build

    base = {"env": "cartpole", "num_envs": 1, "steps_per_iter": 100, "progress": False}
    c = build(make_config({**base, "algo": "vpg", "pg_optimizer": "sgd", "pg_lr": 0.07,
                           "pg_steps": 4}))  # fmt: skip
    rule = c.algo.rule
    assert isinstance(rule, FirstOrderRule) and type(rule.optimizer) is torch.optim.SGD
    assert rule.steps == 4 and rule.optimizer.param_groups[0]["lr"] == 0.07
    c.env.close()
    c = build(make_config({**base, "algo": "vpg", "pg_optimizer": "adam"}))
    assert type(c.algo.rule.optimizer) is torch.optim.Adam
    c.env.close()
    c = build(make_config({**base, "algo": "npg", "npg_step_size": 0.03, "cg_iters": 7}))
    rule = c.algo.rule
    assert isinstance(rule, NaturalGradientRule)
    assert rule.step_size == 0.03 and rule.cg_iters == 7
    c.env.close()


@pytest.mark.parametrize("rule", ["trust_region", "natural", "sgd", "adam"])
def test_expected_gain_is_g_dot_delta_theta_for_every_rule(rule):
    """``expected_gain`` is the linear model's gᵀΔθ (g = ∇L(θ_old)) whichever rule stepped, so
    the column means the same for trpo, npg and vpg; for one SGD step it is ε‖g‖²."""
    pol = _linear_gaussian()
    b = _batch(pol, n=40)
    theta0 = flat_params(pol)
    prob = PolicyGradientProblem(policy=pol, batch=b, normalize_scores=False)
    g = prob.gradient()
    step = {
        "trust_region": lambda: TrustRegionRule(max_kl=0.01),
        "natural": lambda: NaturalGradientRule(step_size=0.3),
        "sgd": lambda: FirstOrderRule(params=trainable(pol), optimizer="sgd", lr=0.1),
        "adam": lambda: FirstOrderRule(params=trainable(pol), optimizer="adam", lr=0.01, steps=3),
    }[rule]()
    stats = step.step(prob)
    delta = flat_params(pol) - theta0
    assert stats.step_accepted == 1.0 and float(delta.abs().max()) > 0
    assert stats.expected_gain == pytest.approx(float(g @ delta), rel=1e-9)
    if rule == "sgd":
        assert stats.expected_gain == pytest.approx(0.1 * float(g @ g), rel=1e-9)


def test_trpo_update_with_frozen_parameters_does_not_crash_any_fisher():
    """requires_grad=False parameters are left out of every Fisher product and the step."""
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=3, act_dim=2, hidden=(8,)).double()
    pol.mean_net[0].weight.requires_grad_(False)
    frozen = pol.mean_net[0].weight.detach().clone()
    b = _batch(pol, n=50)
    for fisher in ("analytic", "hessian", "empirical"):
        prob = PolicyGradientProblem(policy=pol, batch=b, fisher=fisher)
        stats = TrustRegionRule().step(prob)
        assert stats.step_accepted == 1.0, fisher
    assert torch.equal(pol.mean_net[0].weight.detach(), frozen)


def test_empirical_fisher_refuses_enumerated_actions():
    pol = CategoricalPolicy(obs_dim=2, n=3, hidden=()).double()
    obs = torch.randn(6, 2, dtype=torch.float64)
    b = UpdateBatch(
        obs=obs,
        actions=torch.arange(3).repeat(2),
        scores=torch.randn(6, dtype=torch.float64),
        group_size=3,
        estimator="exact_sum",
    )
    with pytest.raises(ValueError, match="empirical FIM needs actions sampled"):
        PolicyGradientProblem(policy=pol, batch=b, fisher="empirical")


def test_update_batch_rejects_inconsistent_shapes():
    with pytest.raises(ValueError, match="shapes disagree"):
        UpdateBatch(obs=torch.zeros(4, 2), actions=torch.zeros(3), scores=torch.zeros(4))
    with pytest.raises(ValueError, match="group_size 3 does not divide"):
        UpdateBatch(
            obs=torch.zeros(4, 2),
            actions=torch.zeros(4),
            scores=torch.zeros(4),
            group_size=3,
            estimator="self_normalized",
        )


# --- registry ------------------------------------------------------------------------------
def test_registry_names_are_the_issue_names():
    import optexp.algos  # noqa: F401

    assert {"trpo", "npg", "vpg", "cem", "cma"} <= set(REGISTRY)


def test_a_new_algorithm_trains_without_touching_the_trainer(tmp_path):
    """Registering a class is all it takes for ``--algo`` and the trainer to run it."""
    import optexp

    @register("test-random-search")
    class RandomSearch:
        def __init__(self, env):
            self.env = env
            self.policy = nn.Linear(1, 1)
            self.n = 0

        @classmethod
        def from_config(cls, cfg, env):
            return cls(env)

        def iteration(self):
            self.n += 1
            return IterationStats(
                env_steps=10, episodes=EpisodeStats.of([float(self.n)], [1]),
                time_sampling=0.01, time_policy=0.0,
            )  # fmt: skip

        def state_dict(self):
            return {"policy": self.policy.state_dict(), "n": self.n}

        def load_state_dict(self, s):
            self.n = s["n"]

    try:
        res = optexp.train(
            algo="test-random-search", iters=3, out=str(tmp_path / "r"), progress=False
        )
        assert [r["return_mean"] for r in res.rows] == [1.0, 2.0, 3.0]
        assert res.rows[-1]["env_steps"] == 30
    finally:
        del REGISTRY["test-random-search"]


@pytest.mark.parametrize("algo", ["cem", "cma", "trpo", "vpg"])
def test_shared_statistics_are_typed_and_keep_their_csv_columns(algo, tmp_path):
    """CEM and CMA-ES report PopulationStats, the gradient methods PolicyGradientCounters (not
    an untyped dict); the row flattens them under the progress.csv columns of before, so old
    files read and a resumed run writes the same numbers as an uninterrupted one."""
    import dataclasses

    import optexp
    from optexp.algos import PolicyGradientCounters, PopulationStats
    from optexp.config import make_config
    from optexp.envs.make import make_env
    from optexp.run.logger import columns_for

    small = {"steps_per_iter": 100, "num_envs": 2, "progress": False}
    if algo in ("cem", "cma"):
        small["population"] = 4
        del small["steps_per_iter"]  # population methods have no batch size
    cfg = make_config({"algo": algo, **small})
    built = build_algorithm(cfg, make_env(cfg.env, 2, seed=0))[0]
    columns = [c.name for c in columns_for(built)]
    stats = built.iteration()
    row = stats.row()
    assert stats.extra == {}
    part: PopulationStats | PolicyGradientCounters | None
    if algo in ("cem", "cma"):
        part, kind = stats.population, PopulationStats
        assert stats.counters is None and stats.policy is None
        assert row["population_best"] >= row["return_mean"] > 0
        assert math.isnan(row["elite_return_mean"]) == (algo == "cma")
    else:
        part, kind = stats.counters, PolicyGradientCounters
        assert stats.population is None
        assert row["rejected_steps_total"] == float(1 - stats.policy.step_accepted)
    assert isinstance(part, kind)
    for f in dataclasses.fields(kind):
        assert f.name in columns, f.name  # the record's fields are the run's CSV columns
        want = float(getattr(part, f.name))
        assert type(row[f.name]) is float
        assert row[f.name] == want or (math.isnan(want) and math.isnan(row[f.name]))
    full = optexp.train(algo=algo, out=str(tmp_path / "full"), iters=2, **small)
    optexp.train(algo=algo, out=str(tmp_path / "part"), iters=1, **small)
    resumed = optexp.train(resume=tmp_path / "part", iters=2, progress=False)
    keep = [
        k
        for k in ("population_best", "search_std_mean", "elite_return_mean", "rejected_steps_total")
        if k in columns
    ]
    assert len(keep) == (3 if algo in ("cem", "cma") else 1)
    for a, b in zip(full.rows, resumed.rows, strict=True):
        for k in keep:
            assert (math.isnan(a[k]) and math.isnan(b[k])) or a[k] == b[k], k
    header = (tmp_path / "part" / "progress.csv").read_text().splitlines()[0]
    assert header == ",".join(columns)


def test_extra_statistics_may_not_overwrite_a_typed_column():
    from optexp.algos import PopulationStats

    stats = IterationStats(
        env_steps=1,
        episodes=EpisodeStats(),
        time_sampling=0.0,
        time_policy=0.0,
        population=PopulationStats(population_best=1.0, search_std_mean=0.5),
        extra={"population_best": 2.0},
    )
    with pytest.raises(ValueError, match="population_best"):
        stats.row()


def test_episode_stats_empty_is_nan():
    e = EpisodeStats.of([], [])
    assert math.isnan(e.return_mean) and e.episodes == 0.0
    e = EpisodeStats.of([1.0, 3.0], [2, 4])
    assert (e.return_mean, e.return_std, e.episode_length_mean) == (2.0, 1.0, 3.0)
    assert np.isfinite(e.return_mean)


def test_categorical_sanity():
    c = Categorical(torch.zeros(2, 3))
    assert torch.allclose(c.entropy(), torch.full((2,), math.log(3)))
