"""The one batch type every sampler produces and every algorithm consumes."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor


@dataclass
class Batch:
    """A time-major batch of ``T`` steps from ``N`` environments.

    Attributes:
        obs: ``[T, N, obs_dim]`` float32, the (normalized) observations the policy acted on.
        next_obs: ``[T, N, obs_dim]`` float32, the (normalized) state each step reached, before
            any reset: the bootstrap state at a truncation.
        actions: ``[T, N, act_dim]`` float32 (continuous), ``[T, N]`` or ``[T, N, k]`` int64.
        log_probs: ``[T, N]`` log π_old(a_t|s_t) at sampling time.
        rewards: ``[T, N]`` float32, the environment's raw rewards.
        terminated: ``[T, N]`` bool, true terminal state reached.
        truncated: ``[T, N]`` bool, time limit reached.
        timesteps: ``[T, N]`` int64, the step index within its episode.
        episode_returns: undiscounted returns of the episodes that ended in this batch.
        episode_lengths: their lengths.
    """

    obs: Tensor
    next_obs: Tensor
    actions: Tensor
    log_probs: Tensor
    rewards: Tensor
    terminated: Tensor
    truncated: Tensor
    timesteps: Tensor
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)

    @property
    def num_steps(self) -> int:
        """T × N, the number of environment steps in the batch."""
        return int(self.rewards.numel())

    def flat(self, x: Tensor) -> Tensor:
        """``[T, N, ...] -> [T·N, ...]``."""
        return x.reshape(-1, *x.shape[2:])
