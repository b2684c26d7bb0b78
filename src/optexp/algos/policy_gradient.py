"""The policy-gradient family on one loop (sec. 4.6.1): sample → estimate → policy step → V fit.

:class:`PolicyGradientAlgorithm` holds what TRPO, natural gradient and vanilla policy gradient
share: a policy, a sampler (a :class:`~optexp.sampling.protocol.SampleSource`) that yields an
:class:`~optexp.sampling.batch.UpdateBatch` (single path with GAE, or vine), a value function
where the sampler needs one, and a step rule. A
subclass only says which step rule (:meth:`make_rule`).

Order within an iteration (sec. 4.6.1): advantages use V_φi; the policy steps to θ_i+1; only then
is V refit to φ_i+1, so the policy step never sees a value function fitted to its own batch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from optexp.advantages import discounted_returns, gae, time_baseline, time_dependent_baseline
from optexp.algos.base import EpisodeStats, IterationStats, PolicyGradientCounters
from optexp.algos.problem import PolicyGradientProblem
from optexp.algos.steps import StepRule
from optexp.normalization import Identity, Normalizer, RunningNormalizer
from optexp.policies import make_policy
from optexp.run.guards import check_batch_finite
from optexp.sampling.batch import Batch, UpdateBatch
from optexp.sampling.protocol import SampleSource, check_source
from optexp.sampling.single_path import SinglePathSampler
from optexp.values import ValueFitter, ValueFunction

if TYPE_CHECKING:
    from optexp.config import TrainConfig
    from optexp.envs.base import VecEnv


def obs_size(env: VecEnv) -> int:
    """The number of entries of one observation (the MLPs flatten observations of any shape)."""
    return int(np.prod(env.single_observation_space.shape))


def make_actor(cfg: TrainConfig, env: VecEnv) -> tuple[nn.Module, Normalizer]:
    """The policy network and the observation normalizer the config describes for ``env``."""
    obs_space = env.single_observation_space
    policy = make_policy(obs_space, env.single_action_space, cfg.policy_hidden, cfg.log_std_init)
    shape = tuple(int(d) for d in (obs_space.shape or ()))
    normalizer: Normalizer = (
        RunningNormalizer(shape if len(shape) != 1 else shape[0], clip=cfg.obs_clip)
        if cfg.normalize_obs
        else Identity()
    )
    return policy, normalizer


@dataclass
class Sample:
    """One iteration's data, from any sampler.

    Attributes:
        batch: what the policy update reads.
        env_steps: simulator steps this cost.
        episodes: statistics of the episodes that ended.
        value_obs, value_targets: ``[B, ...]``, ``[B]`` regression data for V (None: no V).
    """

    batch: UpdateBatch
    env_steps: int
    episodes: EpisodeStats
    value_obs: Tensor | None = None
    value_targets: Tensor | None = None


VF_TARGETS: tuple[str, ...] = ("td_lambda", "monte_carlo")
BASELINES: tuple[str, ...] = ("value_function", "time")


def complete_segments(done: Tensor) -> Tensor:
    """``[T, N]`` bool: the steps at or before each environment's last episode end in the batch
    (``done [T, N]``), i.e. those whose episode's return is complete within it."""
    return done.flip(0).to(torch.int64).cumsum(0).flip(0) > 0


