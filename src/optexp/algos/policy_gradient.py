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

import time
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import nn

from optexp.algos.base import IterationStats, PolicyGradientCounters
from optexp.algos.problem import PolicyGradientProblem
from optexp.algos.steps import PolicyStepStats, StepRule
from optexp.core.normalization import Normalizer
from optexp.data import EpisodeStats
from optexp.models.actor import actor_from_config, obs_size
from optexp.models.values import ValueFitStats, ValueFitter, ValueFunction
from optexp.sampling.gae import SinglePathGAE
from optexp.sampling.protocol import SampleSource, check_source
from optexp.sampling.single_path import SinglePathSampler

if TYPE_CHECKING:
    from optexp.config import TrainConfig
    from optexp.envs.base import VecEnv


class PolicyGradientAlgorithm:
    """Sampler → policy step (a :class:`PolicyGradientProblem` and a :class:`StepRule`) → V fit.

    Subclasses set :attr:`uses_value_function` and implement :meth:`make_rule`.
    """

    name: ClassVar[str] = "policy_gradient"
    # whether the step rule reads the trust region's divergence (--kl); the fixed-step rules
    # (npg, vpg) do not, and their problem keeps the mean KL whatever --kl says
    uses_kl: ClassVar[bool] = True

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
        self.generator = torch.Generator().manual_seed(seed)
        # run totals for progress.csv: rejected steps and CG stops at pᵀAp ≤ 0
        self.rejected_total = 0
        self.nonpositive_total = 0

    @property
    def stats_types(self) -> tuple[type, ...]:
        """progress.csv's columns: the episodes, the step rule's record, the run totals and the
        value fit (empty cells where no value function is fitted)."""
        rule_stats = getattr(self.rule, "stats_type", PolicyStepStats)
        return (EpisodeStats, rule_stats, PolicyGradientCounters, ValueFitStats)

    @classmethod
    def make_rule(cls, cfg: TrainConfig, policy: nn.Module) -> StepRule:
        raise NotImplementedError

    @classmethod
    def from_config(cls, cfg: TrainConfig, env: VecEnv) -> PolicyGradientAlgorithm:
        policy, normalizer = actor_from_config(cfg, env)
        vine = cfg.sampling == "vine"
        vf: ValueFunction | None = None
        fitter: ValueFitter | None = None
        # sec. 4.6.3's "No VF" (time) and raw Q̂ (none, sec. 3.5.1): no value function is fitted
        no_vf = cfg.baseline in ("time", "none")
        if vine and cfg.baseline == "time":
            raise ValueError(
                f"baseline {cfg.baseline!r} is for single_path sampling; vine uses no baseline"
            )
        if not vine and not no_vf:
            space = env.single_observation_space
            vf = ValueFunction(
                obs_size(space),
                hidden=cfg.vf_hidden,
                torso=cfg.vf_torso,
                obs_shape=tuple(int(d) for d in space.shape),
            )
        reward_gamma = cfg.gamma if cfg.normalize_rewards else None
        source: SampleSource
        if vine:
            from optexp.sampling.vine import VineSampler

            source = VineSampler.from_config(cfg, env, normalizer)
        else:
            sampler = SinglePathSampler(
                env=env, normalizer=normalizer, seed=cfg.seed, reward_scale_gamma=reward_gamma
            )
            source = SinglePathGAE(
                sampler=sampler,
                vf=vf,
                steps=cfg.steps_per_iter,
                gamma=cfg.gamma,
                lam=cfg.lam,
                vf_target=cfg.vf_target,
                baseline=cfg.baseline,
                advantage=cfg.advantage,
            )
        rule = cls.make_rule(cfg, policy)
        if vf is not None:
            fitter = ValueFitter(
                vf,
                method=cfg.vf_fit,
                max_kl=cfg.vf_max_kl,
                iters=cfg.vf_iters,
                lr=cfg.vf_lr,
                batch_size=cfg.vf_batch_size,
                cg_iters=cfg.vf_cg_iters,
                damping=cfg.vf_damping,
                seed=cfg.seed + 2,
            )
        return cls(
            policy=policy,
            source=source,
            rule=rule,
            vf=vf,
            fitter=fitter,
            kl=cfg.kl if cls.uses_kl else "mean",
            fisher=cfg.fisher,
            damping=cfg.cg_damping,
            fvp_subsample=cfg.fvp_subsample,
            normalize_advantages=cfg.normalize_advantages,
            seed=cfg.seed + 1,
        )

    def iteration(self) -> IterationStats:
        t0 = time.perf_counter()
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
