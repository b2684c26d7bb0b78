"""Sec. 5.9, Eq. (41): the surrogate as an upper bound for majorization-minimization."""

from __future__ import annotations

import itertools

import pytest
import torch
from scg_cases import D, fig11_4
from torch.distributions import Bernoulli

from optexp import scg


def negative_cost_graph(t0=(0.2, -0.5)):  # type: ignore[no-untyped-def]
    """θ reaches the (negative) costs only through the Bernoulli nodes x1, x2."""
    th = torch.tensor(t0, dtype=D, requires_grad=True)
    g = scg.Graph()
    t = g.input("theta", th)
    x1 = g.stochastic("x1", lambda t: Bernoulli(logits=t[0]), t)
    x2 = g.stochastic("x2", lambda t, x1: Bernoulli(logits=t[1] + 2 * x1), t, x1)
    g.cost("f1", lambda x1: -(1.0 + x1), x1)
    g.cost("f2", lambda x1, x2: -(0.5 + 2 * x2 + x1 * x2), x1, x2)
    return g, th


def test_bound_is_exact_at_old_and_above_elsewhere() -> None:
    g, th = negative_cost_graph()
    old = scg.enumerate_graph(g)  # exact expectation under θ_old: no Monte-Carlo error
    e_old = scg.expectation(g)
    u_old = scg.mm_bound(old)
    torch.testing.assert_close(u_old, e_old)
    # Tangent at θ_old: the bound's gradient equals the true gradient (Corollary 1).
    (gu,) = torch.autograd.grad(scg.mm_bound(old), th)
    (ge,) = torch.autograd.grad(scg.expectation(g), th)
    torch.testing.assert_close(gu, ge)
    gen = torch.Generator().manual_seed(0)
    theta_old = th.detach().clone()
    gaps = []
    for _ in range(50):
        with torch.no_grad():
            th.copy_(theta_old + 2.0 * torch.randn(2, generator=gen, dtype=D))
        u = scg.mm_bound(old)
        e = scg.expectation(g)
        gaps.append(float((u - e).detach()))
    assert min(gaps) >= -1e-12  # Eq. (41): E_new[Σ c] <= bound
    assert max(gaps) > 1e-3  # and it is not tight away from θ_old


def test_mm_iterations_decrease_the_objective() -> None:
    g, th = negative_cost_graph()
    values = [float(scg.expectation(g).detach())]
    for _ in range(5):
        old = scg.enumerate_graph(g)
        opt = torch.optim.SGD([th], lr=0.5)
        for _ in range(20):  # minimize the majorizer
            opt.zero_grad()
            scg.mm_bound(old).backward()
            opt.step()
        values.append(float(scg.expectation(g).detach()))
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(values))
    assert values[-1] < values[0] - 0.1


def test_monte_carlo_bound_away_from_theta_old() -> None:
    # Samples at θ_old, bound evaluated at θ_new (the log-ratio terms of Eq. 41 are nonzero):
    # the Monte-Carlo bound is within 4 SE of the exact one, which lies above E_new; dropping
    # the log-ratio terms fails the same check.
    g, th = negative_cost_graph()
    s = g.sample(n=20_000, seed=0)
    exact_old = scg.enumerate_graph(g)
    with torch.no_grad():
        th.copy_(torch.tensor([1.0, -1.5], dtype=D))
    per = scg.mm_bound(s, reduction="none").detach()
    st = scg.estimator_stats(per)
    u_exact = scg.mm_bound(exact_old).detach()
    assert abs(st.mean - u_exact) < 4 * st.stderr, (st.mean, u_exact, st.stderr)
    assert float(u_exact - scg.expectation(g).detach()) > 1e-3  # above E_new, not tight
    assert abs(s.costs.detach().mean() - u_exact) > 4 * st.stderr  # without the log ratios


def test_mm_bound_of_a_traced_program_equals_the_explicit_graph() -> None:
    g, th = negative_cost_graph()

    def program() -> None:
        x1 = scg.sample("x1", Bernoulli(logits=th[0].expand(512)))
        x2 = scg.sample("x2", Bernoulli(logits=th[1] + 2 * x1))
        scg.cost("f1", -(1.0 + x1))
        scg.cost("f2", -(0.5 + 2 * x2 + x1 * x2))

    s = g.sample(n=512, seed=3)
    torch.manual_seed(3)
    with scg.trace() as t_old:
        program()
    old = t_old.to_sample()
    torch.testing.assert_close(old.costs, s.costs.detach())
    with torch.no_grad():
        th.copy_(torch.tensor([0.9, -1.1], dtype=D))
    with scg.trace(replay=old) as t_new:
        program()
    u_trace = scg.mm_bound(old, t_new.to_sample())
    u_graph = scg.mm_bound(s)
    torch.testing.assert_close(u_trace, u_graph)
    (g_trace,) = torch.autograd.grad(u_trace, th)
    (g_graph,) = torch.autograd.grad(u_graph, th)
    torch.testing.assert_close(g_trace, g_graph)
    with pytest.raises(scg.MMBoundError, match="pass new="):
        scg.mm_bound(old)


def test_mm_bound_of_a_trace_refuses_parameter_dependent_costs() -> None:
    th = torch.tensor(0.3, dtype=D, requires_grad=True)
    with scg.trace() as t:
        x = scg.sample("x", Bernoulli(logits=th.expand(8)))
        scg.cost("f", -(x + th**2))
    with pytest.raises(scg.MMBoundError, match=r"costs \['f'\] depend differentiably"):
        scg.mm_bound(t.to_sample(), t.to_sample())


def test_refuses_positive_costs() -> None:
    g, _ = negative_cost_graph()
    g.cost("bonus", lambda x1: 0.5 + x1, "x1")
    with pytest.raises(scg.MMBoundError, match="cost 'bonus' takes the positive value"):
        scg.mm_bound(g.sample(n=64, seed=0))


def test_refuses_costs_deterministically_influenced_by_parameters() -> None:
    case = fig11_4()
    case.graph.cost("neg", lambda x: -(x**2) - 10.0, "x")
    g = case.graph
    g.node("f").fn = lambda x, y: -(x**2) * y - 100.0
    with pytest.raises(scg.MMBoundError, match=r"costs \['f'\] are deterministically influenced"):
        scg.mm_bound(g.sample(n=64, seed=0))
