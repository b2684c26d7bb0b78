"""Sec. 5.3.3: Hessian-vector products of E[Σ c] by double backprop of the DiCE surrogate."""

from __future__ import annotations

import pytest
import torch
from scg_cases import Case, D, fig11_4, fig11_5, fig11_5_discrete

from optexp import scg


def hvp(loss: torch.Tensor, theta: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    (g,) = torch.autograd.grad(loss, theta, create_graph=True)
    (hv,) = torch.autograd.grad((g * v).sum(), theta)
    return hv


def exact_hvp(case: Case, v: torch.Tensor) -> torch.Tensor:
    t = case.theta.detach().clone()
    H = torch.autograd.functional.hessian(case.exact, t)
    return (H.reshape(t.numel(), t.numel()) @ v.reshape(-1)).reshape(t.shape)


def test_magic_box_value_and_derivative() -> None:
    tau = torch.tensor(0.7, dtype=D, requires_grad=True)
    box = scg.magic_box(3 * tau)
    assert float(box.detach()) == 1.0
    (d1,) = torch.autograd.grad(box, tau, create_graph=True)
    (d2,) = torch.autograd.grad(d1, tau)
    assert float(d1.detach()) == pytest.approx(3.0) and float(d2) == pytest.approx(9.0)


@pytest.mark.parametrize("with_baseline", [False, True])
def test_dice_hvp_is_exact_in_expectation_discrete(with_baseline: bool) -> None:
    case = fig11_5_discrete()
    if with_baseline:
        case.graph.node("x1").baseline = scg.RunningAverage()
        case.graph.node("x1").baseline.value = 2.0  # type: ignore[union-attr]
    v = torch.tensor([0.6, -1.3], dtype=D)
    enum = scg.enumerate_graph(case.graph)
    got = hvp(enum.surrogate("dice"), case.theta, v)
    torch.testing.assert_close(got, exact_hvp(case, v), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("form", ["logprob", "ratio"])
def test_plain_surrogates_have_wrong_second_derivative(form: str) -> None:
    case = fig11_5_discrete()
    v = torch.tensor([0.6, -1.3], dtype=D)
    enum = scg.enumerate_graph(case.graph)
    wrong = hvp(enum.surrogate(form), case.theta, v)
    err = (wrong - exact_hvp(case, v)).abs().max()
    assert err > 0.05, err  # first derivatives agree (test_estimators); second do not


@pytest.mark.parametrize("build", [fig11_4, fig11_5], ids=lambda f: f.__name__)
def test_dice_hvp_continuous_within_4_stderr(build) -> None:  # type: ignore[no-untyped-def]
    # 200 independent batches of 200 samples: the batch HVPs are i.i.d., so their spread gives
    # the standard error of the mean.
    case = build()
    v = torch.tensor(1.0, dtype=D)
    target = exact_hvp(case, v)
    dice, plain = [], []
    for b in range(200):
        s = case.graph.sample(n=200, seed=b)
        dice.append(hvp(s.surrogate("dice"), case.theta, v))
        plain.append(hvp(s.replay().surrogate("logprob"), case.theta, v))
    d = scg.estimator_stats(torch.stack(dice))
    p = scg.estimator_stats(torch.stack(plain))
    assert abs(d.mean - target) < 4 * d.stderr, (d.mean, target, d.stderr)
    assert abs(p.mean - target) > 10 * p.stderr, (p.mean, target, p.stderr)


def test_dice_hvp_mixed_pathwise_and_score_within_4_stderr() -> None:
    # x = θ + ε (pathwise), y ~ Bern(σ(x)) (score function), f = y·x².
    # E(θ) = E_ε[σ(θ + ε)(θ + ε)²], by 80-point Gauss-Hermite quadrature (differentiable).
    import numpy as np
    from torch.distributions import Bernoulli, Normal

    nodes, w = np.polynomial.hermite_e.hermegauss(80)
    z = torch.tensor(nodes, dtype=D)
    wq = torch.tensor(w / np.sqrt(2 * np.pi), dtype=D)

    def exact(t: torch.Tensor) -> torch.Tensor:
        x = t + z
        return (wq * torch.sigmoid(x) * x**2).sum()

    th = torch.tensor(0.4, dtype=D, requires_grad=True)
    g = scg.Graph()
    t = g.input("theta", th)
    x = g.stochastic("x", lambda t: Normal(t, 1.0), t, reparam=True)
    y = g.stochastic("y", lambda x: Bernoulli(logits=x), x)
    g.cost("f", lambda y, x: y * x**2, y, x)
    target = torch.autograd.functional.hessian(exact, th.detach())
    v = torch.tensor(1.0, dtype=D)
    dice, plain = [], []
    for b in range(200):
        s = g.sample(n=200, seed=b)
        dice.append(hvp(s.surrogate("dice"), th, v))
        plain.append(hvp(s.replay().surrogate("logprob"), th, v))
    d = scg.estimator_stats(torch.stack(dice))
    p = scg.estimator_stats(torch.stack(plain))
    assert abs(d.mean - target) < 4 * d.stderr, (d.mean, target, d.stderr)
    assert abs(p.mean - target) > 10 * p.stderr, (p.mean, target, p.stderr)
