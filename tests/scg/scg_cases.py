"""Graphs of thesis Figure 11 (continuous and discrete variants) with closed-form expectations."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.distributions import Bernoulli, Normal

from optexp import scg

D = torch.float64


@dataclass
class Case:
    """A graph, its parameter tensor and the exact ``E[Σ c]`` as a torch function of it."""

    name: str
    graph: scg.Graph
    theta: torch.Tensor
    exact: Callable[[torch.Tensor], torch.Tensor]


def fig11_1(t0: float = 0.6) -> Case:
    """(1) θ → x (det) → y (stoch) → f: x = θ², y ~ N(x, 1), f = y²; E = θ⁴ + 1."""
    g = scg.Graph()
    th = torch.tensor(t0, dtype=D, requires_grad=True)
    theta = g.input("theta", th)
    x = g.deterministic("x", lambda t: t**2, theta)
    y = g.stochastic("y", lambda x: Normal(x, 1.0), x)
    g.cost("f", lambda y: y**2, y)
    return Case("fig11_1", g, th, lambda t: t**4 + 1)


def fig11_2(t0: float = 0.4) -> Case:
    """(2) θ → x (stoch) → y (det, non-differentiable) → f; y = 2·1[x>0] + x; E = 2Φ(θ) + θ."""
    g = scg.Graph()
    th = torch.tensor(t0, dtype=D, requires_grad=True)
    theta = g.input("theta", th)
    x = g.stochastic("x", lambda t: Normal(t, 1.0), theta)
    y = g.deterministic("y", lambda x: 2.0 * (x > 0).to(x.dtype) + x, x, differentiable=False)
    g.cost("f", lambda y: y, y)
    return Case("fig11_2", g, th, lambda t: 2 * torch.special.ndtr(t) + t)


def fig11_3(t0: float = 0.5) -> Case:
    """(3) θ → x → y → f, both stochastic, y without likelihood: y = x + ε; f = y²; E = θ² + 2."""
    g = scg.Graph()
    th = torch.tensor(t0, dtype=D, requires_grad=True)
    theta = g.input("theta", th)
    x = g.stochastic("x", lambda t: Normal(t, 1.0), theta)
    y = g.stochastic("y", lambda x: x + torch.randn_like(x), x, likelihood=False)
    g.cost("f", lambda y: y**2, y)
    return Case("fig11_3", g, th, lambda t: t**2 + 2)


def fig11_4(t0: float = 0.7) -> Case:
    """(4) θ → x (stoch) and θ → y (det), f(x, y) = x·y with y = θ²; E = θ³."""
    g = scg.Graph()
    th = torch.tensor(t0, dtype=D, requires_grad=True)
    theta = g.input("theta", th)
    x = g.stochastic("x", lambda t: Normal(t, 1.0), theta)
    y = g.deterministic("y", lambda t: t**2, theta)
    g.cost("f", lambda x, y: x * y, x, y)
    return Case("fig11_4", g, th, lambda t: t**3)


def fig11_5(t0: float = 0.3, x0v: float = 0.5) -> Case:
    """(5) x1 ~ N(θ + x0, 1), x2 ~ N(θ x1, 1), f1 = x1², f2 = x2².

    E = (θ + x0)² + 1 + θ²((θ + x0)² + 1) + 1.
    """
    g = scg.Graph()
    th = torch.tensor(t0, dtype=D, requires_grad=True)
    theta = g.input("theta", th)
    x0 = g.input("x0", torch.tensor(x0v, dtype=D))
    x1 = g.stochastic("x1", lambda t, x0: Normal(t + x0, 1.0), theta, x0)
    x2 = g.stochastic("x2", lambda t, x1: Normal(t * x1, 1.0), theta, x1)
    g.cost("f1", lambda x1: x1**2, x1)
    g.cost("f2", lambda x2: x2**2, x2)

    def exact(t: torch.Tensor) -> torch.Tensor:
        m2 = (t + x0v) ** 2 + 1
        return m2 + t**2 * m2 + 1

    return Case("fig11_5", g, th, exact)


def fig11_5_discrete(t0: tuple[float, float] = (0.3, -0.8)) -> Case:
    """Discrete (5) with θ ∈ R²: x1 ~ Bern(σ(θ0 + x0)), x2 ~ Bern(σ(θ1 x1 + θ0)).

    Costs f1 = (x1 − 0.3)² + θ0², f2 = 2 x2 + x1 x2 θ1 (θ reaches f1, f2 directly too). Exact E
    is computed in closed form below (4 configurations).
    """
    g = scg.Graph()
    th = torch.tensor(t0, dtype=D, requires_grad=True)
    theta = g.input("theta", th)
    x0 = g.input("x0", torch.tensor(0.5, dtype=D))
    x1 = g.stochastic("x1", lambda t, x0: Bernoulli(logits=t[0] + x0), theta, x0)
    x2 = g.stochastic("x2", lambda t, x1: Bernoulli(logits=t[1] * x1 + t[0]), theta, x1)
    g.cost("f1", lambda x1, t: (x1 - 0.3) ** 2 + t[0] ** 2, x1, theta)
    g.cost("f2", lambda x1, x2, t: 2 * x2 + x1 * x2 * t[1], x1, x2, theta)

    def exact(t: torch.Tensor) -> torch.Tensor:
        total = torch.zeros((), dtype=D)
        for a in (0.0, 1.0):
            p1 = torch.sigmoid(t[0] + 0.5)
            pa = p1 if a else 1 - p1
            for b in (0.0, 1.0):
                p2 = torch.sigmoid(t[1] * a + t[0])
                pb = p2 if b else 1 - p2
                cost = (a - 0.3) ** 2 + t[0] ** 2 + 2 * b + a * b * t[1]
                total = total + pa * pb * cost
        return total

    return Case("fig11_5_discrete", g, th, exact)


CONTINUOUS = [fig11_1, fig11_2, fig11_3, fig11_4, fig11_5]


def two_layer_classifier(
    seed: int = 0,
) -> tuple[scg.Graph, list[torch.Tensor], Callable[[], torch.Tensor]]:
    """The two-layer classification graph of sec. 5.2.3 (deterministic; inputs W1, b1, W2, b2)."""
    gen = torch.Generator().manual_seed(seed)
    X = torch.randn(32, 5, generator=gen, dtype=D)
    y = torch.randint(0, 3, (32,), generator=gen)
    params = [
        (torch.randn(5, 8, generator=gen, dtype=D) * 0.5).requires_grad_(),
        torch.zeros(8, dtype=D).requires_grad_(),
        (torch.randn(8, 3, generator=gen, dtype=D) * 0.5).requires_grad_(),
        torch.zeros(3, dtype=D).requires_grad_(),
    ]
    g = scg.Graph()
    xin = g.input("x", X)
    W1, b1, W2, b2 = (
        g.input(nm, p) for nm, p in zip(["W1", "b1", "W2", "b2"], params, strict=True)
    )
    h = g.deterministic("h", lambda x, W, b: torch.tanh(x @ W + b), xin, W1, b1)
    logits = g.deterministic("logits", lambda h, W, b: h @ W + b, h, W2, b2)
    g.cost("loss", lambda z: torch.nn.functional.cross_entropy(z, y), logits)

    def direct() -> torch.Tensor:
        z = torch.tanh(X @ params[0] + params[1]) @ params[2] + params[3]
        return torch.nn.functional.cross_entropy(z, y)

    return g, params, direct
