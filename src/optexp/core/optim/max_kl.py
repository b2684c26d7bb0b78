"""Eq. (13)'s constraint solved exactly for small policies: the step that maximizes the linear
model gᵀs subject to a quadratic KL model at *every* state, ½ sᵀB_n s ≤ δ with B_n = A_n + dI
for n = 1..N (A_n the Hessian of state n's KL, d TRPO's damping).

The gain of the step β s is largest when s minimizes F(s) = max_n sᵀB_n s on the hyperplane
gᵀs = 1 (then β = sqrt(2δ / F(s)) and the gain is β). That is a convex program in P − 1
variables; we solve its epigraph form, min t s.t. sᵀB_n s ≤ t, by a log-barrier interior-point
method (Newton's method on τt − Σ_n log(t − sᵀB_n s) for growing τ; each Newton step costs
O(N·P²)). Its central points give the dual too: μ_n = 1/(τ(t − sᵀB_n s)) sums to 1 and
s ∝ M_μ⁻¹ g with M_μ = Σ_n μ_n B_n, so the weights μ turn the solve into TRPO's usual one with
A := M_μ. Weak duality certifies the answer: for any weights w on the simplex,
sqrt(2δ gᵀM_w⁻¹g) bounds the gain from above, and the returned direction's gain over that bound
(``optimality``) is ≥ 1 − tol. Uniform weights give the mean-KL step of Eq. (14).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True, kw_only=True)
class MaxKLSolution:
    """The max-KL trust region's solution, primal and dual.

    Attributes:
        weights: ``[N]`` dual weights μ on the simplex (the normalized multipliers).
        matrix: ``[P, P]`` M_μ = Σ_n μ_n (A_n + dI) (float64).
        direction: ``[P]`` x = M_μ⁻¹ g; the step is a positive multiple of it.
        optimality: the gain of x's maximal step over the dual bound at μ, in (0, 1].
        iterations: Newton steps taken.
    """

    weights: Tensor
    matrix: Tensor
    direction: Tensor
    optimality: float
    iterations: int


def certificate(b: Tensor, g: Tensor, w: Tensor) -> tuple[Tensor, Tensor, Tensor, float]:
    """(M_w, x = M_w⁻¹g, q_n = xᵀB_n x ``[N]``, gain of x's maximal step / dual bound at w)
    for ``b`` = [N, P, P]."""
    m = torch.einsum("n,npq->pq", w, b)
    x = torch.linalg.solve(m, g)
    q = torch.einsum("p,npq,q->n", x, b, x)
    return m, x, q, math.sqrt(max(float(g @ x), 0.0) / float(q.max()))


def max_kl_direction(
    a: Tensor, g: Tensor, *, damping: float, tol: float = 1e-4, max_newton: int = 2000
) -> MaxKLSolution:
    """Solve max gᵀs s.t. ½ sᵀ(A_n + dI)s ≤ δ for all n, up to the scale δ sets.

    The optimum's dual weights sit on few states (at most P(P+1)/2), so the barrier method runs
    on a working set of states (column generation): start with the 2P states of largest KL
    along the mean-KL direction, solve, add the P most violated states, until no state's model
    exceeds the working set's maximum by more than tol. The certificate is then global.

    Args:
        a: ``[N, P, P]`` the per-state KL Hessians A_n at θ_old (symmetric PSD).
        g: ``[P]`` the surrogate's gradient (nonzero).
        damping: d ≥ 0 added to every A_n.
        tol: the returned ``optimality`` is ≥ 1 − tol (checked: RuntimeError otherwise).
        max_newton: Newton steps at most, over all rounds (a RuntimeError beyond).
    """
    if a.ndim != 3 or a.shape[1] != a.shape[2] or a.shape[2] != g.shape[0]:
        shapes = f"{tuple(a.shape)} and {tuple(g.shape)}"
        raise ValueError(f"per-state matrices and gradient do not fit: {shapes}")
    b = a.to(torch.float64) + damping * torch.eye(a.shape[1], dtype=torch.float64)
    g = g.to(torch.float64)
    n, p = b.shape[0], b.shape[1]
    if not float(g @ g) > 0:
        raise ValueError("the gradient is zero: there is no ascent direction to constrain")
    x = torch.linalg.solve(b.mean(0), g)  # the mean-KL direction (Eq. 14)
    q = torch.einsum("p,npq,q->n", x, b, x)
    work = torch.argsort(q, descending=True)[: min(n, 2 * p)]
    steps = 0
    while True:
        w_work, k = _barrier(b[work], g, tol=tol, max_newton=max_newton - steps)
        steps += k
        w = torch.zeros(n, dtype=torch.float64)
        w[work] = w_work
        m, x, q, ratio = certificate(b, g, w)
        inside = float(q[work].max())
        outside = torch.ones(n, dtype=torch.bool)
        outside[work] = False
        if not bool(outside.any()) or float(q[outside].max()) <= inside * (1 + tol):
            break
        cand = torch.nonzero(outside & (q > inside)).squeeze(1)
        new = cand[torch.argsort(q[cand], descending=True)[:p]]
        work = torch.cat([work, new])
    if ratio < 1 - tol:
        raise RuntimeError(f"max-KL step not certified: optimality {ratio:.6f} < 1 − {tol:g}")
    return MaxKLSolution(weights=w, matrix=m, direction=x, optimality=ratio, iterations=steps)


def _barrier(b: Tensor, g: Tensor, *, tol: float, max_newton: int) -> tuple[Tensor, int]:
    """The dual weights ``[N]`` of min max_n sᵀB_n s on gᵀs = 1, by the barrier method, and
    the Newton steps taken."""
    n, p = b.shape[0], b.shape[1]
    gg = float(g @ g)
    # s = s0 + Z y on the hyperplane gᵀs = 1; Z an orthonormal basis of g's complement
    s0 = g / gg
    q_full, _ = torch.linalg.qr(torch.cat([g[:, None], torch.eye(p, dtype=g.dtype)], 1))
    z = q_full[:, 1:p]
    y = torch.zeros(p - 1, dtype=torch.float64)

    def quad(s: Tensor) -> Tensor:
        return torch.einsum("p,npq,q->n", s, b, s)

    t = 1.01 * float(quad(s0).max()) + 1e-300
    tau = n / t
    steps = 0
    while True:
        # centering: Newton on φ(y, t) = τt − Σ log c_n, c_n = t − sᵀB_n s
        for _ in range(100):
            s = s0 + z @ y
            bs = torch.einsum("npq,q->np", b, s)  # [N, P]
            c = t - (bs * s).sum(1)
            inv = 1.0 / c
            dy = -2.0 * (bs @ z)  # [N, P-1]: ∇_y c_n
            grad = torch.cat([(inv[:, None] * -dy).sum(0), torch.tensor([tau - inv.sum()])])
            jac = torch.cat([dy, torch.ones(n, 1, dtype=torch.float64)], 1)  # ∇c_n
            hess = (jac * (inv**2)[:, None]).T @ jac
            hess[: p - 1, : p - 1] += 2.0 * z.T @ torch.einsum("n,npq->pq", inv, b) @ z
            step = -torch.linalg.solve(hess, grad)
            decrement = float(-(grad @ step))
            if decrement / 2 <= 1e-10:
                break
            # backtracking that stays strictly feasible and decreases φ
            phi = tau * t - float(torch.log(c).sum())
            alpha = 1.0
            while True:
                y2, t2 = y + alpha * step[:-1], t + alpha * float(step[-1])
                c2 = t2 - quad(s0 + z @ y2)
                if bool((c2 > 0).all()):
                    phi2 = tau * t2 - float(torch.log(c2).sum())
                    if phi2 <= phi - 0.25 * alpha * decrement:
                        break
                alpha *= 0.5
                if alpha < 1e-14:
                    break
            y, t = y2, t2
            steps += 1
            if steps > max_newton:
                raise RuntimeError(f"max-KL barrier method did not converge in {max_newton} steps")
        if n / (tau * t) <= tol / 4:
            break
        tau *= 10.0
    s = s0 + z @ y
    c = t - quad(s)
    w = 1.0 / (tau * c)
    return w / w.sum(), steps  # Σ μ_n = 1 at a central point; renormalize the rounding
