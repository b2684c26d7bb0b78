"""Fisher-vector products v -> A v for the mean KL of a policy (sec. 3.12.1).

Three constructions, each returning ``A v + damping · v`` for a flat vector ``v [P]``:

* :func:`analytic_fvp` — Eq. (21): A = Jᵀ M J with J = ∂μ/∂θ. J v by tangent propagation,
  M analytic in μ-space, Jᵀ by backpropagation. For the tanh-MLP policies (Gaussian or
  categorical) both passes are written out layer by layer over activations kept from one
  forward pass (:func:`fused_analytic_fvp`: about 20 tensor operations per product, no autograd
  graph); for any other policy J v comes from the double-vjp identity on autograd's graph.
* :func:`kl_hessian_fvp` — the Hessian of the mean KL by double backprop ([WN99] ch. 8): slightly
  more work, since it does not drop Eq. (21)'s second term (zero at θ = θ_old anyway).
* :func:`empirical_fvp` — the empirical FIM of sec. 3.6, (1/N) Σ ∇log π(a_n|s_n) ∇log π(a_n|s_n)ᵀ,
  the (uncentered) covariance of the per-sample score gradients, as Gᵀ(G v)/N with G v by the
  same double-vjp identity: no per-sample gradients are materialized.

All three differentiate only the trainable parameters (``requires_grad``); frozen ones are
neither in ``v`` nor moved.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from torch import Tensor, nn

from optexp.core.networks import flat_grad, tanh_mlp_layers, trainable
from optexp.data import Obs, as_tensor


def _tensor_sum(terms: Iterable[Tensor]) -> Tensor:
    """Σ terms, added left to right (as the builtin ``sum``); at least one term is required."""
    total: Tensor | None = None
    for t in terms:
        total = t if total is None else total + t
    if total is None:
        raise ValueError("a sum over no parameter tensors: the policy has no trainable parameters")
    return total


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


def analytic_fvp(policy: nn.Module, obs: Obs, damping: float = 0.1, *, fused: bool = True) -> FVP:
    """Eq. (21): ``v -> Jᵀ M J v / B + damping·v`` on the states ``obs [B, obs_dim]``.

    The network is evaluated once. With ``fused`` and a tanh-MLP policy, J v and Jᵀ w are
    explicit layer-by-layer passes (:func:`fused_analytic_fvp`). Otherwise J v (tangent
    propagation, the R-op) is computed in reverse mode by the double-vjp identity
    J v = ∂/∂u [(Jᵀu)·v] and Jᵀ(M J v) is one backpropagation. M is analytic in μ-space. No
    second derivatives of μ enter, unlike :func:`kl_hessian_fvp`.
    """
    if fused:
        fast = fused_analytic_fvp(policy, obs, damping)
        if fast is not None:
            return fast
    params = trainable(policy)
    dist = policy(obs)
    with torch.no_grad():
        dist_old = dist.detach()
    jv, jtv = _jacobian_products(dist.params, params)
    n = obs.shape[0]

    def fvp(v: Tensor) -> Tensor:
        Jv = jv(v)  # J v
        MJv = dist_old.fisher_product(Jv)  # M in μ-space, analytic (sec. 3.12.1)
        return _flatten(jtv(tuple(t / n for t in MJv))) + damping * v  # Jᵀ (M J v)

    return fvp


_FUSED_POLICIES = {
    "optexp.models.policies.GaussianPolicy": "mean_net",
    "optexp.models.policies.CategoricalPolicy": "logits_net",
}


def fused_analytic_fvp(policy: nn.Module, obs: Obs, damping: float = 0.1) -> FVP | None:
    """Eq. (21) for a tanh MLP, ``v -> Jᵀ M J v / B + damping·v``, without autograd; None for
    any other policy.

    One forward pass keeps each layer's input h_l and tanh derivative 1 − h_l². Then J v is the
    tangent pass δz_l = h_{l−1} δW_lᵀ + δb_l + δh_{l−1} W_lᵀ, δh_l = (1 − h_l²) ⊙ δz_l (the R-op,
    sec. 3.12.1), M is analytic in μ-space (1/σ² on the means, 2 on the log stds; diag(p) − ppᵀ
    for logits), and Jᵀ w is backpropagation: ∂W_l = g_lᵀ h_{l−1}, ∂b_l = Σ_n g_l,
    g_{l−1} = (g_l W_l) ⊙ (1 − h_{l−1}²). The state-independent log σ has J = 1 per state, so its
    block of A is 2·I and it has no cross terms with the network. Equal to the autograd
    construction up to floating-point rounding (``tests/test_fisher.py``).
    """
    name = f"{type(policy).__module__}.{type(policy).__qualname__}"
    attr = _FUSED_POLICIES.get(name)
    if attr is None or not getattr(policy, "flatten", False) or getattr(policy, "bounded", False):
        return None  # (a bounded mean's tanh is not in the passes below: autograd's FVP)
    layers = tanh_mlp_layers(getattr(policy, attr))
    if layers is None:
        return None
    gaussian = attr == "mean_net"
    params = trainable(policy)
    net_params = [t for wb in layers for t in wb]
    if not all(t.requires_grad for t in net_params):
        return None
    log_std = getattr(policy, "log_std", None) if gaussian else None
    known = {id(t) for t in net_params} | ({id(log_std)} if log_std is not None else set())
    if not {id(p) for p in params} <= known:  # a parameter the passes below do not know
        return None
    offsets: dict[int, slice] = {}
    i = 0
    for p in params:
        offsets[id(p)] = slice(i, i + p.numel())
        i += p.numel()
    n = obs.shape[0]
    with torch.no_grad():
        h = [as_tensor(obs).reshape(n, -1)]
        deriv: list[Tensor] = []
        for k, (w, b) in enumerate(layers):
            z = torch.nn.functional.linear(h[-1], w, b)
            if k + 1 < len(layers):
                a = torch.tanh(z)
                h.append(a)
                deriv.append(1.0 - a * a)  # tanh' = 1 − tanh²
        if gaussian:
            assert log_std is not None
            inv_var = torch.exp(-2.0 * log_std.detach())  # M on the means: 1/σ² (Eq. 21)
        else:
            p_old = torch.softmax(z, dim=-1)
    ls_slice = offsets[id(log_std)] if log_std is not None and log_std.requires_grad else None
    # Per-call work is only the passes' own tensor operations: the slices of v and of the
    # result, the transposed weights and the layer shapes are fixed here. Jᵀ w is written into
    # one buffer through views (no concatenation); the returned A v is a new tensor.
    v_slices = [(offsets[id(w)], w.shape, offsets[id(b)]) for w, b in layers]
    w_t = [w.t() for w, _ in layers]
    buf = torch.empty(i, dtype=params[0].dtype)
    buf_w = [buf[offsets[id(w)]].view(w.shape) for w, _ in layers]
    buf_b = [buf[offsets[id(b)]] for _, b in layers]
    buf_ls = None if ls_slice is None else buf[ls_slice]
    last = len(layers) - 1

    def fvp(v: Tensor) -> Tensor:
        with torch.no_grad():
            t: Tensor | None = None
            dz = v  # set in the loop
            for k, (sw, shape, sb) in enumerate(v_slices):
                dz = torch.nn.functional.linear(h[k], v[sw].view(shape), v[sb])  # h δWᵀ + δb
                if t is not None:
                    dz.addmm_(t, w_t[k])  # + δh W_lᵀ
                if k < last:
                    t = dz.mul_(deriv[k])  # δh_l = (1 − h_l²) ⊙ δz_l
            if gaussian:
                g = dz.mul_(inv_var).div_(n)  # M J v on the means, over B
            else:
                pdz = p_old * dz
                g = (pdz - p_old * pdz.sum(-1, keepdim=True)) / n  # (diag(p) − ppᵀ) J v
            for k in range(last, -1, -1):
                torch.mm(g.t(), h[k], out=buf_w[k])  # ∂W = gᵀ h
                torch.sum(g, 0, out=buf_b[k])
                if k > 0:
                    g = torch.mm(g, layers[k][0]).mul_(deriv[k - 1])
            if buf_ls is not None:
                torch.mul(v[ls_slice], 2.0, out=buf_ls)  # M = 2 on log σ, J = 1
            return buf + damping * v

    return fvp


def _jacobian_products(
    mu: tuple[Tensor, ...], params: list[Tensor]
) -> tuple[Callable[[Tensor], tuple[Tensor, ...]], Callable[[tuple[Tensor, ...]], tuple]]:
    """(v -> J v, w -> Jᵀ w) for the distribution parameters ``mu`` as functions of ``params``.

    Components of μ that no trainable parameter reaches (e.g. a frozen log σ) have J v = 0 and
    take no part in Jᵀ w.
    """
    live = [i for i, m in enumerate(mu) if m.requires_grad]
    mu_live = tuple(mu[i] for i in live)
    u = tuple(torch.zeros_like(m, requires_grad=True) for m in mu_live)
    Jt_u = torch.autograd.grad(mu_live, params, grad_outputs=u, create_graph=True)

    def jv(v: Tensor) -> tuple[Tensor, ...]:
        vs = _split(v, params)
        dot = _tensor_sum((a * b).sum() for a, b in zip(Jt_u, vs, strict=True))
        parts = torch.autograd.grad(dot, u, retain_graph=True)  # double-vjp identity
        out = [torch.zeros_like(m) for m in mu]
        for i, part in zip(live, parts, strict=True):
            out[i] = part
        return tuple(out)

    def jtv(w: tuple[Tensor, ...]) -> tuple:
        return torch.autograd.grad(
            mu_live, params, grad_outputs=tuple(w[i] for i in live), retain_graph=True
        )

    return jv, jtv


def per_state_kl_matrices(policy: nn.Module, obs: Obs) -> Tensor:
    """``[N, P, P]``: every state's A_n = J_nᵀ M_n J_n (Eq. 21 per state), explicitly.

    Built from P Jacobian-vector products (one per basis vector), so it costs P times one
    analytic Fisher-vector product and N·P² numbers of memory: for small policies only (the
    exact max-KL step of Eq. 13, :mod:`optexp.core.optim.max_kl`).
    """
    params = trainable(policy)
    n_params = sum(p.numel() for p in params)
    dist = policy(obs)
    with torch.no_grad():
        dist_old = dist.detach()
    jv, _ = _jacobian_products(dist.params, params)
    eye = torch.eye(n_params, dtype=params[0].dtype)
    cols_j: list[list[Tensor]] = []
    cols_mj: list[list[Tensor]] = []
    for p in range(n_params):
        j = jv(eye[p])  # per-state J_n e_p, one tensor per distribution parameter
        mj = dist_old.fisher_product(j)
        cols_j.append([t.reshape(t.shape[0], -1).detach() for t in j])
        cols_mj.append([t.reshape(t.shape[0], -1).detach() for t in mj])
    out = torch.zeros(obs.shape[0], n_params, n_params, dtype=params[0].dtype)
    for i in range(len(cols_j[0])):
        jm = torch.stack([c[i] for c in cols_j], -1)  # [N, d_i, P]
        mjm = torch.stack([c[i] for c in cols_mj], -1)
        out += torch.einsum("ndp,ndq->npq", jm, mjm)
    return 0.5 * (out + out.transpose(1, 2))


def kl_hessian_fvp(policy: nn.Module, obs: Obs, damping: float = 0.1) -> FVP:
    """``v -> ∇²_θ mean KL(π_old ‖ π_θ) v + damping·v`` by double backprop (sec. 3.12.1)."""
    params = trainable(policy)
    dist = policy(obs)
    kl = dist.detach().kl(dist).mean()
    g = flat_grad(kl, params, create_graph=True)

    def fvp(v: Tensor) -> Tensor:
        return flat_grad(g @ v, params, retain_graph=True) + damping * v

    return fvp


def empirical_fvp(policy: nn.Module, obs: Obs, actions: Tensor, damping: float = 0.1) -> FVP:
    """The empirical FIM (sec. 3.6): ``v -> Gᵀ G v / B + damping·v`` with ``G [B, P]`` the rows
    ∇_θ log π_θ(a_n|s_n) on ``obs [B, ...]``, ``actions [B, ...]``.

    G v is the tangent of the log-probabilities (double-vjp identity, as in
    :func:`analytic_fvp`); Gᵀ(·) is one backpropagation. Unlike the analytic estimator it
    depends on the sampled actions, and it is only positive semi-definite (rank ≤ B).
    """
    params = trainable(policy)
    logp = policy(obs).log_prob(actions)  # [B]
    u = torch.zeros_like(logp, requires_grad=True)
    Gt_u = torch.autograd.grad(logp, params, grad_outputs=u, create_graph=True)
    n = obs.shape[0]

    def fvp(v: Tensor) -> Tensor:
        vs = _split(v, params)
        dot = _tensor_sum((a * b).sum() for a, b in zip(Gt_u, vs, strict=True))
        (Gv,) = torch.autograd.grad(dot, u, retain_graph=True)  # G v, [B]
        GtGv = torch.autograd.grad(logp, params, grad_outputs=Gv / n, retain_graph=True)
        return _flatten(GtGv) + damping * v

    return fvp


def per_state_kl_curvature(policy: nn.Module, obs: Obs) -> Callable[[Tensor], Tensor]:
    """``v -> [B]``: vᵀ A_n v for each state, A_n = J_nᵀ M_n J_n the Hessian of
    KL(π_old(·|s_n) ‖ π_θ(·|s_n)) at θ_old (Eq. 21 per state).

    The quadratic model of the maximum KL of Eq. (13) along a step ``β v`` is
    ½ β² max_n vᵀA_n v; TRPO's max-KL variant scales its step with it.
    """
    params = trainable(policy)
    dist = policy(obs)
    with torch.no_grad():
        dist_old = dist.detach()
    jv, _ = _jacobian_products(dist.params, params)

    def quad(v: Tensor) -> Tensor:
        Jv = jv(v)  # per-state J_n v
        MJv = dist_old.fisher_product(Jv)
        return _tensor_sum(
            (a * b).reshape(a.shape[0], -1).sum(-1) for a, b in zip(Jv, MJv, strict=True)
        )

    return quad
