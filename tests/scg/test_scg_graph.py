"""Definition 3, the relations of sec. 5.3.1, Condition 1 and the error messages."""

from __future__ import annotations

import pytest
import torch
from scg_cases import D, fig11_2, fig11_3, fig11_5
from torch.distributions import Normal

from optexp import scg


def test_issue_call_shape() -> None:
    g = scg.Graph()
    theta = g.input("theta", torch.tensor(0.3, requires_grad=True))
    x = g.stochastic("x", lambda theta: torch.distributions.Normal(theta, 1.0), theta)
    y = g.deterministic("y", lambda x, theta: x * theta, x, theta)
    g.cost("f", lambda y: (y - 1.0) ** 2, y)
    s = g.sample(n=4096, seed=0)
    s.surrogate().backward()
    assert s.costs.shape == (4096,)
    assert theta.grad is not None and theta.grad.shape == ()
    # E = θ⁴ − θ² + 1; ∂/∂θ = 4θ³ − 2θ = −0.492. Loose sanity bound (exact tests elsewhere).
    assert abs(float(theta.grad) + 0.492) < 0.1
    # Same seed, same numbers.
    s2 = g.sample(n=4096, seed=0)
    torch.testing.assert_close(s2.costs, s.costs.detach())


def test_relations_figure11_5() -> None:
    # Thesis: in (5), θ influences {x1, x2, f1, f2} but deterministically influences only {x1, x2}.
    g = fig11_5().graph
    assert g.influenced("theta") == {"x1", "x2", "f1", "f2"}
    assert g.det_influenced("theta") == {"x1", "x2"}
    assert g.influences("x1", "f2") and not g.influences("x2", "f1")
    assert g.det_influences("x1", "x2") and not g.det_influences("x1", "f2")
    assert g.deps("x2") == {"theta", "x1"}
    assert g.deps("f2") == {"x2"}
    assert g.q_hat_costs("x1") == ["f1", "f2"]
    assert g.q_hat_costs("x2") == ["f2"]
    assert g.noninfluenced("x2") == {"theta", "x0", "x1", "f1"}
    order = g.topological_order()
    assert order.index("x1") < order.index("x2") < order.index("f2")


def test_q_hat_uses_only_downstream_costs() -> None:
    s = fig11_5().graph.sample(n=8, seed=0)
    torch.testing.assert_close(s.q_hat("x2"), s.cost_values["f2"].detach())
    torch.testing.assert_close(s.q_hat("x1"), s.costs.detach())


def test_pathwise_node_counts_as_deterministic() -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.1, requires_grad=True))
    x = g.stochastic("x", lambda t: Normal(t, 1.0), t, reparam=True)
    g.cost("f", lambda x: x**2, x)
    assert g.det_influences("t", "f")
    assert g.deps("f") == {"t"}


def test_cycle_error_names_the_cycle() -> None:
    g = scg.Graph()
    g.input("t", torch.tensor(0.0))
    g.deterministic("a", lambda t, b: t + b, "t", "b")
    g.deterministic("b", lambda a: a, "a")
    g.cost("f", lambda a: a, "a")
    with pytest.raises(scg.CycleError, match=r"cycle .*'a'.*'b'"):
        g.sample(n=2)


def test_unknown_parent() -> None:
    g = scg.Graph()
    g.input("t", torch.tensor(0.0))
    g.cost("f", lambda z: z, "zz")
    with pytest.raises(scg.UnknownParentError, match="unknown parent 'zz'"):
        g.sample(n=2)
    other = scg.Graph()
    ref = other.input("u", torch.tensor(1.0))
    with pytest.raises(scg.UnknownParentError, match="another Graph"):
        g.deterministic("d", lambda u: u, ref)
    with pytest.raises(scg.UnknownParentError, match="not a NodeRef"):
        g.deterministic("e", lambda u: u, 3)  # type: ignore[arg-type]


def test_duplicate_and_bad_names() -> None:
    g = scg.Graph()
    g.input("t", torch.tensor(0.0))
    with pytest.raises(scg.DuplicateNodeError, match="'t' is already used"):
        g.input("t", torch.tensor(1.0))
    with pytest.raises(scg.NodeSpecError, match="node name ''"):
        g.input("", torch.tensor(1.0))
    assert issubclass(scg.DuplicateNodeError, ValueError)


@pytest.mark.parametrize(
    ("fn", "match"),
    [
        (lambda x: torch.stack([x, x], -1), r"shape \[4, 2\]"),
        (lambda x: x.to(torch.int64), "dtype torch.int64"),
        (lambda x: "bad", "returned str"),
    ],
)
def test_non_scalar_cost(fn, match: str) -> None:  # type: ignore[no-untyped-def]
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.0, dtype=D))
    x = g.stochastic("x", lambda t: Normal(t, 1.0), t)
    g.cost("f", fn, x)
    with pytest.raises(scg.NonScalarCostError, match=match):
        g.sample(n=4)


