"""The "vanilla" policy gradient, Algorithm 2 (thesis sec. 2.6).

Returns and advantages come from the same sampler as TRPO (``--lam 1`` gives Algorithm 2's
Â_t = R_t − b(s_t) exactly; the default λ gives GAE advantages, Eq. 26); the baseline is the
value function, refit after the policy step; the policy takes ``--pg-steps`` steps of Adam (or
SGD) on −L, whose gradient at θ_old is ĝ = (1/N) Σ ∇log π(a_t|s_t) Â_t.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import nn

from optexp.algos.base import register
from optexp.algos.policy_gradient import PolicyGradientAlgorithm, PolicyGradientOptions
from optexp.algos.steps import FirstOrderRule, StepRule
from optexp.core.networks import trainable
from optexp.options import Choice, Int, Real, option


@dataclass(kw_only=True)
class VPGOptions:
    """Algorithm 2's first-order steps."""

    pg_optimizer: str = option(
        "vpg: adam or sgd (Algorithm 2)", check=Choice(options=("adam", "sgd")), default="adam"
    )
    pg_lr: float = option(
        "vpg: policy step size", check=Real(lo=0.0, hi=100.0, lo_open=True), default=0.1
    )
    pg_steps: int = option("vpg: gradient steps per batch", check=Int(lo=1, hi=10_000), default=1)


@register("vpg")
class VanillaPolicyGradient(PolicyGradientAlgorithm):
    """Algorithm 2: θ ← θ + ε ĝ by Adam (default) or SGD."""

    uses_kl = False
    options = (PolicyGradientOptions, VPGOptions)

    @classmethod
    def make_rule(cls, cfg: Any, policy: nn.Module) -> StepRule:
        return FirstOrderRule(
            params=trainable(policy),  # type: ignore[arg-type]
            optimizer=cfg.pg_optimizer,
            lr=cfg.pg_lr,
            steps=cfg.pg_steps,
        )
