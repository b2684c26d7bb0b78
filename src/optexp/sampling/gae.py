"""Single-path sampling (sec. 3.5.1) with GAE (Eq. 26) or chapter 3's return advantages: a
:class:`SampleSource`.

:class:`SinglePathGAE` wraps the raw :class:`~optexp.sampling.single_path.SinglePathSampler`
(``[T, N]`` steps) and turns its batch into the :class:`~optexp.data.UpdateBatch` the policy
update reads, with Â from V_φi and the value fit's targets; the NaN/Inf guard runs on every
batch before anything reads it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from optexp.core.advantages import (
    ADVANTAGES,
    discounted_returns,
    gae,
    return_advantages,
    time_dependent_baseline,
)
from optexp.core.guards import check_batch_finite
from optexp.core.normalization import Normalizer
from optexp.data import Batch, EpisodeStats, Sample, UpdateBatch
from optexp.envs.base import VecEnv
from optexp.models.values import ValueFunction
from optexp.options import Choice, Flag, Int, Real, Text, option
from optexp.sampling.protocol import DiscountOptions, StepSampler
from optexp.sampling.registry import SamplerSpec, register_sampler
from optexp.sampling.single_path import SinglePathSampler

VF_TARGETS: tuple[str, ...] = ("td_lambda", "monte_carlo")
BASELINES: tuple[str, ...] = ("value_function", "time", "none")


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

    ``advantage="returns"`` is chapter 3's single-path estimator: Q̂_t is the discounted sum of
    future rewards along the trajectory (sec. 3.5.1), and Â_t = Q̂_t − baseline with
    ``baseline`` ``none`` (Â = Q̂), ``time`` (as above) or ``value_function`` (Â = Q̂ − V(s_t),
    Algorithm 2; Q̂ bootstrapped from V where the batch or a time limit cut the episode, which
    makes it GAE(γ, 1) whatever ``lam`` is). ``none`` and ``time`` fit no value function and
    keep only complete segments. ``baseline="time"`` always uses returns (λ is not read);
    ``advantage="gae"`` with ``baseline="none"`` raises (GAE needs V).
    """

    def __init__(
        self,
        *,
        sampler: StepSampler,
        vf: ValueFunction | None,
        steps: int,
        gamma: float,
        lam: float,
        vf_target: str = "td_lambda",
        baseline: str = "value_function",
        advantage: str = "gae",
    ) -> None:
        if advantage not in ADVANTAGES:
            raise ValueError(f"advantage {advantage!r} unknown: use one of {', '.join(ADVANTAGES)}")
        if vf_target not in VF_TARGETS:
            raise ValueError(f"vf_target {vf_target!r} unknown: use one of {', '.join(VF_TARGETS)}")
        if baseline not in BASELINES:
            raise ValueError(f"baseline {baseline!r} unknown: use one of {', '.join(BASELINES)}")
        if advantage == "gae" and baseline == "none":
            raise ValueError(
                "advantage 'gae' needs a value function (Eq. 26's δ uses V): use baseline "
                "value_function, or advantage 'returns' with baseline none"
            )
        if (vf is None) != (baseline in ("time", "none")):
            raise ValueError(
                f"baseline {baseline!r} with vf={'None' if vf is None else 'a ValueFunction'}: "
                "the time and none baselines fit no value function, value_function needs one"
            )
        self.sampler = sampler
        self.vf = vf
        self.steps = steps
        self.gamma = gamma
        self.lam = lam
        self.vf_target = vf_target
        self.baseline = baseline
        self.advantage = advantage

    def collect(self, policy: nn.Module) -> Sample:
        batch = self.sampler.collect(policy, self.steps)
        check_batch_finite(batch)  # stop before a NaN/inf from the environment reaches an update
        if self.vf is None:
            return self._no_vf(batch)
        with torch.no_grad():
            T, N = batch.rewards.shape
            values = self.vf(batch.flat(batch.obs)).view(T, N)  # V_φi, used by the policy step
            next_values = self.vf(batch.flat(batch.next_obs)).view(T, N)
        returns = None
        if self.advantage == "returns" or self.vf_target == "monte_carlo":
            returns = discounted_returns(
                batch.rewards, next_values, batch.terminated, batch.truncated, self.gamma
            )  # Eq. (32), bootstrapped from V where the episode was cut
        lam_adv = gae(
            batch.rewards,
            values,
            next_values,
            batch.terminated,
            batch.truncated,
            self.gamma,
            self.lam,
        )  # Eq. (26)
        if self.advantage == "gae":
            adv = lam_adv
        else:  # sec. 3.5.1's Q̂ minus V (Algorithm 2)
            assert returns is not None
            adv = return_advantages("value_function", returns, values=values)
        if self.vf_target == "td_lambda":
            targets = (lam_adv + values).reshape(-1)  # TD(λ) V̂ = V_φi + Â (sec. 4.5, footnote)
        else:
            assert returns is not None
            targets = returns.reshape(-1)  # Monte Carlo targets, Eq. (32)
        obs = batch.flat(batch.obs)
        return Sample(
            batch=UpdateBatch(
                obs=obs,
                actions=batch.flat(batch.actions),
                scores=adv.reshape(-1),
                score_scale=self.sampler.return_scale,
            ),
            env_steps=batch.num_steps,
            episodes=EpisodeStats.of(batch.episode_returns, batch.episode_lengths),
            value_obs=obs,
            value_targets=targets,
        )

    def _no_vf(self, batch: Batch) -> Sample:
        """Â_t = R_t − b(k_t) (sec. 4.6.3's "No VF", ``time``) or Â_t = R_t (``none``, sec.
        3.5.1's Q̂) on the samples whose episode ends here."""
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
        k = batch.timesteps[keep].view(-1, 1)
        adv = return_advantages(self.baseline, r, timesteps=k).view(-1)  # Q̂ − b(k) or Q̂
        return Sample(
            batch=UpdateBatch(
                obs=batch.obs[keep],
                actions=batch.actions[keep],
                scores=adv,
                score_scale=self.sampler.return_scale,
            ),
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


@dataclass(kw_only=True)
class SinglePathOptions(DiscountOptions):
    """Single-path sampling with GAE (sec. 3.5.1, Eq. 26): batch, λ, targets, baseline."""

    steps_per_iter: int = option(
        "environment steps per iteration (batch size; a multiple of num_envs)",
        check=Int(lo=1, hi=10**7),
        default=20000,
    )
    lam: float = option("GAE λ (Eq. 26)", check=Real(lo=0.0, hi=1.0), default=0.97)
    vf_target: str = option(
        "value-fit targets: td_lambda (V + GAE, sec. 4.5's footnote) or monte_carlo (the "
        "discounted return, Eq. 32)",
        check=Choice(options=("td_lambda", "monte_carlo")),
        default="td_lambda",
    )
    advantage: str = option(
        "single-path advantage estimator: gae (GAE(γ, λ) from V, Eq. 26) or returns (chapter "
        "3's Q̂, the discounted sum of future rewards along the trajectory, sec. 3.5.1, minus "
        "--baseline)",
        check=Choice(options=("gae", "returns")),
        default="gae",
    )
    baseline: str = option(
        "policy-gradient baseline: value_function (a fitted V: GAE's δ, or Q̂ − V with "
        "--advantage returns, Algorithm 2), time (sec. 4.6.3's 'No VF': the batch's mean return "
        "at each timestep; always on returns, no value function is fitted) or none (raw Q̂; "
        "needs --advantage returns)",
        check=Choice(options=("value_function", "time", "none")),
        default="value_function",
    )
    normalize_rewards: bool = option(
        "scale rewards by the running std of the discounted return", check=Flag(), default=False
    )
    backend: str = option(
        "where single-path sampling runs: local (this process) or ray (--workers Ray actors, "
        "each with its own vector env; the observation normalizer is then updated once per "
        "batch; pip install 'optexp[ray]')",
        check=Choice(options=("local", "ray")),
        default="local",
    )
    workers: int = option(
        "Ray sampling actors for --backend ray (each steps num_envs / workers environments)",
        check=Int(lo=1, hi=4096),
        resumable=True,  # the batch does not depend on the number of actors
        default=2,
    )
    ray_address: str = option(
        "Ray cluster address for --backend ray (e.g. from `ray start --head`; default: start "
        "a local Ray)",
        check=Text(),
        resumable=True,
        default="",
    )


def build_single_path(
    cfg: Any, env: VecEnv, normalizer: Normalizer, vf: ValueFunction | None
) -> SinglePathGAE:
    """The single-path source for ``cfg`` (its :class:`SinglePathOptions`, γ and seed)."""
    sampler: StepSampler
    if cfg.backend == "ray":  # Ray actors (optexp.sampling.ray_sampler; imports Ray)
        from optexp.sampling.ray_sampler import RaySampler

        sampler = RaySampler.from_config(cfg, env, normalizer)
    else:
        sampler = SinglePathSampler(
            env=env,
            normalizer=normalizer,
            seed=cfg.seed,
            reward_scale_gamma=cfg.gamma if cfg.normalize_rewards else None,
            return_gamma=cfg.gamma,  # the scale TRPO's step compares the advantages with
        )
    return SinglePathGAE(
        sampler=sampler,
        vf=vf,
        steps=cfg.steps_per_iter,
        gamma=cfg.gamma,
        lam=cfg.lam,
        vf_target=cfg.vf_target,
        baseline=cfg.baseline,
        advantage=cfg.advantage,
    )


def _single_path_unread(cfg: Any) -> tuple[str, ...]:
    """Keys of the single-path options this baseline (and backend) does not read."""
    ray = () if cfg.backend == "ray" else ("workers", "ray_address")
    if cfg.baseline == "time":  # always on returns: no λ, no estimator choice, no V targets
        return ("lam", "vf_target", "advantage", *ray)
    if cfg.baseline == "none":  # raw Q̂ (advantage returns): no λ, no V
        return ("lam", "vf_target", *ray)
    return ray


def _single_path_steps(cfg: Any, source: SinglePathGAE) -> int:
    n = source.sampler.env.num_envs
    return -(-source.steps // n) * n  # T = ⌈steps / N⌉ vector steps of N environments


register_sampler(
    SamplerSpec(
        name="single_path",
        options=(SinglePathOptions,),
        uses_value_function=lambda cfg: cfg.baseline == "value_function",
        unread=_single_path_unread,
        max_steps=_single_path_steps,
        build=build_single_path,
    )
)
