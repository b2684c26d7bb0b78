"""Fisher-vector products v -> A v for the mean KL of a policy (sec. 3.12.1).

Two constructions, both returning ``A v + damping · v`` for a flat vector ``v [P]``:

* :func:`analytic_fvp` — Eq. (21): A = Jᵀ M J with J = ∂μ/∂θ. J v by tangent propagation
  (computed with the double-vjp identity, which was 2× faster here than ``torch.func.jvp``
  for policy-sized networks), M analytic in μ-space, Jᵀ by backpropagation.
* :func:`kl_hessian_fvp` — the Hessian of the mean KL by double backprop ([WN99] ch. 8): slightly
  more work, since it does not drop Eq. (21)'s second term (zero at θ = θ_old anyway).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from optexp.networks import flat_grad

FVP = Callable[[Tensor], Tensor]


def subsample_indices(n: int, fraction: float, generator: torch.Generator | None) -> Tensor | None:
    """Indices of a random ``fraction`` of ``n`` samples (sec. 3.12.1: 10% suffices), or None.

    At least one sample is always kept.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fvp_subsample must be in (0, 1], got {fraction}")
    if fraction >= 1.0:
        return None
    m = max(1, round(fraction * n))
    return torch.randperm(n, generator=generator)[:m]


def _split(v: Tensor, like: list[Tensor]) -> list[Tensor]:
    out, i = [], 0
    for p in like:
        out.append(v[i : i + p.numel()].view_as(p))
        i += p.numel()
    return out


def _flatten(ts: tuple[Tensor, ...]) -> Tensor:
    return torch.cat([t.reshape(-1) for t in ts])


def analytic_fvp(policy: nn.Module, obs: Tensor, damping: float = 0.1) -> FVP:
    """Eq. (21): ``v -> Jᵀ M J v / B + damping·v`` on the states ``obs [B, obs_dim]``.

    The network is evaluated once. J v (tangent propagation, the R-op) is computed in reverse
    mode by the double-vjp identity J v = ∂/∂u [(Jᵀu)·v]; Jᵀ(M J v) is one backpropagation; M is
    analytic in μ-space. No second derivatives of μ enter, unlike :func:`kl_hessian_fvp`.
    """
    params = [p for p in policy.parameters() if p.requires_grad]
    dist = policy(obs)
    mu = dist.params
    with torch.no_grad():
        dist_old = dist.detach()
    u = tuple(torch.zeros_like(m, requires_grad=True) for m in mu)
    Jt_u = torch.autograd.grad(mu, params, grad_outputs=u, create_graph=True)
    n = obs.shape[0]

    def fvp(v: Tensor) -> Tensor:
        vs = _split(v, params)
        dot = sum((a * b).sum() for a, b in zip(Jt_u, vs, strict=True))
        Jv = torch.autograd.grad(dot, u, retain_graph=True)  # J v
        MJv = dist_old.fisher_product(Jv)  # M in μ-space, analytic (sec. 3.12.1)
        JtMJv = torch.autograd.grad(
            mu, params, grad_outputs=tuple(t / n for t in MJv), retain_graph=True
        )  # Jᵀ (M J v)
        return _flatten(JtMJv) + damping * v

    return fvp


def kl_hessian_fvp(policy: nn.Module, obs: Tensor, damping: float = 0.1) -> FVP:
    """``v -> ∇²_θ mean KL(π_old ‖ π_θ) v + damping·v`` by double backprop (sec. 3.12.1)."""
    params = [p for p in policy.parameters() if p.requires_grad]
    dist = policy(obs)
    kl = dist.detach().kl(dist).mean()
    g = flat_grad(kl, params, create_graph=True)

    def fvp(v: Tensor) -> Tensor:
        return flat_grad(g @ v, params, retain_graph=True) + damping * v

    return fvp
