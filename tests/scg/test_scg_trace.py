"""The tracing front end builds the same graph as the explicit one."""

from __future__ import annotations

import pytest
import torch
from scg_cases import D, fig11_5
from torch.distributions import Bernoulli, Normal

from optexp import scg


def traced_fig11_5(th: torch.Tensor, n: int, dependencies: str = "auto") -> scg.Tracer:
    x0 = torch.tensor(0.5, dtype=D)
    with scg.trace(dependencies) as t:
        x1 = scg.sample("x1", Normal((th + x0).expand(n), 1.0))
        x2 = scg.sample("x2", Normal(th * x1, 1.0))
        scg.cost("f1", x1**2)
        scg.cost("f2", x2**2)
    return t


def test_trace_finds_the_dependencies_of_figure11_5() -> None:
    case = fig11_5()
    t = traced_fig11_5(case.theta, 16)
    g = case.graph
    nodes = {"x1", "x2", "f1", "f2"}
    for v in ("x1", "x2"):
        assert t.influenced(v) == g.influenced(v) & nodes
    assert t.to_sample().stochastic["x2"].influenced_costs == ("f2",)


def test_trace_gives_the_same_gradient_as_the_explicit_graph() -> None:
    case = fig11_5()
    s = case.graph.sample(n=256, seed=5)
    (ref,) = torch.autograd.grad(s.surrogate(), case.theta)
    torch.manual_seed(5)
    t = traced_fig11_5(case.theta, 256)
    torch.testing.assert_close(t.costs, s.costs.detach())
    (got,) = torch.autograd.grad(t.surrogate(), case.theta)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)


def test_time_mode_is_a_superset_and_still_unbiased() -> None:
    case = fig11_5()
    t = traced_fig11_5(case.theta, 16, dependencies="time")
    rec = t.to_sample().stochastic["x2"]
    assert set(rec.influenced_costs) == {"f1", "f2"}  # f1 is recorded after x2
    torch.manual_seed(0)
    t = traced_fig11_5(case.theta, 40_000, dependencies="time")
    grads = scg.per_sample_gradients(t.surrogate(reduction="none"), case.theta)
    st = scg.estimator_stats(grads)
    tt = case.theta.detach().clone().requires_grad_(True)
    (ref,) = torch.autograd.grad(case.exact(tt), tt)
    assert abs(st.mean - ref) < 4 * st.stderr


def test_provenance_through_modules_and_discrete_ops() -> None:
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 3).double().requires_grad_(False)  # argmax would drop its gradient
    with scg.trace() as t:
        h = scg.sample("h", Bernoulli(logits=torch.zeros(8, 3, dtype=D)))
        u = scg.sample("u", Normal(torch.zeros(8, dtype=D), 1.0))
        idx = torch.argmax(net(h), dim=-1)  # non-differentiable, still tracked
        scg.cost("c1", idx.to(D) * 2.0)
        scg.cost("c2", u**2)
    assert scg.provenance(idx) == {"h"}
    assert t.influenced("h") == {"c1"} and t.influenced("u") == {"c2"}


def test_trace_baselines_and_reparam_equal_the_explicit_graph() -> None:
    # x ~ N(θ, 1) with a running-average baseline, z ~ N(x, 1) pathwise, f = (z − 2)²: three
    # iterations, same draws; gradients and baseline states must agree exactly.
    th_t = torch.tensor(0.3, dtype=D, requires_grad=True)
    th_g = torch.tensor(0.3, dtype=D, requires_grad=True)
    rb_t, rb_g = scg.RunningAverage(decay=0.5), scg.RunningAverage(decay=0.5)
    g = scg.Graph()
    t = g.input("theta", th_g)
    x = g.stochastic("x", lambda t: Normal(t, 1.0), t, baseline=rb_g)
    z = g.stochastic("z", lambda x: Normal(x, 1.0), x, reparam=True)
    g.cost("f", lambda z: (z - 2.0) ** 2, z)
    for it in range(3):
        s = g.sample(n=64, seed=it)
        torch.manual_seed(it)
        with scg.trace() as tr:
            xt = scg.sample("x", Normal(th_t.expand(64), 1.0), baseline=rb_t)
            zt = scg.sample("z", Normal(xt, 1.0), reparam=True)
            scg.cost("f", (zt - 2.0) ** 2)
        (gt,) = torch.autograd.grad(tr.surrogate(), th_t)
        (gg,) = torch.autograd.grad(s.surrogate(), th_g)
        torch.testing.assert_close(gt, gg, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(
            tr.to_sample().baseline_values["x"], s.baseline_values["x"], rtol=0, atol=0
        )
        assert rb_t.value == rb_g.value
    assert float(s.baseline_values["x"][0]) != 0.0  # the baseline was really subtracted
    assert tr.to_sample().stochastic["z"].reparam and tr.influenced("x") == {"z", "f"}


def test_trace_errors() -> None:
    with pytest.raises(scg.TraceError, match=r"outside `with scg\.trace"):
        scg.sample("x", Normal(0.0, 1.0))
    with pytest.raises(scg.TraceError, match="already used"), scg.trace():
        scg.sample("x", Normal(0.0, 1.0))
        scg.sample("x", Normal(0.0, 1.0))
    with pytest.raises(scg.NonScalarCostError, match=r"shape \[2, 2\]"), scg.trace():
        scg.cost("c", torch.zeros(2, 2))
    with pytest.raises(scg.TraceError, match="Baseline instance"), scg.trace():
        scg.sample("x", Normal(0.0, 1.0), baseline="running")  # type: ignore[arg-type]
    with pytest.raises(scg.TraceError, match="recorded no cost"), scg.trace() as t:
        scg.sample("x", Normal(0.0, 1.0))
        t.surrogate()
    with pytest.raises(scg.ReparamError, match="no rsample"), scg.trace():
        scg.sample("b", Bernoulli(0.5), reparam=True)
    with pytest.raises(scg.TraceError, match="dependencies='x'"):
        scg.Tracer("x")
