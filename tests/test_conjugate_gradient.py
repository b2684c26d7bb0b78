import pytest
import torch

from optexp.core.optim.conjugate_gradient import conjugate_gradient


def _spd(n, seed):
    g = torch.Generator().manual_seed(seed)
    Q = torch.randn(n, n, generator=g, dtype=torch.float64)
    return Q @ Q.T + 0.5 * torch.eye(n, dtype=torch.float64), torch.randn(
        n, generator=g, dtype=torch.float64
    )


def test_cg_matches_direct_solve():
    A, b = _spd(12, 0)
    res = conjugate_gradient(lambda v: A @ v, b, iters=50, residual_tol=1e-24)
    x = torch.linalg.solve(A, b)
    torch.testing.assert_close(res.x, x, rtol=1e-8, atol=1e-8)
    assert res.xAx == pytest.approx(float(x @ A @ x), rel=1e-8)


def test_cg_exact_in_n_steps():
    A, b = _spd(6, 1)
    res = conjugate_gradient(lambda v: A @ v, b, iters=6, residual_tol=0.0)
    torch.testing.assert_close(res.x, torch.linalg.solve(A, b), rtol=1e-6, atol=1e-6)


def test_cg_few_iterations_reports_quadratic_form():
    A, b = _spd(20, 2)
    res = conjugate_gradient(lambda v: A @ v, b, iters=3)
    assert res.iterations == 3
    assert res.xAx == pytest.approx(float(res.x @ A @ res.x), rel=1e-9)


def test_cg_reports_nonpositive_curvature_and_keeps_last_iterate():
    """pᵀAp ≤ 0 stops CG with the flag set and the iterate before it (here: none, x = 0)."""
    A = torch.diag(torch.tensor([1.0, -1.0], dtype=torch.float64))
    res = conjugate_gradient(lambda v: A @ v, torch.tensor([0.0, 1.0], dtype=torch.float64))
    assert res.nonpositive_curvature and res.iterations == 0
    assert torch.equal(res.x, torch.zeros(2, dtype=torch.float64))
    # a first direction with positive curvature is kept: b = (1, 1) takes one step first?
    # pᵀAp = 1 − 1 = 0 at p = b, so it also stops at once; b = (2, 1): pᵀAp = 3 > 0
    res = conjugate_gradient(lambda v: A @ v, torch.tensor([2.0, 1.0], dtype=torch.float64))
    assert res.nonpositive_curvature and res.iterations == 1
    assert float(res.x.abs().sum()) > 0


def test_cg_tolerance_is_relative_to_the_gradient():
    """A tiny right-hand side (small unnormalized advantages) is solved like a large one."""
    A, b = _spd(8, 3)
    big = conjugate_gradient(lambda v: A @ v, b, iters=8)
    small = conjugate_gradient(lambda v: A @ v, 1e-7 * b, iters=8)
    assert small.iterations == big.iterations > 0
    torch.testing.assert_close(small.x, 1e-7 * big.x, rtol=1e-6, atol=0)
