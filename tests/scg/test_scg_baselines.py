"""Theorem 2: baselines of non-influenced nodes keep the mean and cut the variance."""

from __future__ import annotations

import pytest
import torch
from scg_cases import D, fig11_5_discrete
from torch.distributions import Normal

from optexp import scg

N = 40_000


class Quadratic(torch.nn.Module):
    """b(u) = w · [1, u, u²]."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(2, 1).double()

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return self.lin(torch.stack([u, u**2], -1))[:, 0]


def shifted_cost_graph(baseline):  # type: ignore[no-untyped-def]
    """x ~ N(θ, 1), f = (x − 3)² + 10: E = (θ − 3)² + 11, ∂E/∂θ = 2(θ − 3)."""
    th = torch.tensor(0.5, dtype=D, requires_grad=True)
    g = scg.Graph()
    t = g.input("theta", th)
    x = g.stochastic("x", lambda t: Normal(t, 1.0), t, baseline=baseline)
    g.cost("f", lambda x: (x - 3.0) ** 2 + 10.0, x)
    return g, th, 2 * (0.5 - 3.0)


def context_graph(baseline_for_x):  # type: ignore[no-untyped-def]
    """u ~ N(0, 1), x ~ N(θ + u, 1), f = (x + 4u)²: E = θ² + 26, ∂E/∂θ = 2θ."""
    th = torch.tensor(0.5, dtype=D, requires_grad=True)
    g = scg.Graph()
    t = g.input("theta", th)
    u = g.stochastic("u", lambda: Normal(torch.tensor(0.0, dtype=D), 1.0))
    x = g.stochastic("x", lambda t, u: Normal(t + u, 1.0), t, u, baseline=baseline_for_x)
    g.cost("f", lambda x, u: (x + 4 * u) ** 2, x, u)
    return g, th, 2 * 0.5


def grad_stats(g: scg.Graph, th: torch.Tensor, seed: int, baselines: bool = True):  # type: ignore[no-untyped-def]
    s = g.sample(n=N, seed=seed)
    per = s.surrogate(baselines=baselines, reduction="none")
    return scg.estimator_stats(scg.per_sample_gradients(per, th))


@pytest.mark.parametrize("kind", ["running", "loo"])
def test_constant_baselines_keep_mean_and_cut_variance(kind: str) -> None:
    g, th, target = shifted_cost_graph(kind)
    for i in range(20):  # warm the running average on earlier batches
        g.sample(n=1000, seed=100 + i).surrogate()
    with_b = grad_stats(g, th, seed=7)
    without = grad_stats(g, th, seed=7, baselines=False)
    assert abs(with_b.mean - target) < 4 * with_b.stderr
    assert abs(without.mean - target) < 4 * without.stderr
    ratio = float(with_b.var / without.var)
    print(f"{kind} baseline: variance ratio {ratio:.4f}")
    # Measured here: running 0.145, loo 0.144 (the mean E[f] = 17.25 dominates the variance).
    assert ratio < 0.2


def test_learned_baseline_fit_by_regression_keeps_mean_cuts_variance() -> None:
    torch.manual_seed(0)
    base = scg.LearnedBaseline(Quadratic(), "u", center=False)
    g, th, target = context_graph(base)
    opt = torch.optim.Adam(base.module.parameters(), lr=0.3)
    for i in range(400):  # regression onto Q̂_x; θ is held fixed
        opt.zero_grad()
        g.sample(n=256, seed=1000 + i).surrogate().backward()
        opt.step()
    th.grad = None
    with_b = grad_stats(g, th, seed=11)
    without = grad_stats(g, th, seed=11, baselines=False)
    assert abs(with_b.mean - target) < 4 * with_b.stderr
    assert abs(without.mean - target) < 4 * without.stderr
    ratio = float(with_b.var / without.var)
    print(f"learned baseline: variance ratio {ratio:.4f}")
    # The best b(u) = E[Q̂ | u] gives E[ε²(2mε + ε² − 1)²] / E[ε²(m + ε)⁴] ≈ 313 / 2382 = 0.13.
    assert ratio < 0.2


def test_baselines_are_exactly_unbiased_on_enumeration() -> None:
    # Theorem 2 exactly: E[∇L] with baselines equals ∇E, for a learned b(x1) on x2 and a
    # nonzero running average on x1.
    case = fig11_5_discrete()
    g = case.graph
    g.node("x1").baseline = scg.RunningAverage()
    g.node("x1").baseline.value = 1.7  # type: ignore[union-attr]
    lin = torch.nn.Linear(1, 1).double()
    torch.nn.init.constant_(lin.weight, 2.5)
    torch.nn.init.constant_(lin.bias, -0.7)
    g.node("x2").baseline = scg.LearnedBaseline(lin, "x1", center=False)

    class Wrap(torch.nn.Module):
        def forward(self, x1: torch.Tensor) -> torch.Tensor:
            return lin(x1[:, None])[:, 0]

    g.node("x2").baseline.module = Wrap()  # type: ignore[union-attr]
    enum = scg.enumerate_graph(g)
    (got,) = torch.autograd.grad(enum.surrogate(fit_baselines=False), case.theta)
    t = case.theta.detach().clone().requires_grad_(True)
    (ref,) = torch.autograd.grad(case.exact(t), t)
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-12)
    assert enum.baseline_values["x2"].unique().numel() == 2  # b really depends on x1


def test_learned_baseline_refuses_influenced_inputs() -> None:
    base = scg.LearnedBaseline(Quadratic(), "f")
    g, _, _ = context_graph(base)
    with pytest.raises(scg.BaselineError, match=r"baseline of 'x' reads 'f'.*NONINFLUENCED"):
        g.sample(n=4)
    base2 = scg.LearnedBaseline(Quadratic(), "x")
    g2, _, _ = context_graph(base2)
    with pytest.raises(scg.BaselineError, match="reads 'x'"):
        g2.sample(n=4)


def test_bad_baseline_specs() -> None:
    with pytest.raises(scg.BaselineError, match="baseline 'mean' is not known"):
        shifted_cost_graph("mean")
    with pytest.raises(scg.BaselineError, match=r"decay=1\.5"):
        scg.RunningAverage(decay=1.5)
    with pytest.raises(scg.BaselineError, match=r"not a torch\.nn\.Module"):
        scg.LearnedBaseline(lambda u: u)  # type: ignore[arg-type]
