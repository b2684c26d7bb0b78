"""Single-path sampling with GAE advantages (sec. 3.5.1 with Eq. 26): a :class:`SampleSource`.

:class:`SinglePathGAE` wraps the raw :class:`~optexp.sampling.single_path.SinglePathSampler`
(``[T, N]`` steps) and turns its batch into the :class:`~optexp.data.UpdateBatch` the policy
update reads, with Â from V_φi and the value fit's targets; the NaN/Inf guard runs on every
batch before anything reads it.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from optexp.core.advantages import discounted_returns, gae, time_baseline, time_dependent_baseline
from optexp.core.guards import check_batch_finite
from optexp.core.normalization import Normalizer
from optexp.data import Batch, EpisodeStats, Sample, UpdateBatch
from optexp.models.values import ValueFunction
from optexp.sampling.protocol import StepSampler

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
        sampler: StepSampler,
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
