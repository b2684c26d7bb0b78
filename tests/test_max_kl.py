"""The exact max-KL step of Eq. (13): the dual solver against a certificate and an independent
solver, the per-state matrices against autograd, and the step on a real batch."""

import math
import warnings

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from optexp.algos.problem import MAX_KL_EXACT_PARAMS, PolicyGradientProblem
from optexp.algos.steps import TrustRegionRule
from optexp.core.networks import trainable
from optexp.core.optim.fisher import per_state_kl_curvature, per_state_kl_matrices
from optexp.core.optim.max_kl import max_kl_direction
from optexp.data import UpdateBatch
from optexp.models.policies import GaussianPolicy


def _psd(n, p, rank, seed):
    g = torch.Generator().manual_seed(seed)
    b = torch.randn(n, p, rank, generator=g, dtype=torch.float64)
    scale = torch.exp(2 * torch.randn(n, 1, 1, generator=g, dtype=torch.float64))
    return scale * b @ b.transpose(1, 2), torch.randn(p, generator=g, dtype=torch.float64)


def _primal_gain(a, g, x, delta, damping):
    """β gᵀx with β scaling x onto the tightest per-state constraint ½ sᵀ(A_n + dI)s = δ."""
    q = torch.einsum("p,npq,q->n", x, a, x) + damping * (x @ x)
    beta = math.sqrt(2 * delta / float(q.max()))
    return beta * float(g @ x), beta * x


def _dual_bound(a, g, w, delta, damping):
    """Weak duality: for any w on the simplex, sqrt(2δ gᵀ(Σ w_n A_n + dI)⁻¹ g) ≥ the optimum."""
    m = torch.einsum("n,npq->pq", w, a) + damping * torch.eye(a.shape[1], dtype=a.dtype)
    return math.sqrt(2 * delta * float(g @ torch.linalg.solve(m, g)))


@pytest.mark.parametrize("seed", range(4))
def test_direction_is_optimal_within_its_certificate(seed):
    a, g = _psd(n=40, p=4, rank=1, seed=seed)  # rank-1 per state, like a 1-D Gaussian's mean
    delta, d = 0.01, 1e-3
    sol = max_kl_direction(a, g, damping=d, tol=1e-4)
    gain, s = _primal_gain(a, g, sol.direction, delta, d)
    bound = _dual_bound(a, g, sol.weights, delta, d)
    assert sol.weights.min() >= 0 and float(sol.weights.sum()) == pytest.approx(1.0, abs=1e-12)
    q = 0.5 * (torch.einsum("p,npq,q->n", s, a, s) + d * (s @ s))
    assert float(q.max()) <= delta * (1 + 1e-12)  # feasible at every state
    assert gain >= (1 - 1e-4) * bound  # within 0.01% of the optimum (weak duality)
    assert sol.optimality == pytest.approx(gain / bound, rel=1e-9)
    # the mean-KL direction (uniform weights, the solver's start) is clearly worse here
    mean_x = torch.linalg.solve(a.mean(0) + d * torch.eye(4, dtype=a.dtype), g)
    assert _primal_gain(a, g, mean_x, delta, d)[0] < 0.95 * gain


def test_agrees_with_an_independent_solver():
    a, g = _psd(n=12, p=3, rank=2, seed=7)
    delta, d = 0.05, 1e-3
    sol = max_kl_direction(a, g, damping=d, tol=1e-6)
    gain, s = _primal_gain(a, g, sol.direction, delta, d)
    an, gn = a.numpy(), g.numpy()
    cons = [
        {"type": "ineq", "fun": lambda s, m=m: delta - 0.5 * (s @ m @ s + d * s @ s)} for m in an
    ]
    ref = minimize(lambda s: -gn @ s, np.zeros(3) + 1e-3, constraints=cons, method="SLSQP",
                   options={"ftol": 1e-12, "maxiter": 500})  # fmt: skip
    assert ref.success
    assert gain == pytest.approx(-ref.fun, rel=1e-5)
    np.testing.assert_allclose(s.numpy(), ref.x, rtol=1e-3, atol=1e-6)


