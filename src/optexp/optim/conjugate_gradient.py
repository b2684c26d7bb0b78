"""Conjugate gradient for A x = b given only products v -> A v (sec. 3.12)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class CGResult:
    """Solution ``x [P]``, its quadratic form ``xᵀAx`` and the final residual norm ‖b − Ax‖²."""

    x: Tensor
    xAx: float
    residual: float
    iterations: int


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
        residual_tol: stop when ‖r‖² falls below this.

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
    # xᵀAx = xᵀb − xᵀr for the current iterate (since r = b − Ax).
    it = 0
    for it in range(1, iters + 1):
        if rr < residual_tol:
            it -= 1
            break
        Ap = Avp(p).detach()
        pAp = float(p @ Ap)
        if pAp <= 0.0:
            raise FloatingPointError(
                f"conjugate gradient met pᵀAp = {pAp:.3g} <= 0: the matrix is not positive "
                "definite (add damping or check the Fisher-vector product)"
            )
        alpha = rr / pAp
        x = x + alpha * p
        r = r - alpha * Ap
        rr_new = float(r @ r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    xAx = float(x @ b - x @ r)
    return CGResult(x=x, xAx=xAx, residual=rr, iterations=it)
