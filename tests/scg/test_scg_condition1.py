"""Issue 8: run-time Condition-1 checks catch gradients a node silently drops (sec. 5.3.1)."""

from __future__ import annotations

import pytest
import torch
from scg_cases import D
from torch.distributions import Bernoulli, Normal

from optexp import scg


def _theta(v: float = 0.4) -> torch.Tensor:
    return torch.tensor(v, dtype=D, requires_grad=True)


def test_step_function_cost_is_refused() -> None:
    # f = 1[x > t], x ~ N(0, 1): dE/dt = −φ(0.4) = −0.368; autograd would silently give 0.
    g = scg.Graph()
    t = g.input("t", _theta())
    x = g.stochastic("x", lambda: Normal(torch.tensor(0.0, dtype=D), 1.0))
    g.cost("f", lambda x, t: (x > t).to(x.dtype), x, t)
    with pytest.raises(scg.Condition1Error, match=r"node 'f' drops the gradient .*\['t'\]"):
        g.sample(n=16, seed=0)


def test_partial_loss_of_one_parent_is_refused() -> None:
    # d = t0·x + 1[x > t1]: t0 keeps its gradient, t1's is lost (0 instead of −φ(t1)).
    g = scg.Graph()
    t0 = g.input("t0", _theta(0.5))
    t1 = g.input("t1", _theta(0.4))
    x = g.stochastic("x", lambda: Normal(torch.tensor(0.0, dtype=D), 1.0))
    d = g.deterministic("d", lambda t0, t1, x: t0 * x + (x > t1).to(x.dtype), t0, t1, x)
    g.cost("f", lambda d: d, d)
    with pytest.raises(
        scg.Condition1Error, match=r"node 'd' drops the gradient of parent\(s\) \['t1'\]"
    ):
        g.sample(n=16, seed=0)


def test_captured_module_parameter_behind_a_step_is_refused() -> None:
    # The bias reaches the cost only through (lin(h) > 0); the weight also directly.
    torch.manual_seed(0)
    lin = torch.nn.Linear(3, 2).double()
    g = scg.Graph()
    h = g.stochastic("h", lambda: Bernoulli(torch.full((3,), 0.5, dtype=D)))
    g.cost("f", lambda h: (lin(h) > 0).to(D).sum(-1) + lin.weight.sum() * h.sum(-1), h)
    with pytest.raises(
        scg.Condition1Error,
        match=r"in node 'f', torch op 'gt' drops the gradient of \['a captured tensor of shape"
        r" \[2\]'\]",
    ):
        g.sample(n=8, seed=0)


def test_captured_parameter_of_a_distribution_behind_a_step_is_refused() -> None:
    lin = torch.nn.Linear(1, 1).double()
    g = scg.Graph()
    u = g.stochastic("u", lambda: Normal(torch.zeros(1, dtype=D), 1.0))
    y = g.stochastic("y", lambda u: Bernoulli(logits=(lin(u) > 0).to(D)[:, 0]), u)
    g.cost("f", lambda y: y, y)
    with pytest.raises(scg.Condition1Error, match=r"in node 'y', torch op 'gt'"):
        g.sample(n=8, seed=0)


def test_pathwise_node_with_detached_parameters_is_refused() -> None:
    g = scg.Graph()
    t = g.input("t", _theta())
    x = g.stochastic("x", lambda t: Normal(t.detach(), 1.0), t, reparam=True)
    g.cost("f", lambda x: x**2, x)
    with pytest.raises(scg.Condition1Error, match=r"node 'x' drops .*sample \(pathwise\)"):
        g.sample(n=8, seed=0)
    g2 = scg.Graph()
    a = g2.input("a", _theta(0.1))
    b = g2.input("b", _theta(1.2))
    x2 = g2.stochastic("x", lambda a, b: Normal(a, b.detach()), a, b, reparam=True)
    g2.cost("f", lambda x: x**2, x2)
    with pytest.raises(scg.Condition1Error, match=r"node 'x' drops .*parent\(s\) \['b'\]"):
        g2.sample(n=8, seed=0)


def test_continuous_piecewise_functions_and_validation_are_accepted() -> None:
    # ReLU-like masks and torch.distributions' argument checks compare tensors that carry
    # gradients, but every parameter still reaches the output: no false alarm.
    torch.manual_seed(0)
    lin = torch.nn.Linear(2, 2).double()
    g = scg.Graph()
    t = g.input("t", _theta())
    z = g.stochastic(
        "z",
        lambda t: Normal(t.expand(2), torch.ones(2, dtype=D), validate_args=True),
        t,
        reparam=True,
    )
    d = g.deterministic("d", lambda z: torch.where(z > 0, lin(z), 0.1 * lin(z)), z)
    g.cost("f", lambda d: (d * (d > 0)).sum(-1), d)
    s = g.sample(n=32, seed=0)
    s.surrogate().backward()
    assert lin.bias.grad is not None and t.grad is not None


def test_traced_step_of_a_parameter_is_refused() -> None:
    # The traced version of f = 1[x > t]: t's gradient would silently be 0.
    t = _theta()
    # refused where it happens: at the cost statement, naming the cost and the op
    with scg.trace(), pytest.raises(scg.Condition1Error, match=r"cost 'f' .*op 'gt'.*shape \[\]"):
        x = scg.sample("x", Normal(torch.zeros(16, dtype=D), 1.0))
        scg.cost("f", (x > t).to(D))
    lin = torch.nn.Linear(1, 1).double()
    with scg.trace(), pytest.raises(scg.Condition1Error, match=r"sample 'y' depends on op 'gt'"):
        u = scg.sample("u", Normal(torch.zeros(16, 1, dtype=D), 1.0))
        scg.sample("y", Bernoulli(logits=(lin(u) > 0).to(D)[:, 0]))


def test_traced_continuous_masks_are_accepted() -> None:
    t = _theta()
    with scg.trace() as tr:
        z = scg.sample("z", Normal(t.expand(16), 1.0), reparam=True)
        scg.cost("f", torch.where(z > 0, z, 0.1 * z) * (z > -1))
    tr.surrogate().backward()
    assert t.grad is not None and float(t.grad.abs()) > 0