def test_equal_states_give_the_mean_direction():
    a, g = _psd(n=1, p=5, rank=5, seed=3)
    sol = max_kl_direction(a.expand(9, 5, 5), g, damping=0.0)
    assert sol.optimality == pytest.approx(1.0, abs=1e-4)
    x = torch.linalg.solve(a[0], g)
    np.testing.assert_allclose(sol.direction / sol.direction.norm(), x / x.norm(), atol=1e-6)


def test_a_zero_gradient_or_mismatched_shapes_are_refused():
    a, _ = _psd(n=3, p=2, rank=2, seed=0)
    with pytest.raises(ValueError, match="gradient is zero"):
        max_kl_direction(a, torch.zeros(2, dtype=torch.float64), damping=0.0)
    with pytest.raises(ValueError, match="do not fit"):
        max_kl_direction(a, torch.zeros(3, dtype=torch.float64), damping=0.0)


def _linear_policy(seed=0):
    torch.manual_seed(seed)
    pol = GaussianPolicy(obs_dim=4, act_dim=1, hidden=(), log_std=-0.5).double()
    with torch.no_grad():
        for p in pol.mean_net.parameters():
            p.copy_(0.3 * torch.randn_like(p))
    return pol


def _batch(pol, n=300, seed=1):
    g = torch.Generator().manual_seed(seed)
    # heavy-tailed states: a few far-out states dominate the max KL
    obs = torch.randn(n, 4, generator=g, dtype=torch.float64) * torch.exp(
        torch.randn(n, 1, generator=g, dtype=torch.float64)
    )
    with torch.no_grad():
        act = pol(obs).sample(g)
    return UpdateBatch(obs=obs, actions=act, scores=torch.randn(n, generator=g).double())


def test_per_state_matrices_match_autograd_hessians():
    pol = _linear_policy()
    obs = _batch(pol, n=5).obs
    a = per_state_kl_matrices(pol, obs)
    params = trainable(pol)
    assert a.shape == (5, 6, 6)  # W (4) + b (1) + log σ (1)
    quad = per_state_kl_curvature(pol, obs)
    v = torch.randn(6, dtype=torch.float64)
    np.testing.assert_allclose(torch.einsum("p,npq,q->n", v, a, v), quad(v), rtol=1e-10)
    old = pol(obs).detach()
    names = [n for n, p in pol.named_parameters() if p.requires_grad]
    shapes = [p.shape for p in params]
    flat0 = torch.cat([p.detach().reshape(-1) for p in params])

    def unflat(theta):
        out, i = {}, 0
        for name, shape in zip(names, shapes, strict=True):
            k = int(np.prod(shape))
            out[name] = theta[i : i + k].view(shape)
            i += k
        return out

    for n in range(5):

        def kl_n(theta, n=n):
            p = unflat(theta)
            mean = obs[n : n + 1] @ p["mean_net.0.weight"].T + p["mean_net.0.bias"]
            new = type(old)(mean, p["log_std"])
            return type(old)(old.mean[n : n + 1], old.log_std).kl(new).sum()

        h = torch.autograd.functional.hessian(kl_n, flat0)
        np.testing.assert_allclose(a[n], h, rtol=1e-8, atol=1e-10)


def test_exact_step_beats_the_scaled_mean_direction_on_a_batch():
    pol = _linear_policy()
    batch = _batch(pol)
    delta = 0.01
    prob = PolicyGradientProblem(policy=pol, batch=batch, kl="max", damping=1e-3)
    assert prob.max_kl_exact and prob.min_cg_iters == 6
    g = prob.gradient()
    fvp = prob.fisher_product()
    sol = prob.max_kl_solution
    assert sol is not None and sol.optimality >= 0.999
    a = per_state_kl_matrices(pol, batch.obs).double()
    exact_gain, _ = _primal_gain(a, g, sol.direction, delta, 1e-3)
    mean_x = torch.linalg.solve(a.mean(0) + 1e-3 * torch.eye(6, dtype=a.dtype), g)
    mean_gain, _ = _primal_gain(a, g, mean_x, delta, 1e-3)
    assert exact_gain > 1.5 * mean_gain  # heavy-tailed states: the mean direction wastes δ
    v = torch.randn(6, dtype=torch.float64)
    np.testing.assert_allclose(fvp(v), sol.matrix @ v, rtol=1e-12)
    # the step rule takes it, and its first try lands at max KL ≈ δ (the model is exact for a
    # linear-Gaussian mean; log σ makes it approximate)
    stats = TrustRegionRule(max_kl=delta).step(prob)
    assert stats.step_accepted == 1.0
    # the maximal step is the certified one (log σ makes the KL model approximate, so the line
    # search may shrink it by 0.8^k)
    k = round(math.log(stats.expected_gain / exact_gain) / math.log(0.8))
    assert stats.expected_gain == pytest.approx(exact_gain * 0.8**k, rel=1e-6)
    assert stats.kl_max > 0.5 * delta


