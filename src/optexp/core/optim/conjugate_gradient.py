"""Conjugate gradient for A x = b given only products v -> A v (sec. 3.12)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class CGResult:
    """Solution ``x [P]``, its quadratic form ``xᵀAx`` and the final residual norm ‖b − Ax‖².

    ``nonpositive_curvature`` is True when a direction with pᵀAp ≤ 0 stopped the iteration (the
    matrix is not positive definite there); ``x`` is then the last iterate before it.
    """

    x: Tensor
    xAx: float
    residual: float
    iterations: int
    nonpositive_curvature: bool = False


def conjugate_gradient(
    Avp: Callable[[Tensor], Tensor],
    b: Tensor,
    iters: int = 10,
    residual_tol: float = 1e-10,
) -> CGResult:
    """Approximately solve ``A x = b`` for symmetric positive-definite ``A`` (sec. 3.12).

    Args:
        Avp: the matrix-vector product ``v [P] -> A v [P]``.
        b: right-hand side ``[P]``.
        iters: maximum number of iterations ``k`` (the thesis uses 10).
        residual_tol: stop when ‖r‖² < residual_tol · ‖b‖² (relative, so the stopping rule
            does not depend on the scale of the gradient: small advantages without
            normalization must not stop CG before its first iteration).

    Returns:
        A :class:`CGResult`; ``xAx`` comes for free from the iterates, so the step length
        β = sqrt(2δ / sᵀAs) needs no extra product.
    """
    if iters < 1:
        raise ValueError(f"cg iters must be >= 1, got {iters}")
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = float(r @ r)
    tol = residual_tol * rr
    # xᵀAx = xᵀb − xᵀr for the current iterate (since r = b − Ax).
    it = 0
    bad = False
    for it in range(1, iters + 1):
        if rr <= tol:
            it -= 1
            break
        Ap = Avp(p).detach()
        pAp = float(p @ Ap)
        if not pAp > 0.0:  # also catches NaN
            bad = True
            it -= 1
            break
        alpha = rr / pAp
        # in place, each product rounded before the sum as in x + αp (no fused multiply-add)
        x.add_(torch.mul(p, alpha))
        r.sub_(torch.mul(Ap, alpha))
        rr_new = float(r @ r)
        p = p.mul(rr_new / rr).add_(r)  # r + βp: a new p, since Avp may keep the one it saw
        rr = rr_new
    xAx = float(x @ b - x @ r)
    return CGResult(x=x, xAx=xAx, residual=rr, iterations=it, nonpositive_curvature=bad)
