"""The trust-region step: β = sqrt(2δ/sᵀAs), the KL-checked line search, restore on failure."""

import math

import pytest
import torch
from torch import nn

from optexp.core.networks import flat_params, set_flat_params
from optexp.core.optim.trust_region import trust_region_step


class Vec(nn.Module):
    def __init__(self, n):
        super().__init__()
        self.x = nn.Parameter(torch.zeros(n, dtype=torch.float64))


def test_full_step_lands_on_quadratic_boundary():
    """Linear objective gᵀx, quadratic divergence ½xᵀAx: the first try is exactly on D = δ and
    equals β A⁻¹g."""
    g = torch.Generator().manual_seed(0)
    Q = torch.randn(5, 5, generator=g, dtype=torch.float64)
    A = Q @ Q.T + torch.eye(5, dtype=torch.float64)
    b = torch.randn(5, generator=g, dtype=torch.float64)
    m = Vec(5)
    res = trust_region_step(
        m, lambda: (b @ m.x, 0.5 * m.x @ A @ m.x), b, lambda v: A @ v, 0.02, cg_iters=20
    )
    s = torch.linalg.solve(A, b)
    beta = math.sqrt(2 * 0.02 / float(s @ A @ s))
    assert res.accepted and res.line_search_steps == 1 and res.step_fraction == 1.0
    torch.testing.assert_close(m.x.detach(), beta * s, rtol=1e-6, atol=1e-9)
    assert res.divergence == pytest.approx(0.02, rel=1e-6)


def test_line_search_shrinks_until_divergence_satisfied():
    """A divergence 8× steeper than its quadratic model forces backtracking; the accepted
    step satisfies D ≤ δ."""
    A = torch.eye(3, dtype=torch.float64)
    b = torch.ones(3, dtype=torch.float64)
    m = Vec(3)
    res = trust_region_step(
        m,
        lambda: (b @ m.x, 4.0 * m.x @ m.x),
        b,
        lambda v: A @ v,
        0.01,
        backtrack_ratio=0.8,
        max_backtracks=15,
    )
    # s = b, β = sqrt(2δ/‖b‖²), D(f β b) = 8 f² δ: the first f = 0.8^k with 8 f² ≤ 1 is k = 5
    assert res.accepted and res.line_search_steps == 6
    assert res.step_fraction == pytest.approx(0.8**5)
    beta = math.sqrt(2 * 0.01 / 3.0)
    torch.testing.assert_close(m.x.detach(), 0.8**5 * beta * b)


def test_failed_search_restores_parameters_exactly():
    m = Vec(4)
    with torch.no_grad():
        m.x.copy_(torch.tensor([0.1, -0.2, 0.3, 0.4], dtype=torch.float64))
    before = flat_params(m).clone()
    b = torch.ones(4, dtype=torch.float64)
    # the objective never improves along the step: the search must give up and restore θ_old
    res = trust_region_step(
        m, lambda: (-(m.x - before).pow(2).sum(), 0.0 * m.x.sum()), b, lambda v: v, 0.01
    )
    assert not res.accepted
    assert torch.equal(flat_params(m), before)


def test_set_flat_params_rejects_wrong_size():
    with pytest.raises(ValueError, match="entries"):
        set_flat_params(Vec(3), torch.zeros(4, dtype=torch.float64))
