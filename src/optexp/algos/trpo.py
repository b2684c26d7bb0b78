"""Trust region policy optimization (thesis sec. 3.6, Eq. 14/35), single path or vine.

TRPO is the policy-gradient loop with the trust-region step rule; ``--sampling vine`` swaps the
sampler (sec. 3.5.2), ``--fisher empirical`` the Fisher product (sec. 3.6) and ``--kl max`` the
constraint (Eq. 13); nothing else differs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torch import nn

from optexp.algos.base import register
from optexp.algos.policy_gradient import PolicyGradientAlgorithm
from optexp.algos.problem import surrogate_loss
from optexp.algos.steps import StepRule, TrustRegionRule

if TYPE_CHECKING:
    from optexp.config import TrainConfig

__all__ = ["TRPO", "surrogate_loss"]


@register("trpo")
class TRPO(PolicyGradientAlgorithm):
    """Maximize L subject to D ≤ δ by CG and a KL-checked line search (sec. 3.12)."""

    @classmethod
    def make_rule(cls, cfg: TrainConfig, policy: nn.Module) -> StepRule:
        return TrustRegionRule(
            max_kl=cfg.max_kl,
            cg_iters=cfg.cg_iters,
            backtrack_ratio=cfg.backtrack_ratio,
            max_backtracks=cfg.max_backtracks,
            adv_scale_floor=cfg.adv_scale_floor,
        )
