"""Algorithm 4 (its own reverse pass) equals autograd of the Corollary-1 surrogate."""

from __future__ import annotations

import pytest
import torch
from scg_cases import CONTINUOUS, D, fig11_5_discrete, two_layer_classifier
from torch.distributions import Bernoulli, Normal

from optexp import scg


@pytest.mark.parametrize("build", [*CONTINUOUS, fig11_5_discrete], ids=lambda f: f.__name__)
def test_algorithm4_matches_autograd_figure11(build) -> None:  # type: ignore[no-untyped-def]
    case = build()
    s = case.graph.sample(n=500, seed=0)
    (ref,) = torch.autograd.grad(s.surrogate(), case.theta)
    out = scg.algorithm4(s)
    torch.testing.assert_close(out.inputs["theta"], ref, rtol=1e-10, atol=1e-12)


def test_algorithm4_matches_autograd_on_enumeration() -> None:
    case = fig11_5_discrete()
    s = scg.enumerate_graph(case.graph)
    (ref,) = torch.autograd.grad(s.surrogate(), case.theta)
    torch.testing.assert_close(scg.algorithm4(s).inputs["theta"], ref, rtol=1e-10, atol=1e-12)


def test_algorithm4_two_layer_classifier() -> None:
    g, params, direct = two_layer_classifier()
    s = g.sample(n=1)
    ref = torch.autograd.grad(direct(), params)
    out = scg.algorithm4(s)
    for name, r in zip(["W1", "b1", "W2", "b2"], ref, strict=True):
        torch.testing.assert_close(out.inputs[name], r, rtol=1e-10, atol=1e-12)


def test_algorithm4_module_parameters_pathwise_and_baselines() -> None:
    # A small NVIL-like graph: parameters captured inside the node functions (nn.Linear), a
    # pathwise node, a score node with a baseline, two costs.
    torch.manual_seed(0)
    enc = torch.nn.Linear(3, 4).double()
    dec = torch.nn.Linear(4, 3).double()
    x = torch.rand(16, 3, dtype=D)
    g = scg.Graph()
    xin = g.input("x", x, batched=True)
    h = g.stochastic(
        "h", lambda x: Bernoulli(logits=enc(x)).expand([16, 4]), xin, baseline="running"
    )
    z = g.stochastic("z", lambda h: Normal(dec(h), 0.5), h, reparam=True)
    g.cost("rec", lambda z, x: ((z - x) ** 2).sum(-1), z, xin)
    g.cost("kl", lambda h, x: (torch.sigmoid(enc(x)) * h).sum(-1), h, xin)
    for _ in range(3):  # warm the running average so the baseline is not zero
        s = g.sample(seed=1)
        s.surrogate()
    s = g.sample(seed=2)
    loss = s.surrogate()
    params = [*enc.parameters(), *dec.parameters()]
    ref = torch.autograd.grad(loss, params)
    out = scg.algorithm4(s, baselines=True)
    assert s.baseline_values["h"].abs().max() > 0
    for p, r in zip(params, ref, strict=True):
        got = out.param_grad(p)
        assert got is not None
        torch.testing.assert_close(got, r, rtol=1e-9, atol=1e-11)
    # Without the baseline the answers differ (so the comparison above is not vacuous).
    plain = scg.algorithm4(s, baselines=False)
    assert not torch.allclose(plain.param_grad(enc.weight), ref[0])