def test_large_policies_warn_and_empirical_fisher_is_refused():
    pol = GaussianPolicy(obs_dim=4, act_dim=1, hidden=(16,), log_std=-0.5).double()
    batch = _batch(pol, n=50)
    assert sum(p.numel() for p in trainable(pol)) > MAX_KL_EXACT_PARAMS
    with pytest.warns(UserWarning, match="mean-KL direction scaled"):
        prob = PolicyGradientProblem(policy=pol, batch=batch, kl="max")
    assert not prob.max_kl_exact
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        PolicyGradientProblem(policy=_linear_policy(), batch=_batch(_linear_policy()), kl="max")
    with pytest.raises(ValueError, match="--fisher analytic"):
        PolicyGradientProblem(policy=_linear_policy(), batch=batch, kl="max", fisher="empirical")


# Mutant: the problem solves Eq. (13) without the damping (A_n instead of A_n + dI).
def test_problem_max_kl_matrix_is_the_weighted_damped_sum():
    """M_μ = Σ_n μ_n (A_n + dI) with the problem's damping, and the direction is M_μ⁻¹g."""
    pol = _linear_policy()
    d = 0.05
    prob = PolicyGradientProblem(policy=pol, batch=_batch(pol), kl="max", damping=d)
    g = prob.gradient()
    prob.fisher_product()
    sol = prob.max_kl_solution
    a = per_state_kl_matrices(pol, prob.batch.obs).double()
    m = torch.einsum("n,npq->pq", sol.weights, a) + d * torch.eye(6, dtype=a.dtype)
    np.testing.assert_allclose(sol.matrix, m, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sol.direction, torch.linalg.solve(m, g), rtol=1e-8)
    assert sol.optimality >= 1 - 1e-4


# Mutant: the returned direction is not checked against its certificate.
def test_an_uncertified_direction_is_refused(monkeypatch):
    """If the dual solver returned poor weights (here: uniform over the working set, the
    mean-KL weights), the certificate's gain ratio falls below 1 − tol: RuntimeError."""
    import optexp.core.optim.max_kl as mk

    a, g = _psd(n=40, p=4, rank=1, seed=0)
    monkeypatch.setattr(
        mk,
        "_barrier",
        lambda b, g, *, tol, max_newton: (
            torch.full((b.shape[0],), 1.0 / b.shape[0], dtype=torch.float64),
            0,
        ),
    )
    with pytest.raises(RuntimeError, match="not certified"):
        max_kl_direction(a, g, damping=1e-3)


# Mutant: the approximate max-KL step (large policies) scales by the mean of sᵀA_n s.
def test_approximate_max_kl_scale_is_the_max_over_states():
    """Without the exact step, step_scale(s) = max_n sᵀA_n s (Eq. 13's quadratic model), which
    on heavy-tailed states is far above the mean."""
    torch.manual_seed(0)
    pol = GaussianPolicy(obs_dim=4, act_dim=1, hidden=(16,), log_std=-0.5).double()
    batch = _batch(pol, n=50)
    with pytest.warns(UserWarning, match="mean-KL direction scaled"):
        prob = PolicyGradientProblem(policy=pol, batch=batch, kl="max")
    scale = prob.step_scale()
    n_params = sum(p.numel() for p in trainable(pol))
    s = torch.randn(n_params, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    per_state = per_state_kl_curvature(pol, batch.obs)(s)
    assert float(per_state.max()) > 2 * float(per_state.mean())
    assert scale(s) == pytest.approx(float(per_state.max()), rel=1e-12)
