"""State-value function V_φ(s) and its fitting (thesis sec. 4.5).

Two fitting methods on the regression problem of Eq. (32):

* ``trust_region`` — Eq. (33-34): minimize Σ‖V_φ(s_n) − V̂_n‖² subject to the mean KL between
  the Gaussians N(V_φold(s), σ²) and N(V_φ(s), σ²) staying below ε, where σ² is the old mean
  squared error. The constraint's Hessian at φ_old is the Gauss-Newton matrix JᵀJ/(Nσ²)
  (j_n = ∇_φ V_φ(s_n)); the step is the CG solution rescaled to the boundary and line-searched,
  by the same :func:`trust_region_step` as the policy. As in the thesis, this is *one*
  constrained solve from φ_old with σ² measured at φ_old, so the divergence from φ_old is at
  most ε. The CG damping is relative to the curvature's scale 1/σ² (``damping / σ²``), so the
  fraction of ε a step uses does not depend on the scale of the returns.
* ``adam`` — plain minibatch regression with Adam.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from optexp.core.networks import flat_grad, tanh_mlp_layers, trainable
from optexp.core.optim.trust_region import trust_region_step
from optexp.data import Obs, as_tensor, stat
from optexp.models.torsos import head, torso_names
from optexp.options import Choice, Int, Real, Sizes, option


class ValueFunction(nn.Module):
    """V_φ: ``[B, *obs_shape] -> [B]``, a torso (default the tanh MLP, which flattens
    observations of more than one dimension) with a linear scalar output.

    ``obs_shape`` gives the observation's shape for torsos that read it (a CNN); by default
    ``(obs_dim,)``.
    """

    def __init__(
        self,
        obs_dim: int,
        *,
        hidden: Sequence[int] = (64, 64),
        torso: str = "mlp",
        obs_shape: tuple[int, ...] | None = None,
    ) -> None:
        super().__init__()
        self.flatten = torso == "mlp"
        self.net = head(torso, obs_shape or (obs_dim,), hidden, 1, out_gain=1.0)

    def forward(self, obs: Obs) -> Tensor:
        """``obs [B, *obs_shape]`` (a tensor or :class:`~optexp.data.FrameStacks`) -> ``[B]``."""
        x = as_tensor(obs).reshape(obs.shape[0], -1) if self.flatten else obs
        return self.net(x).squeeze(-1)


@dataclass(frozen=True, kw_only=True)
class ValueFitStats:
    """One value fit (each field a progress.csv column)."""

    vf_explained_variance: float = stat(
        "explained variance of the V before the fit (the V the policy step used)",
        console=("vf_ev", "{:>5.2f}"),
    )
    vf_loss_before: float = stat("mean squared error to the targets before the fit")
    vf_loss_after: float = stat("mean squared error to the targets after the fit")
    vf_divergence: float = stat(
        "the trust region's D(φ_old, φ_new) of Eq. (33) (NaN for Adam)", default=float("nan")
    )


def gauss_newton_fvp(
    vf: nn.Module, obs: Obs, sigma2: float, damping: float
) -> tuple[Callable[[Tensor], Tensor], Tensor]:
    """The Hessian at φ_old of Eq. (33)'s divergence, ``v -> JᵀJ v / (Nσ²) + (damping/σ²) v``
    (Eq. 34's Gauss-Newton matrix; j_n = ∇_φ V_φ(s_n)), and V_φold(obs) ``[N]``.

    The damping is scaled by 1/σ² like the matrix itself, so the damped system is
    (JᵀJ/N + damping·I)/σ²: its solution and the fraction of ε a step uses are independent of
    the return scale.
    """
    params = trainable(vf)
    with torch.no_grad():
        v_old = vf(obs)
    v = vf(obs)
    divergence = (v - v_old).pow(2).mean() / (2.0 * sigma2)  # Eq. (33)
    kl_grad = flat_grad(divergence, params, create_graph=True)
    lam = damping / sigma2

    def fvp(x: Tensor) -> Tensor:
        # the Hessian of the divergence at φ_old, where the residual V_φ − V_old is zero
        return flat_grad(kl_grad @ x, params, retain_graph=True) + lam * x

    return fvp, v_old


def fused_mse_gradient(vf: nn.Module) -> Callable[[Tensor, Tensor], None] | None:
    """For a :class:`ValueFunction` on the ``mlp`` torso: ``(obs [B, ...], targets [B]) ->``
    ∇_φ (1/B) Σ_n (V_φ(s_n) − V̂_n)² (Eq. 32) written into each parameter's ``.grad``; None for
    any other network.

    The forward and backward passes are written out layer by layer with the tensor operations
    autograd runs for them (``addmm``; ``mm`` of gᵀ h and of g W; the bias sum; ``tanh_backward``
    on the kept activations; the loss's ∂/∂V = (2/B)(V − V̂) with 1/B rounded first as in
    the mean's backward), so the gradient equals autograd's bit for bit
    (``tests/test_values.py``) without its graph, which at a minibatch of 128 costs more than the
    arithmetic.
    """
    if type(vf) is not ValueFunction or not vf.flatten:
        return None
    layers = tanh_mlp_layers(vf.net)
    if layers is None:
        return None
    params = list(vf.parameters())
    layer_params = [t for wb in layers for t in wb]
    if not all(p.requires_grad for p in params) or {id(p) for p in params} != {
        id(t) for t in layer_params
    }:
        return None
    grads = [torch.zeros_like(t) for t in layer_params]
    last = len(layers) - 1

    def gradient(obs: Tensor, targets: Tensor) -> None:
        with torch.no_grad():
            n = obs.shape[0]
            h = [obs.reshape(n, -1)]
            z = h[0]
            for k, (w, b) in enumerate(layers):
                z = torch.nn.functional.linear(h[k], w, b)
                if k < last:
                    h.append(torch.tanh(z))
            inv_n = torch.ones((), dtype=z.dtype) / n  # the mean's backward: 1/B, then × 2e
            g = ((z.squeeze(-1) - targets) * 2.0).mul_(inv_n).unsqueeze(-1)  # ∂(Eq. 32)/∂V
            for k in range(last, -1, -1):
                torch.mm(g.t(), h[k], out=grads[2 * k])  # ∂W = gᵀ h
                torch.sum(g, 0, out=grads[2 * k + 1])  # ∂b
                if k > 0:
                    g = torch.ops.aten.tanh_backward(g @ layers[k][0], h[k])
            for t, gr in zip(layer_params, grads, strict=True):
                t.grad = gr

    return gradient


def explained_variance(pred: Tensor, target: Tensor) -> float:
    """1 − Var[target − pred] / Var[target] (1 is perfect, ≤ 0 is no better than a constant)."""
    var = float(target.var())
    return float("nan") if var == 0 else 1.0 - float((target - pred).var()) / var


class ValueFitter:
    """Fits a :class:`ValueFunction` to targets after each policy step (sec. 4.6.1).

    Args:
        vf: the value function.
        method: ``trust_region`` (Eq. 33-34: one constrained solve from φ_old) or ``adam``.
        max_kl: ε of Eq. (33) for ``trust_region``.
        iters: Adam epochs over the batch (``trust_region`` takes one solve, as the thesis).
        lr, batch_size: Adam's step size and minibatch size.
        cg_iters: conjugate-gradient iterations for Eq. (34).
        damping: CG damping relative to the curvature scale 1/σ² (scale-free).
        seed: seeds the minibatch order.
    """

    def __init__(
        self,
        vf: ValueFunction,
        *,
        method: str = "trust_region",
        max_kl: float = 0.1,
        iters: int = 5,
        lr: float = 1e-3,
        batch_size: int = 64,
        cg_iters: int = 10,
        damping: float = 1e-3,
        seed: int = 0,
    ) -> None:
        if method not in ("trust_region", "adam"):
            raise ValueError(f"value fit method {method!r} unknown: use trust_region or adam")
        self.vf = vf
        self.method = method
        self.max_kl = max_kl
        self.iters = iters
        self.batch_size = batch_size
        self.cg_iters = cg_iters
        self.damping = damping
        # foreach: one multi-tensor kernel per Adam operation instead of one per parameter,
        # the same arithmetic element by element (the same parameters bit for bit)
        self.optimizer = (
            torch.optim.Adam(vf.parameters(), lr=lr, foreach=True) if method == "adam" else None
        )
        self._fused_gradient = fused_mse_gradient(vf) if method == "adam" else None
        self.generator = torch.Generator().manual_seed(seed)

    def fit(self, obs: Obs, targets: Tensor) -> ValueFitStats:
        """Fit V to ``targets [B]`` on ``obs [B, ...]``.

        ``vf_explained_variance`` is measured *before* the fit, i.e. for the V that the policy
        step used (the honest out-of-sample figure).
        """
        with torch.no_grad():
            pred_before = self.vf(obs)
        ev = explained_variance(pred_before, targets)
        divergence = float("nan")
        if self.method == "adam":
            self._fit_adam(obs, targets)
        else:
            divergence = self._trust_region_step(obs, targets)
        with torch.no_grad():
            loss_after = float((self.vf(obs) - targets).pow(2).mean())
        return ValueFitStats(
            vf_explained_variance=ev,
            vf_loss_before=float((pred_before - targets).pow(2).mean()),
            vf_loss_after=loss_after,
            vf_divergence=divergence,
        )

    def _fit_adam(self, obs: Obs, targets: Tensor) -> None:
        assert self.optimizer is not None
        n = obs.shape[0]
        fused = self._fused_gradient
        for _ in range(self.iters):
            perm = torch.randperm(n, generator=self.generator)
            # one gather per epoch; each minibatch is then a slice (the same rows, same order)
            obs_e, targets_e = obs[perm], targets[perm]
            for i in range(0, n, self.batch_size):
                o, t = obs_e[i : i + self.batch_size], targets_e[i : i + self.batch_size]
                if fused is not None:
                    fused(as_tensor(o), t)  # Eq. (32)'s gradient, into .grad
                else:
                    loss = (self.vf(o) - t).pow(2).mean()  # Eq. (32)
                    self.optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                self.optimizer.step()

    def _trust_region_step(self, obs: Obs, targets: Tensor) -> float:
        """One solve of Eq. (34) from φ_old, rescaled to ε and line-searched; returns D."""
        params = trainable(self.vf)
        with torch.no_grad():
            sigma2 = float((self.vf(obs) - targets).pow(2).mean()) + 1e-8  # σ² of Eq. (33)
        fvp, v_old = gauss_newton_fvp(self.vf, obs, sigma2, self.damping)

        def evaluate() -> tuple[Tensor, Tensor]:
            v = self.vf(obs)
            # Eq. (32) (maximized as its negative) and Eq. (33)'s mean KL between
            # N(V_old, σ²) and N(V_φ, σ²)
            return -(v - targets).pow(2).mean(), (v - v_old).pow(2).mean() / (2.0 * sigma2)

        g = flat_grad(evaluate()[0], params)
        res = trust_region_step(self.vf, evaluate, g, fvp, self.max_kl, cg_iters=self.cg_iters)
        return res.divergence

    def state_dict(self) -> dict[str, Any]:
        return {
            "optimizer": None if self.optimizer is None else self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, s: dict[str, Any]) -> None:
        if self.optimizer is not None and s["optimizer"] is not None:
            self.optimizer.load_state_dict(s["optimizer"])
            for group in self.optimizer.param_groups:  # a checkpoint's own flag (older: None)
                group["foreach"] = True
        self.generator.set_state(s["generator"])


@dataclass(kw_only=True)
class ValueOptions:
    """The value function V_φ and its fit (Eq. 33-34 or Adam; sec. 4.5)."""

    @staticmethod
    def unread_keys(cfg: object) -> tuple[str, ...]:
        """The fit's keys the other fit method does not read."""
        if getattr(cfg, "vf_fit", "trust_region") == "trust_region":
            return ("vf_iters", "vf_lr", "vf_batch_size")  # one trust-region solve, Eq. 33-34
        return ("vf_max_kl", "vf_cg_iters", "vf_damping")  # Adam epochs

    vf_hidden: tuple[int, ...] = option("value-function hidden sizes", check=Sizes(), default=(20,))
    vf_torso: str = option(
        "value-function network torso (optexp.models.torsos)",
        check=Choice(options=torso_names, what="torso"),
        default="mlp",
    )
    vf_fit: str = option(
        "value fitting: trust_region (Eq. 33-34) or adam",
        check=Choice(options=("trust_region", "adam")),
        default="trust_region",
    )
    vf_max_kl: float = option(
        "value trust region ε (Eq. 33)", check=Real(lo=0.0, hi=10.0, lo_open=True), default=0.1
    )
    vf_iters: int = option(
        "Adam epochs for value fitting (trust_region: one solve, as the thesis)",
        check=Int(lo=1, hi=10_000),
        default=5,
    )
    vf_cg_iters: int = option(
        "value trust region: conjugate gradient iterations", check=Int(lo=1, hi=1000), default=10
    )
    vf_damping: float = option(
        "value trust region: CG damping relative to the curvature scale 1/σ²",
        check=Real(lo=0.0, hi=1e4),
        default=1e-3,
    )
    vf_lr: float = option(
        "Adam step size for value fitting", check=Real(lo=0.0, hi=1.0, lo_open=True), default=1e-3
    )
    vf_batch_size: int = option(
        "Adam minibatch size for value fitting", check=Int(lo=1, hi=10**7), default=64
    )
