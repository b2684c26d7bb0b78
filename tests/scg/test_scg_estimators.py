"""Unbiasedness of the surrogate-loss gradient (Theorem 1, Corollary 1) on Figure 11 graphs."""

from __future__ import annotations

import pytest
import torch
from scg_cases import Case, D, fig11_5_discrete, two_layer_classifier
from torch.distributions import Bernoulli, Categorical, Normal

from optexp import scg

N = 40_000


def exact_grad(case: Case) -> torch.Tensor:
    t = case.theta.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(case.exact(t), t)
    return g


def _within(stats: scg.EstimatorStats, target: torch.Tensor) -> bool:
    return bool(torch.all((stats.mean - target).abs() < 4 * stats.stderr))


def test_figure11_mean_within_4_stderr(continuous_case: Case) -> None:
    # Corollary 1: E[∂L/∂θ] = ∂/∂θ E[Σ c]; per-sample gradients give the standard error.
    s = continuous_case.graph.sample(n=N, seed=1)
    per = s.surrogate(reduction="none")
    grads = scg.per_sample_gradients(per, continuous_case.theta)
    stats = scg.estimator_stats(grads)
    target = exact_grad(continuous_case)
    assert stats.stderr > 0
    assert _within(stats, target), (stats.mean, target, stats.stderr)
    # The mean-reduced surrogate's gradient is the mean of the per-sample gradients.
    (g_mean,) = torch.autograd.grad(s.replay().surrogate(), continuous_case.theta)
    torch.testing.assert_close(g_mean, stats.mean, rtol=1e-9, atol=1e-12)


def test_the_4_stderr_check_rejects_a_wrong_estimator(continuous_case: Case) -> None:
    # The same check on the same samples rejects the estimator with half its score terms
    # (every Figure-11 graph has a score term with a nonzero mean, blocked paths included).
    s = continuous_case.graph.sample(n=N, seed=1)
    per = s.costs.clone()
    for name, rec in s.stochastic.items():
        if rec.is_score:
            per = per + 0.5 * rec.log_prob * s.q_hat(name)
    stats = scg.estimator_stats(scg.per_sample_gradients(per, continuous_case.theta))
    assert not _within(stats, exact_grad(continuous_case)), (stats.mean, stats.stderr)


@pytest.mark.parametrize("form", ["ratio", "dice"])
def test_other_forms_have_the_log_prob_forms_first_order_gradients(
    continuous_case: Case, form: str
) -> None:
    # Not independent evidence of unbiasedness: at the sampling point the ratio and DiCE forms
    # have, sample by sample, the same first derivative as the log-prob form (DiCE differs
    # from second order on: test_scg_higher_order.py).
    s = continuous_case.graph.sample(n=256, seed=2)
    ref = scg.per_sample_gradients(s.surrogate(reduction="none"), continuous_case.theta)
    got = scg.per_sample_gradients(s.surrogate(form, reduction="none"), continuous_case.theta)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("form", ["logprob", "ratio", "dice"])
def test_discrete_graph_exact_expectation_of_estimator(form: str) -> None:
    # Enumerating all configurations gives E[∇L] with no Monte-Carlo error.
    case = fig11_5_discrete()
    enum = scg.enumerate_graph(case.graph)
    assert enum.n == 4
    torch.testing.assert_close(enum.weights.sum(), torch.tensor(1.0, dtype=D))
    (g_est,) = torch.autograd.grad(enum.surrogate(form), case.theta)
    torch.testing.assert_close(g_est, exact_grad(case), rtol=1e-10, atol=1e-12)
    # exact.expectation agrees with the closed form, value and gradient.
    e = scg.expectation(case.graph)
    torch.testing.assert_close(e, case.exact(case.theta))


def test_discrete_monte_carlo_within_4_stderr() -> None:
    case = fig11_5_discrete()
    s = case.graph.sample(n=N, seed=3)
    grads = scg.per_sample_gradients(s.surrogate(reduction="none"), case.theta)
    stats = scg.estimator_stats(grads)
    target = exact_grad(case)
    assert torch.all((stats.mean - target).abs() < 4 * stats.stderr), (stats.mean, target)


