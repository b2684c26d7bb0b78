"""Trust region policy optimization, single path (thesis sec. 3.5.1, 3.6, Eq. 35)."""

from __future__ import annotations

import time

import torch
from torch import Tensor, nn

from optexp.distributions import Distribution
from optexp.networks import flat_grad
from optexp.optim.fisher import analytic_fvp, kl_hessian_fvp, subsample_indices
from optexp.optim.trust_region import trust_region_step


def surrogate_loss(
    dist: Distribution, old_log_prob: Tensor, actions: Tensor, adv: Tensor
) -> Tensor:
    """L_θold(θ) = (1/N) Σ π_θ(a_n|s_n) / π_θold(a_n|s_n) · Â_n (Eq. 35), a scalar to maximize."""
    return (torch.exp(dist.log_prob(actions) - old_log_prob) * adv).mean()


class TRPO:
    """One TRPO update per batch: maximize Eq. (35)'s L subject to mean KL ≤ δ (Eq. 14).

    Args:
        policy: maps ``obs [B, obs_dim]`` to a distribution.
        max_kl: δ, the trust-region size (thesis: 0.01).
        cg_iters: conjugate-gradient iterations (thesis: 10).
        damping: added to the Fisher matrix (A + damping·I) for CG's stability.
        fvp_subsample: fraction of the batch used for Fisher-vector products (thesis: 10%).
        fvp: ``analytic`` (JᵀMJ, Eq. 21) or ``hessian`` (double backprop of the mean KL).
        backtrack_ratio, max_backtracks: the line search's shrink factor and number of tries.
        normalize_advantages: standardize Â over the batch (changes only the step's scale, which
            the trust region then fixes).
        seed: seeds the Fisher subsample.
    """

    def __init__(
        self,
        policy: nn.Module,
        max_kl: float = 0.01,
        cg_iters: int = 10,
        damping: float = 0.1,
        fvp_subsample: float = 0.1,
        fvp: str = "analytic",
        backtrack_ratio: float = 0.8,
        max_backtracks: int = 10,
        normalize_advantages: bool = True,
        seed: int = 0,
    ) -> None:
        if fvp not in ("analytic", "hessian"):
            raise ValueError(f"fvp {fvp!r} unknown: use analytic or hessian")
        self.policy = policy
        self.max_kl = max_kl
        self.cg_iters = cg_iters
        self.damping = damping
        self.fvp_subsample = fvp_subsample
        self.fvp_kind = fvp
        self.backtrack_ratio = backtrack_ratio
        self.max_backtracks = max_backtracks
        self.normalize_advantages = normalize_advantages
        self.generator = torch.Generator().manual_seed(seed)

    def update(self, obs: Tensor, actions: Tensor, advantages: Tensor) -> dict[str, float]:
        """One policy step on a flat batch.

        Args:
            obs: ``[B, obs_dim]``; actions: ``[B, ...]``; advantages: ``[B]`` (Â from GAE).

        Returns:
            Statistics: ``kl``, ``entropy``, ``surrogate_gain``, ``expected_gain``,
            ``line_search_steps``, ``step_accepted``, ``step_fraction``, ``cg_residual``,
            ``time_fvp_setup``.
        """
        policy = self.policy
        adv = advantages
        if self.normalize_advantages and adv.numel() > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        params = [p for p in policy.parameters() if p.requires_grad]
        with torch.no_grad():
            dist_old = policy(obs)
            logp_old = dist_old.log_prob(actions)

        def evaluate() -> tuple[Tensor, Tensor]:
            dist = policy(obs)
            # L_θold(θ) and D̄_KL(θ_old, θ) of Eq. (35) from one forward pass
            return surrogate_loss(dist, logp_old, actions, adv), dist_old.kl(dist).mean()

        g = flat_grad(surrogate_loss(policy(obs), logp_old, actions, adv), params)
        t0 = time.perf_counter()
        idx = subsample_indices(obs.shape[0], self.fvp_subsample, self.generator)
        fvp_obs = obs if idx is None else obs[idx]
        make_fvp = analytic_fvp if self.fvp_kind == "analytic" else kl_hessian_fvp
        fvp = make_fvp(policy, fvp_obs, self.damping)
        t_setup = time.perf_counter() - t0
        res = trust_region_step(
            policy,
            evaluate,
            g,
            fvp,
            self.max_kl,
            self.cg_iters,
            self.backtrack_ratio,
            self.max_backtracks,
        )
        with torch.no_grad():
            dist_new = policy(obs)
            kl = float(dist_old.kl(dist_new).mean())
            entropy = float(dist_new.entropy().mean())
        return {
            "kl": kl,
            "entropy": entropy,
            "surrogate_gain": res.improvement,
            "expected_gain": res.expected_improvement,
            "line_search_steps": float(res.line_search_steps),
            "step_accepted": float(res.accepted),
            "step_fraction": res.step_fraction,
            "cg_residual": res.cg_residual,
            "time_fvp_setup": t_setup,
        }

    def state_dict(self) -> dict[str, object]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, s: dict[str, object]) -> None:
        self.generator.set_state(s["generator"])  # type: ignore[arg-type]
