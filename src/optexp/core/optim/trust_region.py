"""Step rules on a flat parameter vector: the trust-region step of sec. 3.12 and the fixed
natural-gradient step of sec. 3.7.

:func:`trust_region_step` solves, approximately, ``maximize L(θ) subject to D(θ_old, θ) ≤ δ`` for
any objective ``L`` and divergence ``D`` with ``D(θ_old, θ_old) = 0``: TRPO's policy step (Eq.
14/35), the value function's step (Eq. 33-34) and the natural steps of the SCG optimizers all call
it. :func:`natural_step` takes ``θ_old + (1/λ) A⁻¹ g`` with a fixed step size and no constraint,
the classic natural policy gradient [Kak02] that sec. 3.8.1 compares against.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from optexp.core.networks import flat_params, set_flat_params
from optexp.core.optim.conjugate_gradient import conjugate_gradient

BOUNDARY = 1.0 + 1e-9  # relative slack on D ≤ δ for floating-point rounding only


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
        cg_iterations: the CG iterations run.
        nonpositive_curvature: CG met a direction with pᵀAp ≤ 0 and stopped there.
    """

    accepted: bool
    step_fraction: float
    line_search_steps: int
    expected_improvement: float
    improvement: float
    divergence: float
    cg_residual: float
    sAs: float
    cg_iterations: int = 0
    nonpositive_curvature: bool = False


def trust_region_step(
    module: nn.Module,
    evaluate: Callable[[], tuple[Tensor, Tensor]],
    grad: Tensor,
    fvp: Callable[[Tensor], Tensor],
    max_divergence: float,
    cg_iters: int = 10,
    backtrack_ratio: float = 0.8,
    max_backtracks: int = 10,
    *,
    params: Sequence[Tensor] | None = None,
    step_scale: Callable[[Tensor], float] | None = None,
    objective_old: float | None = None,
) -> TrustRegionResult:
    """Take one constrained step on ``module``'s parameters in place.

    Args:
        module: holds θ; its trainable parameters (or ``params``) are read as θ_old and
            overwritten with θ_new. Frozen parameters (``requires_grad=False``) never move.
        evaluate: returns (L(θ), D(θ_old, θ)) at the module's current parameters, from one
            forward pass (called under ``no_grad``).
        grad: g = ∇L(θ_old), flat ``[P]`` over the same parameters.
        fvp: v -> A v, with A the Hessian of D at θ_old (plus damping).
        max_divergence: δ.
        cg_iters: conjugate-gradient iterations for s ≈ A⁻¹ g.
        backtrack_ratio: the line search multiplies the step by this each try.
        max_backtracks: the number of step sizes tried, the full step included.
        params: the parameters to move (default: the module's trainable ones).
        step_scale: s -> the quadratic form q(s) that the maximal step is scaled against,
            β = sqrt(2δ / q(s)); default sᵀAs. The max-KL variant passes max_n sᵀA_n s.
        objective_old: L(θ_old) if the caller has it (from the gradient's forward pass), to
            save the line search one forward pass; else ``evaluate()`` at θ_old.

    Returns:
        A :class:`TrustRegionResult`. A step that fails the search leaves θ = θ_old exactly.
    """
    if not max_divergence > 0 or not math.isfinite(max_divergence):
        raise ValueError(f"max divergence δ must be a finite number > 0, got {max_divergence}")
    theta_old = flat_params(module, params)
    if not torch.isfinite(grad).all():
        raise FloatingPointError("the objective's gradient has non-finite entries")
    cg = conjugate_gradient(fvp, grad, iters=cg_iters)
    s = cg.x
    sAs = cg.xAx if step_scale is None else float(step_scale(s))

    def rejected(steps: int) -> TrustRegionResult:
        set_flat_params(module, theta_old, params)
        return TrustRegionResult(
            False, 0.0, steps, 0.0, 0.0, 0.0, cg.residual, sAs, cg.iterations,
            cg.nonpositive_curvature,
        )  # fmt: skip

    if not (sAs > 0 and math.isfinite(sAs)):
        return rejected(0)
    beta = math.sqrt(2.0 * max_divergence / sAs)  # β = sqrt(2δ / sᵀAs), sec. 3.12
    full_step = beta * s
    expected_full = float(grad @ full_step)
    if objective_old is None:
        with torch.no_grad():
            objective_old = float(evaluate()[0])
    l_old = objective_old
    # Line search on L(θ) − X[D(θ_old, θ) ≤ δ] (sec. 3.12): shrink until L improves and D ≤ δ.
    for k in range(max_backtracks):
        frac = backtrack_ratio**k
        set_flat_params(module, theta_old + frac * full_step, params)
        with torch.no_grad():
            l_t, d_t = evaluate()
        l_new, d_new = float(l_t), float(d_t)
        improvement = l_new - l_old
        # D ≤ δ up to rounding: a full step on an exactly quadratic D lands on δ(1 ± 1e-15)
        ok = math.isfinite(l_new) and math.isfinite(d_new) and d_new <= max_divergence * BOUNDARY
        if ok and improvement > 0:
            return TrustRegionResult(
                True, frac, k + 1, frac * expected_full, improvement, d_new, cg.residual, sAs,
                cg.iterations, cg.nonpositive_curvature,
            )  # fmt: skip
    return rejected(max_backtracks)


def natural_step(
    module: nn.Module,
    evaluate: Callable[[], tuple[Tensor, Tensor]],
    grad: Tensor,
    fvp: Callable[[Tensor], Tensor],
    step_size: float,
    cg_iters: int = 10,
    *,
    params: Sequence[Tensor] | None = None,
    objective_old: float | None = None,
) -> TrustRegionResult:
    """θ_new = θ_old + (1/λ) A⁻¹ g (sec. 3.7), with ``step_size`` = 1/λ fixed: no constraint, no
    line search (the "natural gradient" of sec. 3.8.1, a fixed penalty coefficient λ).

    The step is always taken (unless CG finds no direction or it produces non-finite values);
    ``divergence`` reports D(θ_old, θ_new) so the effective step can be compared with TRPO's δ.
    """
    if not step_size > 0 or not math.isfinite(step_size):
        raise ValueError(f"natural-gradient step size must be a finite number > 0, got {step_size}")
    theta_old = flat_params(module, params)
    if not torch.isfinite(grad).all():
        raise FloatingPointError("the objective's gradient has non-finite entries")
    cg = conjugate_gradient(fvp, grad, iters=cg_iters)
    if objective_old is None:
        with torch.no_grad():
            objective_old = float(evaluate()[0])
    l_old = objective_old
    step = step_size * cg.x  # (1/λ) A⁻¹ g, sec. 3.7
    set_flat_params(module, theta_old + step, params)
    with torch.no_grad():
        l_t, d_t = evaluate()
    l_new, d_new = float(l_t), float(d_t)
    if not (math.isfinite(l_new) and math.isfinite(d_new)) or cg.iterations == 0:
        set_flat_params(module, theta_old, params)
        return TrustRegionResult(
            False, 0.0, 1, 0.0, 0.0, 0.0, cg.residual, cg.xAx, cg.iterations,
            cg.nonpositive_curvature,
        )  # fmt: skip
    return TrustRegionResult(
        True, 1.0, 1, float(grad @ step), l_new - l_old, d_new, cg.residual, cg.xAx,
        cg.iterations, cg.nonpositive_curvature,
    )  # fmt: skip
