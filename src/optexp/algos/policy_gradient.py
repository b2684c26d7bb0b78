"""The policy-gradient family on one loop (sec. 4.6.1): sample → estimate → policy step → V fit.

:class:`PolicyGradientAlgorithm` holds what TRPO, natural gradient and vanilla policy gradient
share: a policy, a sampler (a :class:`~optexp.sampling.protocol.SampleSource`) that yields an
:class:`~optexp.data.UpdateBatch` (single path with GAE, or vine), a value function
where the sampler needs one, and a step rule. A
subclass only says which step rule (:meth:`make_rule`).

Order within an iteration (sec. 4.6.1): advantages use V_φi; the policy steps to θ_i+1; only then
is V refit to φ_i+1, so the policy step never sees a value function fitted to its own batch.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from optexp.algos.base import IterationStats, PolicyGradientCounters
from optexp.algos.problem import PolicyGradientProblem
from optexp.algos.steps import PolicyStepStats, StepRule, TrustRegionRule
from optexp.core.normalization import Normalizer, RunningNormalizer
from optexp.data import EpisodeStats, stat
from optexp.errors import ConfigError
from optexp.models.reparam import (
    absorbed_fraction,
    input_layer,
    move_kl,
    sync_preserving,
    unclipped,
)
from optexp.models.values import ValueFitStats, ValueFitter, ValueFunction
from optexp.options import Flag, option
from optexp.sampling.protocol import SampleSource, check_source


@dataclass(frozen=True, kw_only=True)
class NormalizerMoveStats:
    """What a move of the observation statistics did to the policy (``obs_norm_preserve``)."""

    obs_norm_absorbed: float = stat(
        "share α of this iteration's move of the observation statistics that the input layers "
        "absorbed (1 with obs_norm_absorb=all)"
    )
    kl_obs_norm: float = stat(
        "mean KL(π before ‖ π after) on the batch's first 4,096 states (those without a "
        "clipped feature; NaN if none) from the move of the observation statistics alone, "
        "after the absorbed share (0 when all is absorbed); it comes on top of the step's kl"
    )


class PolicyGradientAlgorithm:
    """Sampler → policy step (a :class:`PolicyGradientProblem` and a :class:`StepRule`) → V fit.

    Subclasses set :attr:`uses_value_function` and implement :meth:`make_rule`.
    """

    name: ClassVar[str] = "policy_gradient"
    # the batch states (the first ones) on which kl_obs_norm measures a move of the statistics
    MOVE_STATES: ClassVar[int] = 4096
    # whether the step rule reads the trust region's divergence (--kl); the fixed-step rules
    # (npg, vpg) do not, and their problem keeps the mean KL whatever --kl says
    uses_kl: ClassVar[bool] = True
    # the options dataclasses it reads besides the sampler's; it collects through a sampler
    options: ClassVar[tuple[type, ...]] = ()
    uses_sampler: ClassVar[bool] = True

    def __init__(
        self,
        *,
        policy: nn.Module,
        source: SampleSource,
        rule: StepRule,
        vf: ValueFunction | None,
        fitter: ValueFitter | None,
        kl: str = "mean",
        fisher: str = "analytic",
        damping: float = 0.1,
        fvp_subsample: float = 1.0,
        normalize_advantages: bool = True,
        obs_norm_preserve: bool = False,
        obs_norm_absorb: str = "all",
        seed: int = 0,
    ) -> None:
        self.policy = policy
        self.source = check_source(source)
        self.rule = rule
        self.vf = vf
        self.fitter = fitter
        self.kl = kl
        self.fisher = fisher
        self.damping = damping
        self.fvp_subsample = fvp_subsample
        self.normalize_advantages = normalize_advantages
        self.obs_norm_preserve = obs_norm_preserve and isinstance(
            self.source.normalizer, RunningNormalizer
        )
        # the networks whose input layers absorb a move of the observation statistics
        self._preserved: list[nn.Module] = [policy] if vf is None else [policy, vf]
        if self.obs_norm_preserve:
            bad = [type(n).__name__ for n in self._preserved if input_layer(n) is None]
            if bad:
                raise ConfigError(
                    f"obs_norm_preserve needs the mlp torso: {', '.join(bad)} does not read the "
                    "normalized observation through a linear layer; use --no-obs-norm-preserve"
                )
        if obs_norm_absorb not in ("all", "floor", "floor_live"):
            raise ConfigError(
                f"unknown obs_norm_absorb {obs_norm_absorb!r}: use one of all, floor, floor_live"
            )
        floorless = not isinstance(rule, TrustRegionRule) or not rule.adv_scale_floor > 0.0
        if obs_norm_absorb != "all" and self.obs_norm_preserve and floorless:
            raise ConfigError(
                f"obs_norm_absorb={obs_norm_absorb} scales the absorbed move by the trust region "
                "the information floor leaves (δ'/δ): it needs --algo trpo with adv_scale_floor "
                "> 0; use obs_norm_absorb=all"
            )
        self.obs_norm_absorb = obs_norm_absorb
        self.generator = torch.Generator().manual_seed(seed)
        # run totals for progress.csv: rejected steps and CG stops at pᵀAp ≤ 0
        self.rejected_total = 0
        self.nonpositive_total = 0

    @property
    def stats_types(self) -> tuple[type, ...]:
        """progress.csv's columns: the episodes, the step rule's record, the run totals and the
        value fit (empty cells where no value function is fitted)."""
        rule_stats = getattr(self.rule, "stats_type", PolicyStepStats)
        out = (EpisodeStats, rule_stats, PolicyGradientCounters, ValueFitStats)
        return (*out, NormalizerMoveStats) if self.obs_norm_preserve else out

    @classmethod
    def make_rule(cls, cfg: Any, policy: nn.Module) -> StepRule:
        raise NotImplementedError

    @classmethod
    def damping_for(cls, cfg: Any, policy: nn.Module) -> float:
        """The damping added to the Fisher matrix (``cg_damping``; TRPO scales it with
        ``kl_units``)."""
        return float(cfg.cg_damping)

    def iteration(self) -> IterationStats:
        t0 = time.perf_counter()
        # floor_live after a batch the floor left whole: this batch acts with live statistics;
        # keep the ones it starts from, its move is measured from them
        start = None
        norm0 = self.source.normalizer
        if self.obs_norm_preserve and isinstance(norm0, RunningNormalizer) and norm0.released:
            mean0, inv_std0 = norm0.stats()
            start = (mean0.copy(), inv_std0.copy())
        sample = self.source.collect(self.policy)
        t1 = time.perf_counter()
        problem = PolicyGradientProblem(
            policy=self.policy,
            batch=sample.batch,
            kl=self.kl,  # type: ignore[arg-type]
            fisher=self.fisher,  # type: ignore[arg-type]
            damping=self.damping,
            fvp_subsample=self.fvp_subsample,
            normalize_scores=self.normalize_advantages,
            generator=self.generator,
        )
        pstats = self.rule.step(problem)
        self.rejected_total += int(pstats.step_accepted == 0.0)
        self.nonpositive_total += int(pstats.cg_nonpositive_curvature > 0)
        t2 = time.perf_counter()
        vstats = None
        if self.fitter is not None and sample.value_obs is not None:
            assert sample.value_targets is not None
            vstats = self.fitter.fit(sample.value_obs, sample.value_targets)  # φ_i+1 after θ_i+1
        extra: dict[str, float] = {}
        if self.obs_norm_preserve:
            # the next batch normalizes by the statistics of every observation so far; π_θi+1
            # and V_φi+1 stay the same functions of the raw observation (models/reparam.py),
            # or with obs_norm_absorb=floor change by the share the information floor allows
            norm = self.source.normalizer
            assert isinstance(norm, RunningNormalizer)
            fraction = 1.0
            if self.obs_norm_absorb in ("floor", "floor_live"):
                assert isinstance(self.rule, TrustRegionRule)
                fraction = absorbed_fraction(pstats.kl_limit, self.rule.max_kl)
            obs = sample.batch.obs
            assert isinstance(obs, torch.Tensor)
            states = unclipped(obs[: self.MOVE_STATES], norm.clip)
            with torch.no_grad():
                before = self.policy(states) if states.shape[0] else None
            # floor_live: a batch that acted with live statistics moved from the ones it
            # started with; its whole drift is absorbed in this batch's share, as a frozen
            # batch's move would be
            old, new = sync_preserving(norm, self._preserved, fraction, start=start)
            if self.obs_norm_absorb == "floor_live" and fraction == 0.0:
                # a batch with full information: the next one acts with live statistics, as
                # without obs_norm_preserve (the running ones equal the acting ones here)
                norm.release()
            extra = {
                "obs_norm_absorbed": fraction,
                # a live batch's states were normalized by statistics that changed during it:
                # their raw observations cannot be recovered, so the move's KL is not measured
                "kl_obs_norm": math.nan
                if start is not None
                else move_kl(self.policy, before, states, old, new, norm.clip),
            }
        t3 = time.perf_counter()
        return IterationStats(
            env_steps=sample.env_steps,
            episodes=sample.episodes,
            time_sampling=t1 - t0,
            time_policy=t2 - t1,
            time_value=t3 - t2,
            policy=pstats,
            value=vstats,
            counters=PolicyGradientCounters(
                rejected_steps_total=self.rejected_total,
                cg_nonpositive_total=self.nonpositive_total,
            ),
            extra=extra,
        )

    @property
    def normalizer(self) -> Normalizer:
        return self.source.normalizer

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "policy": self.policy.state_dict(),
            "sampler": self.source.get_state(),
            "algo": {
                "generator": self.generator.get_state(),
                "rule": self.rule.state_dict(),
                "rejected_total": self.rejected_total,
                "nonpositive_total": self.nonpositive_total,
            },
        }
        if self.vf is not None and self.fitter is not None:
            out["vf"] = self.vf.state_dict()
            out["fitter"] = self.fitter.state_dict()
        return out

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.policy.load_state_dict(s["policy"])
        self.source.set_state(s["sampler"])
        self.generator.set_state(s["algo"]["generator"])
        self.rule.load_state_dict(s["algo"].get("rule", {}))
        self.rejected_total = int(s["algo"].get("rejected_total", 0))
        self.nonpositive_total = int(s["algo"].get("nonpositive_total", 0))
        if self.vf is not None and self.fitter is not None:
            self.vf.load_state_dict(s["vf"])
            self.fitter.load_state_dict(s["fitter"])


@dataclass(kw_only=True)
class PolicyGradientOptions:
    """What every policy-gradient step reads of the batch's scores, and how its observation
    normalizer may move."""

    @staticmethod
    def unread_keys(cfg: object) -> tuple[str, ...]:
        """Without observation normalization there are no statistics to move: a preset's
        ``obs_norm_preserve`` gives way, an explicit one is refused as having no effect."""
        if not getattr(cfg, "normalize_obs", True):
            return ("obs_norm_preserve",)
        return ()

    normalize_advantages: bool = option(
        "standardize advantages per batch (a deviation from Eq. 35: centering changes the "
        "direction)",
        check=Flag(),
        default=True,
    )
    obs_norm_preserve: bool = option(
        "move the observation statistics once an iteration, after the "
        "policy step and the value fit, and rewrite the policy's and value function's input "
        "layers so that neither changes its function (the trust region then bounds every "
        "change of the policy; optexp.models.reparam)",
        check=Flag(),
        default=False,
    )
