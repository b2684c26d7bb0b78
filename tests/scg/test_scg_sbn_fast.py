"""The fast SBN model code of ``benchmarks/scg/sbn_fast.py`` is the same estimator as NVIL's.

On the same draws (the score-function nodes fixed to one sample) the surrogate's value and
gradient equal those of ``examples/nvil.py``'s graph, with and without baselines, one and two
layers; and ``UniformBernoulli`` draws from Bernoulli(p) (4 standard errors).
"""

from __future__ import annotations

import os
import sys

import pytest
import torch

from optexp.scg.execute import run_graph

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "benchmarks", "scg"))
sys.path.insert(0, os.path.join(HERE, "..", "..", "examples"))

from nvil import SBN, BaselineMLP, build_graph  # noqa: E402
from sbn_fast import (  # noqa: E402
    FastNVILTrainer,
    HandFastNVIL,
    UniformBernoulli,
    build_fast_graph,
    log_bernoulli,
)


def _grads(model: SBN, nets: list[BaselineMLP] | None, graph, fixed) -> tuple[float, list]:  # type: ignore[no-untyped-def]
    s = run_graph(graph, n=None, seed=None, fixed=fixed)
    params = list(model.parameters()) + ([p for n in nets for p in n.parameters()] if nets else [])
    loss = s.surrogate()
    gs = torch.autograd.grad(loss, params, allow_unused=True)
    return float(loss.detach()), [
        torch.zeros_like(p) if g is None else g for p, g in zip(params, gs, strict=True)
    ]


@pytest.mark.parametrize("sizes", [(784, 200), (784, 200, 200)])
@pytest.mark.parametrize("use_b", [False, True])
def test_fast_graph_has_nvil_gradient(sizes: tuple[int, ...], use_b: bool) -> None:
    torch.manual_seed(0)
    x = (torch.rand(100, 784) < 0.3).float()
    model = SBN(sizes, data_mean=x.mean(0))
    with torch.no_grad():  # away from the initialization, so every term matters
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    nets = [BaselineMLP(sizes[k - 1]) for k in range(1, len(sizes))] if use_b else None
    ref, _ = build_graph(model, x, nets)
    fast, _ = build_fast_graph(model, x, nets)
    for _ in range(2):  # the second sample uses the running averages the first one updated
        draw = run_graph(fast, n=None, seed=None)
        fixed = {k: r.value for k, r in draw.stochastic.items()}
        v_ref, g_ref = _grads(model, nets, ref, fixed)
        v_fast, g_fast = _grads(model, nets, fast, fixed)
        assert v_fast == pytest.approx(v_ref, rel=1e-5)
        for a, b in zip(g_fast, g_ref, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_uniform_bernoulli_draws_bernoulli() -> None:
    torch.manual_seed(0)
    p = torch.tensor([0.0, 1e-3, 0.3, 0.5, 0.97, 1.0])
    n = 200_000
    draws = UniformBernoulli(probs=p).sample((n,))
    assert set(draws.unique().tolist()) <= {0.0, 1.0}
    se = (p * (1 - p) / n).sqrt()
    assert bool(((draws.mean(0) - p).abs() <= 4 * se + 1e-7).all())
    lg = torch.randn(3)
    v = torch.tensor([1.0, 0.0, 1.0])
    ref = torch.distributions.Bernoulli(logits=lg).log_prob(v)
    torch.testing.assert_close(UniformBernoulli(logits=lg).log_prob(v), ref)


def test_log_bernoulli_value_and_gradient_against_closed_form() -> None:
    """Σ_j v_j l_j − log(1 + e^{l_j}), its gradient v − σ(l) and second derivative, float64."""
    torch.manual_seed(2)
    lg = (3 * torch.randn(5, 7, dtype=torch.float64)).requires_grad_()
    v = (torch.rand(5, 7, dtype=torch.float64) < 0.4).double()
    out = log_bernoulli(lg, v)
    ref = (v * lg - torch.log1p(torch.exp(lg))).sum(-1)
    torch.testing.assert_close(out, ref)
    w = torch.randn(5, dtype=torch.float64)
    (g,) = torch.autograd.grad((out * w).sum(), lg)
    torch.testing.assert_close(g, (v - torch.sigmoid(lg)) * w[:, None])
    (g1,) = torch.autograd.grad(log_bernoulli(lg, v).sum(), lg, create_graph=True)
    (h,) = torch.autograd.grad((g1 * w[:, None]).sum(), lg)  # ∂²/∂l²: −σ(l)(1 − σ(l))
    sig = torch.sigmoid(lg)
    torch.testing.assert_close(h, -sig * (1 - sig) * w[:, None])


@pytest.mark.parametrize("sizes", [(784, 200), (784, 200, 200)])
def test_hand_written_floor_is_the_same_estimator(sizes: tuple[int, ...]) -> None:
    torch.manual_seed(1)
    x = (torch.rand(50, 784) < 0.3).float()
    model = SBN(sizes, data_mean=x.mean(0))
    params = list(model.parameters())
    ours = FastNVILTrainer(model, use_baselines=False)
    ours.graph.set_value("x", x)
    torch.manual_seed(5)
    s = ours.graph.sample()
    loss_ours = s.surrogate()
    g_ours = torch.autograd.grad(loss_ours, params)
    torch.manual_seed(5)  # the same uniforms: the same draws
    loss_hand, total = HandFastNVIL(model).loss(x)
    g_hand = torch.autograd.grad(loss_hand, params)
    torch.testing.assert_close(total, s.costs.detach())
    assert float(loss_hand.detach()) == pytest.approx(float(loss_ours.detach()), rel=1e-5)
    for a, b in zip(g_hand, g_ours, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
