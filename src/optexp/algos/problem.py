"""The policy-gradient *problem* on one batch, apart from any step rule (sec. 3.4-3.7).

A problem is the surrogate L(θ) (Eq. 16/35, or the vine estimators of sec. 3.5.2), the
divergence D(θ_old, θ) (mean KL, Eq. 14, or max KL, Eq. 13), the gradient g = ∇L(θ_old) and a
Fisher-vector product (analytic JᵀMJ, Hessian of the KL, or the empirical FIM). The step rules
in :mod:`optexp.algos.steps` consume it: TRPO and natural gradient differ only there, and the
empirical-FIM variant only in ``fisher``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from optexp.core.distributions import Distribution
from optexp.core.networks import flat_grad, trainable
from optexp.core.optim.fisher import (
    FVP,
    analytic_fvp,
    empirical_fvp,
    kl_hessian_fvp,
    per_state_kl_curvature,
    per_state_kl_matrices,
    subsample_indices,
)
from optexp.core.optim.max_kl import MaxKLSolution, max_kl_direction
from optexp.data import UpdateBatch
from optexp.options import Choice, Int, Real, option

FisherKind = Literal["analytic", "hessian", "empirical"]
KLKind = Literal["mean", "max"]
FISHER_KINDS: tuple[str, ...] = ("analytic", "hessian", "empirical")
KL_KINDS: tuple[str, ...] = ("mean", "max")
# The exact max-KL step (Eq. 13, optexp.core.optim.max_kl) holds all N per-state P×P
# matrices: it runs for policies of at most this many parameters and N·P² at most this many
# entries (the cart-pole's linear policy: P = 6, N·P² = 180,000 at a 5,000-state batch).
MAX_KL_EXACT_PARAMS = 64
MAX_KL_EXACT_ENTRIES = 20_000_000


def surrogate_loss(
    dist: Distribution, old_log_prob: Tensor, actions: Tensor, adv: Tensor
) -> Tensor:
    """L_θold(θ) = (1/N) Σ π_θ(a_n|s_n) / π_θold(a_n|s_n) · Â_n (Eq. 35), a scalar to maximize."""
    return (torch.exp(dist.log_prob(actions) - old_log_prob) * adv).mean()


def standardize(x: Tensor) -> Tensor:
    """(x − mean) / std over the batch.

    A deviation from Eq. (35), on by default (``normalize_advantages``) as in every published
    TRPO implementation: the scaling is undone by the trust region, but the *centering* changes
    the step direction (it subtracts a constant baseline from Â; unbiased in expectation since
    E[∇log π] = 0, but a different finite-sample direction).
    """
    return (x - x.mean()) / (x.std() + 1e-8) if x.numel() > 1 else x


class PolicyGradientProblem:
    """L, D, g and A·v for one :class:`UpdateBatch`, at the policy's current θ = θ_old.

    Args:
        policy: maps ``obs [B, ...]`` to a distribution.
        batch: the samples.
        kl: ``mean`` (Eq. 14) or ``max`` (Eq. 13, the maximum over the batch's states).
        fisher: ``analytic`` (JᵀMJ, Eq. 21), ``hessian`` (double backprop of the mean KL) or
            ``empirical`` (covariance of the score gradients, sec. 3.6).
        damping: added to the Fisher matrix, A + damping·I.
        fvp_subsample: fraction of the batch for Fisher-vector products (sec. 3.12.1).
        normalize_scores: standardize Â (or Q̂) over the batch (see :func:`standardize`).
        generator: draws the Fisher subsample.
    """

    def __init__(
        self,
        *,
        policy: nn.Module,
        batch: UpdateBatch,
        kl: KLKind = "mean",
        fisher: FisherKind = "analytic",
        damping: float = 0.1,
        fvp_subsample: float = 1.0,
        normalize_scores: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        if kl not in KL_KINDS:
            raise ValueError(f"kl {kl!r} unknown: use mean or max")
        if fisher not in FISHER_KINDS:
            raise ValueError(f"fisher {fisher!r} unknown: use analytic, hessian or empirical")
        if fisher == "empirical" and (
            batch.estimator == "exact_sum" or batch.behavior_log_prob is not None
        ):
            raise ValueError(
                "the empirical FIM needs actions sampled from π; the vine's exact sum "
                "enumerates them and its uniform q draws them elsewhere: use --fisher analytic "
                "or hessian with discrete vine sampling"
            )
        self.policy = policy
        self.batch = batch
        self.kl_kind = kl
        self.fisher_kind = fisher
        self.damping = damping
        self.fvp_subsample = fvp_subsample
        self.generator = generator
        self.params = trainable(policy)
        self.scores = standardize(batch.scores) if normalize_scores else batch.scores
        n_params = sum(p.numel() for p in self.params)
        self.max_kl_exact = kl == "max" and (
            n_params <= MAX_KL_EXACT_PARAMS and batch.size * n_params**2 <= MAX_KL_EXACT_ENTRIES
        )
        if kl == "max" and fisher == "empirical":
            raise ValueError(
                "--kl max constrains every state's own KL, whose Hessian is the analytic one: "
                "use --fisher analytic (or hessian) with --kl max"
            )
        if kl == "max" and not self.max_kl_exact:
            warnings.warn(
                f"--kl max on a policy of {n_params} parameters over {batch.size} states: the "
                f"exact Eq. (13) step needs N·P² = {batch.size * n_params**2:,} per-state "
                f"matrix entries (limit {MAX_KL_EXACT_ENTRIES:,}, P ≤ {MAX_KL_EXACT_PARAMS}); "
                "taking the mean-KL direction scaled to max KL = δ instead",
                stacklevel=2,
            )
        # CG on the explicit P×P matrix of the exact max-KL step is exact after P iterations
        self.min_cg_iters = n_params if self.max_kl_exact else 0
        self._grad: Tensor | None = None
        self._state_matrices: Tensor | None = None
        self.max_kl_solution: MaxKLSolution | None = None
        # One forward pass at θ_old serves π_old (a snapshot: detach copies a parameter-aliased
        # log σ, since the step rules move θ in place) and, kept with its graph, the gradient
        # (the same values as a separate pass, so the same g bit for bit).
        dist = policy(batch.obs)
        self._graph_at_old: Distribution | None = dist if torch.is_grad_enabled() else None
        self._versions_old = self._versions()
        with torch.no_grad():
            self.dist_old = dist.detach()
            self.logp_old = self.dist_old.log_prob(batch.actions)
        # L(θ_old), set by gradient() from its forward pass (the line search's reference)
        self.objective_old: float | None = None
        self._last_eval: tuple[tuple[int, ...], Distribution, Tensor] | None = None

    def _versions(self) -> tuple[int, ...]:
        """The parameters' in-place-modification counters: equal means θ has not moved."""
        return tuple(p._version for p in self.params)

    def advantage_scale(self) -> float | None:
        """The spread of the raw scores (Â before any standardization) in units of the
        discounted return's running std: std(Â) / batch.score_scale; None when the sampler does
        not know that scale (vine) or the batch has one sample."""
        b = self.batch
        if b.score_scale is None or not b.score_scale > 0 or b.size < 2:
            return None
        return float(b.scores.std()) / b.score_scale

    def surrogate(self, dist: Distribution) -> Tensor:
        """L_θold(θ) for the batch's estimator, a scalar to maximize."""
        b = self.batch
        if b.estimator == "importance":
            if b.weights is None:
                return surrogate_loss(dist, self.logp_old, b.actions, self.scores)  # Eq. (35)
            ratio = torch.exp(dist.log_prob(b.actions) - self.logp_old)
            return (b.weights * ratio * self.scores).sum() / b.weights.sum()
        K = b.group_size
        q = self.scores.view(-1, K)
        if b.estimator == "self_normalized":
            # sec. 3.5.2: L_n = Σ_k r_k Q̂_k / Σ_k r_k with r_k = π_θ(a_k|s_n) / q(a_k|s_n)
            log_q = self.logp_old if b.behavior_log_prob is None else b.behavior_log_prob
            r = torch.exp(dist.log_prob(b.actions) - log_q).view(-1, K)
            return ((r * q).sum(1) / r.sum(1)).mean()
        # exact_sum, sec. 3.5.2: L_n = Σ_k π_θ(a_k|s_n) Q̂(s_n, a_k) over the whole action set
        p = torch.exp(dist.log_prob(b.actions)).view(-1, K)
        return (p * q).sum(1).mean()

    def divergence(self, dist: Distribution) -> Tensor:
        """D̄_KL (Eq. 14) or D_KL^max over the batch's states (Eq. 13)."""
        return self._reduce_kl(self.dist_old.kl(dist))

    def _reduce_kl(self, kl: Tensor) -> Tensor:
        return kl.mean() if self.kl_kind == "mean" else kl.max()

    def evaluate(self) -> tuple[Tensor, Tensor]:
        """(L(θ), D(θ_old, θ)) at the policy's current parameters, from one forward pass."""
        dist = self.policy(self.batch.obs)
        if torch.is_grad_enabled():
            return self.surrogate(dist), self.divergence(dist)
        kl = self.dist_old.kl(dist)  # kept for at_current(): the step's statistics
        self._last_eval = (self._versions(), dist, kl)
        return self.surrogate(dist), self._reduce_kl(kl)

    def at_current(self) -> tuple[Distribution, Tensor]:
        """(π_θ, KL(π_old ‖ π_θ) per state ``[B]``) on the batch's states at the current θ,
        without grad: the last evaluate()'s if θ has not moved since (the line search's
        accepted step), else a new forward pass."""
        if self._last_eval is not None and self._last_eval[0] == self._versions():
            return self._last_eval[1], self._last_eval[2]
        with torch.no_grad():
            dist = self.policy(self.batch.obs)
            return dist, self.dist_old.kl(dist)

    def dist_at_current(self) -> Distribution:
        """π_θ on the batch's states at the current θ, without grad (see :meth:`at_current`)."""
        return self.at_current()[0]

    def gradient(self) -> Tensor:
        """g = ∇_θ L(θ) at θ_old, flat ``[P]``; also sets :attr:`objective_old` = L(θ_old)."""
        dist = self._graph_at_old
        self._graph_at_old = None
        if dist is None or self._versions() != self._versions_old:
            dist = self.policy(self.batch.obs)
        surr = self.surrogate(dist)
        self._grad = flat_grad(surr, self.params)
        if self._versions() == self._versions_old:
            self.objective_old = float(surr.detach())
        return self._grad

    def fisher_product(self) -> FVP:
        """v -> A v + damping·v on a random ``fvp_subsample`` of the batch (sec. 3.12.1).

        With the exact max-KL step, A is instead M_w = Σ_n w_n A_n over the whole batch, w the
        dual weights of Eq. (13)'s per-state constraints (:func:`max_kl_direction`), so that
        the solve A⁻¹g gives the max-KL direction.
        """
        b = self.batch
        if self.max_kl_exact:
            g = self._grad if self._grad is not None else self.gradient()
            self._state_matrices = per_state_kl_matrices(self.policy, b.obs)
            sol = max_kl_direction(self._state_matrices, g, damping=self.damping)
            self.max_kl_solution = sol
            m = sol.matrix

            def fvp(v: Tensor) -> Tensor:
                return (m @ v.to(m.dtype)).to(v.dtype)

            return fvp
        idx = subsample_indices(b.size, self.fvp_subsample, self.generator)
        obs = b.obs if idx is None else b.obs[idx]
        if self.fisher_kind == "analytic":
            return analytic_fvp(self.policy, obs, self.damping)
        if self.fisher_kind == "hessian":
            return kl_hessian_fvp(self.policy, obs, self.damping)
        actions = b.actions if idx is None else b.actions[idx]
        return empirical_fvp(self.policy, obs, actions, self.damping)

    def step_scale(self) -> Callable[[Tensor], float] | None:
        """For ``kl="max"``: s -> max_n sᵀA_n s, the quadratic model of Eq. (13)'s max KL, so
        that the maximal step β s reaches max KL ≈ δ rather than mean KL ≈ δ. None for mean."""
        if self.kl_kind == "mean":
            return None
        if self.max_kl_exact:  # max_n sᵀ(A_n + dI)s from the matrices the direction used
            if self._state_matrices is None:
                self.fisher_product()
            a, d = self._state_matrices, self.damping
            assert a is not None

            def exact(s: Tensor) -> float:
                s = s.to(a.dtype)
                return float(torch.einsum("p,npq,q->n", s, a, s).max() + d * (s @ s))

            return exact
        quad = per_state_kl_curvature(self.policy, self.batch.obs)
        return lambda s: float(quad(s).max())


@dataclass(kw_only=True)
class FisherOptions:
    """The Fisher-vector product and conjugate gradient (sec. 3.6, 3.12)."""

    fisher: str = option(
        "Fisher-vector product: analytic (JᵀMJ, Eq. 21), hessian (of the KL) or empirical "
        "(covariance of score gradients, sec. 3.6)",
        check=Choice(options=("analytic", "hessian", "empirical")),
        default="analytic",
    )
    cg_iters: int = option("conjugate gradient iterations", check=Int(lo=1, hi=1000), default=10)
    cg_damping: float = option(
        "damping added to the Fisher matrix", check=Real(lo=0.0, hi=1e4), default=0.1
    )
    fvp_subsample: float = option(
        "fraction of the batch for Fisher-vector products",
        check=Real(lo=0.0, hi=1.0, lo_open=True),
        default=0.1,
    )
