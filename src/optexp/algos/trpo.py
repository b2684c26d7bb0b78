"""Trust region policy optimization (thesis sec. 3.6, Eq. 14/35), single path or vine.

TRPO is the policy-gradient loop with the trust-region step rule; ``--sampling vine`` swaps the
sampler (sec. 3.5.2), ``--fisher empirical`` the Fisher product (sec. 3.6) and ``--kl max`` the
constraint (Eq. 13); nothing else differs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import nn

from optexp.algos.base import register
from optexp.algos.policy_gradient import PolicyGradientAlgorithm, PolicyGradientOptions
from optexp.algos.problem import FisherOptions, surrogate_loss
from optexp.algos.steps import StepRule, TrustRegionRule
from optexp.errors import ConfigError
from optexp.models.policies import action_factors
from optexp.options import Choice, Int, Real, option

__all__ = ["TRPO", "surrogate_loss"]


@dataclass(kw_only=True)
class TrustRegionOptions:
    """TRPO's constraint and line search (Eq. 13/14, sec. 3.12)."""

    @staticmethod
    def unread_keys(cfg: object) -> tuple[str, ...]:
        """The floor needs the sampler's running return scale: single path only; the share of a
        move of the observation statistics it sets needs ``obs_norm_preserve`` and a floor
        (``adv_scale_floor`` 0 leaves ``all`` the only choice, so a preset's ``floor`` gives
        way to it instead of failing the build)."""
        if getattr(cfg, "sampling", "single_path") != "single_path":
            return ("adv_scale_floor", "obs_norm_absorb")  # the vine's scores are Q-values
        preserving = getattr(cfg, "obs_norm_preserve", False) and getattr(
            cfg, "normalize_obs", True
        )
        if not preserving or not getattr(cfg, "adv_scale_floor", 0.02) > 0.0:
            return ("obs_norm_absorb",)
        return ()

    max_kl: float = option(
        "trust region δ on the KL that --kl names (the mean, Eq. 14, or the max, Eq. 13)",
        check=Real(lo=0.0, hi=10.0, lo_open=True),
        default=0.01,
    )
    kl: str = option(
        "trust-region divergence: mean (Eq. 14) or max over the batch's states (Eq. 13)",
        check=Choice(options=("mean", "max")),
        default="mean",
    )
    backtrack_ratio: float = option(
        "line-search shrink factor",
        check=Real(lo=0.0, hi=1.0, lo_open=True, hi_open=True),
        default=0.8,
    )
    max_backtracks: int = option("line-search tries", check=Int(lo=1, hi=100), default=10)
    adv_scale_floor: float = option(
        "below this spread of the advantages (std(Â) over the discounted return's running std) "
        "δ shrinks as (spread / floor)², so a batch without information (every episode at the "
        "maximum) barely moves the policy; 0 = off",
        check=Real(lo=0.0, hi=10.0),
        default=0.02,
    )
    kl_units: str = option(
        "sum: δ and cg_damping bound the KL of the whole action distribution (Eq. 14, the "
        "thesis); per_factor: the KL divided by the number of action dimensions or factors "
        "|A|, Stable-Baselines3-contrib's convention (its target_kl and cg_damping are δ·|A| "
        "and damping·|A| in the thesis's units): both are multiplied by |A|",
        check=Choice(options=("sum", "per_factor")),
        default="sum",
    )
    obs_norm_absorb: str = option(
        "with obs_norm_preserve, how much of each move of the statistics the input layers "
        "absorb: all, or floor = the share 1 − √(δ'/δ) that the information floor "
        "(adv_scale_floor) took from the trust region (a batch with full information lets "
        "the statistics move the policy, one without any does not); floor_live: as floor, and "
        "after a batch the floor left whole (share 0) the statistics stay live for the next "
        "batch (updated on every step, as without obs_norm_preserve), frozen only after "
        "batches it throttled",
        check=Choice(options=("all", "floor", "floor_live")),
        default="all",
    )


@register("trpo")
class TRPO(PolicyGradientAlgorithm):
    """Maximize L subject to D ≤ δ by CG and a KL-checked line search (sec. 3.12)."""

    options = (PolicyGradientOptions, FisherOptions, TrustRegionOptions)

    @staticmethod
    def kl_scale(cfg: Any, policy: nn.Module) -> float:
        """1, or |A| under ``kl_units=per_factor``: KL/|A| ≤ δ is KL ≤ δ·|A|, and CG on
        F/|A| + λI takes the direction of F + λ|A|·I with the same step (Eq. 14's units)."""
        if cfg.kl_units != "per_factor":
            return 1.0
        try:
            return float(action_factors(policy))
        except TypeError as e:
            raise ConfigError(f"kl_units=per_factor: {e}; use --kl-units sum") from None

    @classmethod
    def damping_for(cls, cfg: Any, policy: nn.Module) -> float:
        return float(cfg.cg_damping) * cls.kl_scale(cfg, policy)

    @classmethod
    def make_rule(cls, cfg: Any, policy: nn.Module) -> StepRule:
        return TrustRegionRule(
            max_kl=cfg.max_kl * cls.kl_scale(cfg, policy),
            cg_iters=cfg.cg_iters,
            backtrack_ratio=cfg.backtrack_ratio,
            max_backtracks=cfg.max_backtracks,
            adv_scale_floor=cfg.adv_scale_floor,
        )
