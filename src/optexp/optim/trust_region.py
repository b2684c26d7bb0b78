"""One trust-region step: CG direction, maximal step, KL-checked line search (sec. 3.12).

Solves, approximately, ``maximize L(θ) subject to D(θ_old, θ) ≤ δ`` for any objective ``L`` and
divergence ``D`` with ``D(θ_old, θ_old) = 0``: TRPO's policy step (Eq. 14/35), the value
function's step (Eq. 33-34) and the natural steps of the SCG optimizers all call this.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from optexp.networks import flat_params, set_flat_params
from optexp.optim.conjugate_gradient import conjugate_gradient


@dataclass(frozen=True)
class TrustRegionResult:
    """What one step did.

    Attributes:
        accepted: whether a step was taken (False: parameters are exactly θ_old).
        step_fraction: the accepted fraction of the maximal step β s (0 when rejected).
        line_search_steps: how many candidate steps were evaluated.
        expected_improvement: gᵀ(βs) at the accepted fraction, the linear model's prediction.
        improvement: L(θ_new) − L(θ_old) (0 when rejected).
        divergence: D(θ_old, θ_new) (0 when rejected).
        cg_residual: the final ‖b − As‖² of conjugate gradient.
        sAs: the quadratic form sᵀAs of the CG direction.
    """

    accepted: bool
    step_fraction: float
    line_search_steps: int
    expected_improvement: float
    improvement: float
    divergence: float
    cg_residual: float
    sAs: float


def trust_region_step(
    module: nn.Module,
    evaluate: Callable[[], tuple[Tensor, Tensor]],
    grad: Tensor,
    fvp: Callable[[Tensor], Tensor],
    max_divergence: float,
    cg_iters: int = 10,
    backtrack_ratio: float = 0.8,
    max_backtracks: int = 10,
) -> TrustRegionResult:
    """Take one constrained step on ``module``'s parameters in place.

    Args:
        module: holds θ; its parameters are read as θ_old and overwritten with θ_new.
        evaluate: returns (L(θ), D(θ_old, θ)) at the module's current parameters, from one
            forward pass (called under ``no_grad``).
        grad: g = ∇L(θ_old), flat ``[P]``.
        fvp: v -> A v, with A the Hessian of D at θ_old (plus damping).
        max_divergence: δ.
        cg_iters: conjugate-gradient iterations for s ≈ A⁻¹ g.
        backtrack_ratio: the line search multiplies the step by this each try.
        max_backtracks: the number of step sizes tried, the full step included.

    Returns:
        A :class:`TrustRegionResult`. A step that fails the search leaves θ = θ_old exactly.
    """
    if max_divergence <= 0:
        raise ValueError(f"max divergence δ must be > 0, got {max_divergence}")
    theta_old = flat_params(module)
    if not torch.isfinite(grad).all():
        raise FloatingPointError("the objective's gradient has non-finite entries")
    cg = conjugate_gradient(fvp, grad, iters=cg_iters)
    s = cg.x
    sAs = cg.xAx
    if not (sAs > 0 and math.isfinite(sAs)):
        return TrustRegionResult(False, 0.0, 0, 0.0, 0.0, 0.0, cg.residual, sAs)
    beta = math.sqrt(2.0 * max_divergence / sAs)  # β = sqrt(2δ / sᵀAs), sec. 3.12
    full_step = beta * s
    expected_full = float(grad @ full_step)
    with torch.no_grad():
        l_old = float(evaluate()[0])
    # Line search on L(θ) − X[D(θ_old, θ) ≤ δ] (sec. 3.12): shrink until L improves and D ≤ δ.
    for k in range(max_backtracks):
        frac = backtrack_ratio**k
        set_flat_params(module, theta_old + frac * full_step)
        with torch.no_grad():
            l_t, d_t = evaluate()
        l_new, d_new = float(l_t), float(d_t)
        improvement = l_new - l_old
        ok = math.isfinite(l_new) and math.isfinite(d_new) and d_new <= max_divergence
        if ok and improvement > 0:
            return TrustRegionResult(
                True, frac, k + 1, frac * expected_full, improvement, d_new, cg.residual, sAs
            )
    set_flat_params(module, theta_old)
    return TrustRegionResult(False, 0.0, max_backtracks, 0.0, 0.0, 0.0, cg.residual, sAs)