class SinglePathGAE:
    """Single-path sampling (sec. 3.5.1) with GAE(γ, λ) advantages (Eq. 26) from V_φi.

    ``vf_target`` picks the value fit's targets: ``td_lambda``, V̂ = V_φi + Â (sec. 4.5, footnote),
    or ``monte_carlo``, the discounted return of Eq. (32) (bootstrapped from V_φi only where the
    batch or a time limit cut the episode). ``baseline="time"`` is sec. 4.6.3's "No VF": no value
    function (``vf`` is None), Â_t = R_t − b(k_t) with R_t the discounted return and b(k) its mean
    over the batch's trajectories at within-episode step k. R_t needs the episode's end, so
    samples of a segment the batch's end cuts (after each environment's last episode end in the
    batch) are left out of the update; a batch with no episode end raises ``ValueError``.
    """

    def __init__(
        self,
        *,
        sampler: SinglePathSampler,
        vf: ValueFunction | None,
        steps: int,
        gamma: float,
        lam: float,
        vf_target: str = "td_lambda",
        baseline: str = "value_function",
    ) -> None:
        if vf_target not in VF_TARGETS:
            raise ValueError(f"vf_target {vf_target!r} unknown: use one of {', '.join(VF_TARGETS)}")
        if baseline not in BASELINES:
            raise ValueError(f"baseline {baseline!r} unknown: use one of {', '.join(BASELINES)}")
        if (vf is None) != (baseline == "time"):
            raise ValueError(
                f"baseline {baseline!r} with vf={'None' if vf is None else 'a ValueFunction'}: "
                "the time baseline fits no value function, value_function needs one"
            )
        self.sampler = sampler
        self.vf = vf
        self.steps = steps
        self.gamma = gamma
        self.lam = lam
        self.vf_target = vf_target
        self.baseline = baseline

    def collect(self, policy: nn.Module) -> Sample:
        batch = self.sampler.collect(policy, self.steps)
        check_batch_finite(batch)  # stop before a NaN/inf from the environment reaches an update
        if self.vf is None:
            return self._no_vf(batch)
        with torch.no_grad():
            T, N = batch.rewards.shape
            values = self.vf(batch.flat(batch.obs)).view(T, N)  # V_φi, used by the policy step
            next_values = self.vf(batch.flat(batch.next_obs)).view(T, N)
        adv = gae(
            batch.rewards,
            values,
            next_values,
            batch.terminated,
            batch.truncated,
            self.gamma,
            self.lam,
        )  # Eq. (26)
        if self.vf_target == "td_lambda":
            targets = (adv + values).reshape(-1)  # TD(λ) targets V̂ = V_φi + Â (sec. 4.5, footnote)
        else:
            targets = discounted_returns(
                batch.rewards, next_values, batch.terminated, batch.truncated, self.gamma
            ).reshape(-1)  # Monte Carlo targets, Eq. (32)
        obs = batch.flat(batch.obs)
        return Sample(
            batch=UpdateBatch(obs=obs, actions=batch.flat(batch.actions), scores=adv.reshape(-1)),
            env_steps=batch.num_steps,
            episodes=EpisodeStats.of(batch.episode_returns, batch.episode_lengths),
            value_obs=obs,
            value_targets=targets,
        )

    def _no_vf(self, batch: Batch) -> Sample:
        """Sec. 4.6.3's "No VF": Â_t = R_t − b(k_t) on the samples whose episode ends here."""
        returns, _ = time_dependent_baseline(
            batch.rewards, batch.terminated, batch.truncated, batch.timesteps, self.gamma
        )  # R_t, Eq. (32)'s discounted return (checks the timesteps against the flags)
        keep = complete_segments(batch.terminated | batch.truncated)
        if not bool(keep.any()):
            T, N = batch.rewards.shape
            raise ValueError(
                f"baseline 'time' needs episodes that end within a batch, but none of the {N} "
                f"environments' episodes ended in {T} steps: raise steps_per_iter or lower num_envs"
            )
        r = returns[keep].view(-1, 1)
        b = time_baseline(r, batch.timesteps[keep].view(-1, 1))  # b(k): mean R at step k
        adv = (r - b).view(-1)  # Â_t = R_t − b(k_t), sec. 4.6.3's "No VF"
        return Sample(
            batch=UpdateBatch(obs=batch.obs[keep], actions=batch.actions[keep], scores=adv),
            env_steps=batch.num_steps,
            episodes=EpisodeStats.of(batch.episode_returns, batch.episode_lengths),
        )

    @property
    def normalizer(self) -> Normalizer:
        return self.sampler.normalizer

    def get_state(self) -> dict[str, Any]:
        return self.sampler.get_state()

    def set_state(self, state: dict[str, Any]) -> None:
        self.sampler.set_state(state)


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

    @classmethod
    def make_rule(cls, cfg: TrainConfig, policy: nn.Module) -> StepRule:
        raise NotImplementedError

    @classmethod
    def from_config(cls, cfg: TrainConfig, env: VecEnv) -> PolicyGradientAlgorithm:
        policy, normalizer = make_actor(cfg, env)
        vine = cfg.sampling == "vine"
        vf: ValueFunction | None = None
        fitter: ValueFitter | None = None
        no_vf = cfg.baseline == "time"  # sec. 4.6.3's "No VF": no value function is fitted
        if vine and no_vf:
            raise ValueError("baseline 'time' is for single_path sampling; vine uses no baseline")
        if not vine and not no_vf:
            vf = ValueFunction(obs_size(env), hidden=cfg.vf_hidden)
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
