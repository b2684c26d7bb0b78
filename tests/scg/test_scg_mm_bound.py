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


def test_monte_carlo_bound_from_samples() -> None:
    g, _ = negative_cost_graph()
    s = g.sample(n=20_000, seed=0)
    per = s.costs.detach()
    u = scg.mm_bound(s)
    torch.testing.assert_close(u, per.mean())  # at θ_old the log-ratio terms vanish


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
