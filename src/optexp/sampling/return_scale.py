"""The running scale of the discounted return, and reward scaling by it.

Each environment keeps the forward discounted sum ``d_t = γ d_{t-1} + r_t`` (reset at episode
ends); the running variance of every ``d_t`` seen estimates the return's scale (Stable-Baselines3's
``VecNormalize`` and Tianshou's reward normalization use the same quantity). Two users:

- reward scaling (``normalize_rewards``): a batch's rewards are divided by the scale as of the
  end of that batch, one factor for the whole batch;
- the trust region's information floor (``adv_scale_floor``), which compares the advantages'
  spread with the scale in the units of the rewards handed to learning.

Why one factor per batch, not a running one per step: after the first vector step every ``d`` is
that step's reward, and ``N`` environments that start alike give a variance near 0, so a per-step
factor multiplies the first rewards of a run by up to ``1/sqrt(eps)`` (≈ 1e4 on Hopper-v5 with 8
environments). Over a whole batch the variance pools many steps and every reward of the batch is
on one scale, as the advantages and value targets computed from them assume.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from optexp.core.normalization import RunningNormalizer

EPS = 1e-8


class ReturnScale:
    """Tracks ``Var[d]`` for ``N`` environments; scales rewards by it when asked.

    Args:
        num_envs: ``N``.
        gamma: the γ of ``d`` (None: nothing is tracked and nothing is scaled).
        scale_rewards: divide each batch's rewards by ``sqrt(Var[d] + 1e-8)``.
    """

    def __init__(self, *, num_envs: int, gamma: float | None, scale_rewards: bool) -> None:
        if scale_rewards and gamma is None:
            raise ValueError("reward scaling needs the γ of the discounted return")
        self.gamma = gamma
        self.scale_rewards = scale_rewards
        self.disc_return = np.zeros(num_envs)
        self.stats = RunningNormalizer(1)

    def step(self, rewards: np.ndarray, done: np.ndarray) -> None:
        """Fold one vector step: ``rewards [N]`` raw, ``done [N]`` terminated or truncated."""
        if self.gamma is None:
            return
        self.disc_return = self.disc_return * self.gamma + rewards
        self.stats.update(self.disc_return[:, None])
        self.disc_return[done] = 0.0

    def scale_batch(self, rewards: np.ndarray) -> np.ndarray:
        """``rewards [T, N]`` raw → the rewards handed to learning (scaled in place when
        ``scale_rewards``; call after the batch's steps were folded)."""
        if self.scale_rewards:
            rewards *= np.float32(1.0 / np.sqrt(self.stats.var[0] + EPS))
        return rewards

    @property
    def return_scale(self) -> float | None:
        """``sqrt(Var[d])`` in the units of the rewards handed to learning: 1 when they are
        scaled by it, that of the raw rewards otherwise; None when not tracked or not known."""
        if self.gamma is None or self.stats.count < 2:
            return None
        if self.scale_rewards:
            return 1.0
        return float(np.sqrt(self.stats.var[0]))

    def state_dict(self) -> dict[str, Any]:
        """Under the keys the samplers' checkpoints have always used."""
        return {"disc_return": self.disc_return.copy(), "return_stats": self.stats.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.disc_return = np.array(state["disc_return"])
        self.stats.load_state_dict(state["return_stats"])