def test_graph_without_cost_and_cost_as_parent() -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.0))
    with pytest.raises(scg.NodeSpecError, match="no cost node"):
        g.sample(n=2)
    c = g.cost("f", lambda t: t, t)
    g.cost("h", lambda f: f, c)
    with pytest.raises(scg.NodeSpecError, match="is a cost node"):
        g.sample(n=2)


def test_condition1_unblocked_nondifferentiable_is_an_error() -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.5, requires_grad=True))
    y = g.deterministic("y", lambda t: torch.round(t), t, differentiable=False)
    x = g.stochastic("x", lambda y: Normal(y, 1.0), y)
    g.cost("f", lambda x: x, x)
    with pytest.raises(scg.Condition1Error, match=r"non-differentiable node 'y'.*input 't'"):
        g.sample(n=2)


def test_condition1_runtime_detects_dropped_gradient() -> None:
    # Not declared non-differentiable, but argmax drops the gradient on an unblocked path.
    g = scg.Graph()
    t = g.input("t", torch.tensor([0.5, 0.2], requires_grad=True))
    y = g.deterministic("y", lambda t: torch.argmax(t).to(t.dtype), t)
    g.cost("f", lambda y: y, y)
    with pytest.raises(scg.Condition1Error, match="drops the gradient"):
        g.sample(n=2)


def test_condition1_unknown_likelihood_unblocked_is_an_error() -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.5, requires_grad=True))
    y = g.stochastic("y", lambda t: t + torch.randn(()), t, likelihood=False)
    g.cost("f", lambda y: y, y)
    with pytest.raises(scg.Condition1Error, match=r"no likelihood.*input 't'"):
        g.sample(n=2)


def test_condition1_blocked_paths_are_allowed() -> None:
    # Figure 11 (2) has a non-differentiable y behind x; (3) has a likelihood-free y behind x.
    fig11_2().graph.sample(n=4, seed=0)
    fig11_3().graph.sample(n=4, seed=0)


def test_reparam_without_rsample() -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.5, requires_grad=True))
    x = g.stochastic("x", lambda t: torch.distributions.Bernoulli(logits=t), t, reparam=True)
    g.cost("f", lambda x: x, x)
    with pytest.raises(scg.ReparamError, match="Bernoulli has no rsample"):
        g.sample(n=2)


def test_stochastic_fn_must_return_distribution() -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.5))
    x = g.stochastic("x", lambda t: t, t)
    g.cost("f", lambda x: x, x)
    with pytest.raises(scg.NodeSpecError, match="returned Tensor; a stochastic node must return"):
        g.sample(n=2)


def test_reducing_over_samples_is_refused() -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.5))
    x = g.stochastic("x", lambda t: Normal(t, 1.0), t)
    m = g.deterministic("m", lambda x: x.mean(), x)
    g.cost("f", lambda m: m, m)
    with pytest.raises(scg.NodeSpecError, match=r"op .mean. mixes the samples|do not reduce"):
        g.sample(n=3)


def test_set_value_replaces_inputs_only() -> None:
    g = scg.Graph()
    d = g.input("d", torch.zeros(3, 1, dtype=D), batched=True)
    x = g.stochastic("x", lambda d: Normal(d[:, 0], 1.0), d)
    g.cost("f", lambda x: x, x)
    g.set_value("d", torch.ones(5, 1, dtype=D))
    assert g.sample(seed=0).n == 5
    with pytest.raises(scg.NodeSpecError, match="'x' is a stochastic node"):
        g.set_value(x, torch.zeros(2))
    with pytest.raises(scg.NodeSpecError, match="needs a tensor"):
        g.set_value("d", 3.0)


def test_log_prob_node_reuses_the_sampler_value() -> None:
    th = torch.tensor(0.4, dtype=D, requires_grad=True)
    g = scg.Graph()
    t = g.input("t", th)
    x = g.stochastic("x", lambda t: Normal(t, 2.0), t)
    lq = g.log_prob("lq", x)
    g.cost("f", lambda x, lq: x**2 + lq, x, lq)
    assert g.deps("lq") == {"t", "x"} and g.influences("x", "f")
    s = g.sample(n=64, seed=0)
    torch.testing.assert_close(s.values["lq"], s.stochastic["x"].log_prob)
    (ref,) = torch.autograd.grad(s.surrogate(), th)
    torch.testing.assert_close(scg.algorithm4(s).inputs["t"], ref)
    with pytest.raises(scg.NodeSpecError, match="not a stochastic node"):
        g.log_prob("bad", t)