def test_categorical_node() -> None:
    # x ~ Cat(softmax(θ)), f = values[x]; ∂E/∂θ = p ⊙ (v − p·v).
    th = torch.tensor([0.2, -0.4, 0.9], dtype=D, requires_grad=True)
    vals = torch.tensor([1.0, -2.0, 3.0], dtype=D)
    g = scg.Graph()
    t = g.input("theta", th)
    x = g.stochastic("x", lambda t: Categorical(logits=t), t)
    g.cost("f", lambda x: vals[x], x)
    enum = scg.enumerate_graph(g)
    (g_est,) = torch.autograd.grad(enum.surrogate(), th)
    p = torch.softmax(th.detach(), 0)
    torch.testing.assert_close(g_est, p * (vals - (p * vals).sum()))


def test_pathwise_node_matches_analytic() -> None:
    # reparam=True: x = θ + ε, f = x²; the gradient 2x is the pathwise derivative, unbiased.
    th = torch.tensor(0.8, dtype=D, requires_grad=True)
    g = scg.Graph()
    t = g.input("theta", th)
    x = g.stochastic("x", lambda t: Normal(t, 1.0), t, reparam=True)
    g.cost("f", lambda x: x**2, x)
    s = g.sample(n=N, seed=0)
    assert not s.stochastic["x"].is_score
    grads = scg.per_sample_gradients(s.surrogate(reduction="none"), th)
    stats = scg.estimator_stats(grads)
    assert abs(stats.mean - 1.6) < 4 * stats.stderr
    torch.testing.assert_close(
        grads[:, 0] if grads.dim() > 1 else grads, 2 * s.values["x"].detach()
    )


def test_two_layer_classification_graph_is_plain_backprop() -> None:
    g, params, direct = two_layer_classifier()
    s = g.sample(n=1, seed=0)
    est = torch.autograd.grad(s.surrogate(), params)
    ref = torch.autograd.grad(direct(), params)
    for a, b in zip(est, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(s.costs, direct().detach().expand(1))


def test_bernoulli_batched_data_input() -> None:
    # A batched input (a minibatch) supplies the sample dimension; one joint sample per row.
    data = torch.tensor([[0.0], [1.0], [2.0]], dtype=D)
    th = torch.tensor(0.1, dtype=D, requires_grad=True)
    g = scg.Graph()
    d = g.input("d", data, batched=True)
    t = g.input("theta", th)
    h = g.stochastic("h", lambda d, t: Bernoulli(logits=(d * t).squeeze(-1)), d, t)
    g.cost("f", lambda h, d: h * d.squeeze(-1), h, d)
    s = g.sample(seed=0)
    assert s.n == 3 and s.costs.shape == (3,)
    (grad,) = torch.autograd.grad(s.surrogate(), th)
    hv, dv = s.values["h"], data[:, 0]
    # Corollary 1 by hand: mean_i[∂/∂θ log p(h_i | d_i, θ) · Q̂_i], score of Bern(σ(dθ)) = (h − σ)d.
    expected = ((hv - torch.sigmoid(dv * 0.1)) * dv * (hv * dv)).mean()
    torch.testing.assert_close(grad, expected)


def test_importance_surrogate_matches_ratio_form_at_theta_old() -> None:
    case = fig11_5_discrete()
    enum = scg.enumerate_graph(case.graph)
    (g_ratio,) = torch.autograd.grad(enum.surrogate("ratio"), case.theta)
    (g_imp,) = torch.autograd.grad(scg.importance_surrogate(enum), case.theta)
    torch.testing.assert_close(g_imp, g_ratio)


def test_importance_surrogate_is_exact_off_policy_for_one_node() -> None:
    # One categorical node, cost not depending on θ directly: with the configurations and Q̂
    # of θ_old, L(θ) = E_old[c] + Σ_x p_old(x) p_θ(x)/p_old(x) c(x) = E_old[c] + E_θ[c], so at
    # every θ ≠ θ_old its gradient is exactly ∇E_θ[c] (Eq. 35's importance sampling).
    th = torch.tensor([0.2, -0.4, 0.9], dtype=D, requires_grad=True)
    vals = torch.tensor([1.0, -2.0, 3.0], dtype=D)
    g = scg.Graph()
    t = g.input("theta", th)
    x = g.stochastic("x", lambda t: Categorical(logits=t), t)
    g.cost("f", lambda x: vals[x], x)
    old = scg.enumerate_graph(g)
    (g_old,) = torch.autograd.grad(scg.expectation(g), th)
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        with torch.no_grad():
            th.copy_(torch.randn(3, generator=gen, dtype=D))
        (got,) = torch.autograd.grad(scg.importance_surrogate(old), th)
        (ref,) = torch.autograd.grad(scg.expectation(g), th)
        torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-12)
        assert (ref - g_old).abs().max() > 0.05  # θ really moved away from θ_old
