"""Natural policy gradient [Kak02] (thesis sec. 3.7-3.8.1): θ + (1/λ) A⁻¹ g, fixed step size.

It differs from TRPO only in the step rule: a fixed penalty coefficient λ (``--npg-step-size``
is 1/λ) instead of the KL constraint and line search. The thesis swept the step size in factors
of three (``optexp reproduce figure4`` does the same).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import nn

from optexp.algos.base import register
from optexp.algos.policy_gradient import PolicyGradientAlgorithm, PolicyGradientOptions
from optexp.algos.problem import FisherOptions
from optexp.algos.steps import NaturalGradientRule, StepRule
from optexp.options import Real, option


@dataclass(kw_only=True)
class NPGOptions:
    """The natural gradient's fixed step (sec. 3.7)."""

    npg_step_size: float = option(
        "npg: the fixed step size 1/λ of θ + (1/λ) A⁻¹g (sec. 3.7)",
        check=Real(lo=0.0, hi=1e6, lo_open=True),
        default=3.0,
    )


@register("npg")
class NaturalPolicyGradient(PolicyGradientAlgorithm):
    """θ_new = θ_old + step_size · A⁻¹ g (sec. 3.7), A⁻¹ g by conjugate gradient."""

    uses_kl = False
    options = (PolicyGradientOptions, FisherOptions, NPGOptions)

    @classmethod
    def make_rule(cls, cfg: Any, policy: nn.Module) -> StepRule:
        return NaturalGradientRule(step_size=cfg.npg_step_size, cg_iters=cfg.cg_iters)
