"""Fisher-vector products v -> A v for the mean KL of a policy (sec. 3.12.1).

Two constructions, both returning ``A v + damping · v`` for a flat vector ``v [P]``:

* :func:`analytic_fvp` — Eq. (21): A = Jᵀ M J with J = ∂μ/∂θ. J v by forward-mode autodiff
  (tangent propagation), M analytic in μ-space, Jᵀ by reverse mode (backpropagation).
* :func:`kl_hessian_fvp` — the Hessian of the mean KL by double backprop ([WN99] ch. 8): slightly
  more work, since it does not drop Eq. (21)'s second term (zero at θ = θ_old anyway).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn
from torch.func import functional_call, jvp, vjp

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


def _unflatten(v: Tensor, like: dict[str, Tensor]) -> dict[str, Tensor]:
    out, i = {}, 0
    for k, p in like.items():
        out[k] = v[i : i + p.numel()].view_as(p)
        i += p.numel()
    return out


def _flatten(d: tuple[Tensor, ...] | dict[str, Tensor]) -> Tensor:
    vals = d.values() if isinstance(d, dict) else d
    return torch.cat([t.reshape(-1) for t in vals])


def analytic_fvp(policy: nn.Module, obs: Tensor, damping: float = 0.1) -> FVP:
    """Eq. (21): ``v -> Jᵀ M J v / B + damping·v`` on the states ``obs [B, obs_dim]``.

    The reverse-mode pullback (Jᵀ) is built once and reused by every CG iteration; each product
    costs one forward-mode pass and one backward pass through the network.
    """
    params = {k: p.detach() for k, p in policy.named_parameters()}
    n = obs.shape[0]

    def mu(p: dict[str, Tensor]) -> tuple[Tensor, ...]:
        return functional_call(policy, p, (obs,)).params

    _, pullback = vjp(mu, params)
    with torch.no_grad():
        dist_old = policy(obs)

    def fvp(v: Tensor) -> Tensor:
        _, Jv = jvp(mu, (params,), (_unflatten(v, params),))  # tangent propagation: J v
        MJv = dist_old.fisher_product(Jv)  # M in μ-space, analytic (sec. 3.12.1)
        (JtMJv,) = pullback(tuple(t / n for t in MJv))  # backpropagation: Jᵀ (M J v)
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
