"""Issue 8, Theorem 2: a baseline is fixed by what is known when its node is sampled."""

from __future__ import annotations

import pytest
import torch
from scg_cases import D, fig11_5_discrete
from torch.distributions import Bernoulli, Normal

from optexp import scg


def _exact_grad(case) -> torch.Tensor:  # type: ignore[no-untyped-def]
    t = case.theta.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(case.exact(t), t)
    return g


def test_loo_is_exact_on_an_enumeration() -> None:
    # The leave-one-out mean must use the enumeration weights: before, the estimator's
    # expectation was N/(N−1) times the gradient (here 4/3 on the score terms).
    case = fig11_5_discrete()
    for name in ("x1", "x2"):
        case.graph.node(name).baseline = scg.BatchAverage()
    enum = scg.enumerate_graph(case.graph)
    (got,) = torch.autograd.grad(enum.surrogate(), case.theta)
    torch.testing.assert_close(got, _exact_grad(case), rtol=1e-10, atol=1e-12)
    assert enum.baseline_values["x1"].abs().min() > 0.1  # the baseline really is subtracted


def test_loo_on_a_draw_shared_by_all_samples_is_refused() -> None:
    # One draw x, n samples of y given x: leaving one y out does not leave x out (before: the
    # score term of x was exactly 0).
    th = torch.tensor(0.3, dtype=D, requires_grad=True)
    with scg.trace() as t:
        x = scg.sample("x", Normal(th, 1.0), baseline=scg.BatchAverage())
        y = scg.sample("y", Normal(x.expand(16), 1.0))
        scg.cost("f", (x - y) ** 2 + x)
    with pytest.raises(scg.BaselineError, match=r"node 'x': the leave-one-out baseline needs"):
        t.surrogate()


def _running_graph(base: scg.Baseline) -> tuple[scg.Graph, torch.Tensor]:
    th = torch.tensor([0.3, -0.2], dtype=D, requires_grad=True)
    g = scg.Graph()
    t = g.input("theta", th)
    x1 = g.stochastic("x1", lambda t: Normal(t[0], 1.0), t, baseline=base)
    x2 = g.stochastic("x2", lambda t: Normal(t[1], 1.0), t, baseline=base)
    g.cost("f1", lambda x: (x - 2.0) ** 2, x1)
    g.cost("f2", lambda x: (x + 1.0) ** 2, x2)
    return g, th


def test_surrogate_twice_on_one_sample_gives_the_same_gradient() -> None:
    # Before: the second call had updated the running average with this very sample (its
    # gradient mean was 0.0000 against an exact 0.4889 in the case).
    base = scg.RunningAverage(decay=0.0)
    base.value = 1.0
    g, th = _running_graph(base)
    s = g.sample(n=64, seed=0)
    (g1,) = torch.autograd.grad(s.surrogate(), th, retain_graph=True)
    (g2,) = torch.autograd.grad(s.surrogate(), th, retain_graph=True)
    (g3,) = torch.autograd.grad(s.surrogate("ratio"), th)
    torch.testing.assert_close(g2, g1, rtol=0, atol=0)
    torch.testing.assert_close(g3, g1, rtol=1e-12, atol=1e-12)
    # updated once per site, with this sample's Q̂ (decay 0: the last site's batch mean)
    assert base.value == pytest.approx(float(s.q_hat("x2").mean()))


def test_shared_running_average_does_not_see_the_current_sample() -> None:
    # Before: the second site's b was the first site's Q̂ mean of this same sample.
    base = scg.RunningAverage(decay=0.0)
    base.value = 1.0
    g, _ = _running_graph(base)
    s = g.sample(n=64, seed=0)
    s.surrogate()
    for site in ("x1", "x2"):
        torch.testing.assert_close(s.baseline_values[site], torch.full((64,), 1.0, dtype=D))


def test_baseline_state_is_taken_at_sampling_time() -> None:
    base = scg.RunningAverage(decay=0.5)
    base.value = 2.0
    g, _ = _running_graph(base)
    s1 = g.sample(n=32, seed=0)
    s2 = g.sample(n=32, seed=1)
    s1.surrogate()  # updates the average with s1's Q̂
    s2.surrogate()
    torch.testing.assert_close(s2.baseline_values["x1"], torch.full((32,), 2.0, dtype=D))


class _Identity(torch.nn.Module):
    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return u


def test_trace_baseline_inputs_are_copied_at_sampling_time() -> None:
    # Before: inputs were stored with .detach() (shared storage); writing Q̂ into them later
    # made b = Q̂ and the gradient exactly 0.
    th = torch.tensor(0.2, dtype=D, requires_grad=True)
    buf = torch.zeros(32, dtype=D)
    base = scg.LearnedBaseline(_Identity(), center=False)
    torch.manual_seed(0)
    with scg.trace() as t:
        x = scg.sample("x", Bernoulli(logits=th.expand(32)), baseline=base, baseline_inputs=(buf,))
        scg.cost("f", 3.0 * x + 1.0)
    buf.copy_(t.costs)  # after the trace: the baseline must still read zeros
    (got,) = torch.autograd.grad(t.surrogate(fit_baselines=False), th, retain_graph=True)
    rec = t.to_sample().stochastic["x"]
    (ref,) = torch.autograd.grad((rec.log_prob * t.costs).mean(), th)  # b = 0
    torch.testing.assert_close(got, ref)
    assert float(ref.abs()) > 0.1
