"""The one small vector-environment interface every sampler uses."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np


class EnvError(ValueError):
    """A bad environment id or option (reported as one line by the CLI)."""


@dataclass
class StepResult:
    """One step of ``N`` environments with same-step autoreset.

    Attributes:
        obs: ``[N, obs_dim]`` observations to act on next (reset observations where an episode
            ended).
        rewards: ``[N]`` float64 rewards of this step.
        terminated: ``[N]`` bool, a true terminal state was reached (V = 0).
        truncated: ``[N]`` bool, a time limit cut the episode (bootstrap from ``final_obs``).
        final_obs: ``[N, obs_dim]`` the state each step reached, before any reset: equal to
            ``obs`` where no episode ended.
    """

    obs: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: np.ndarray


class VecEnv(Protocol):
    """``N`` environments stepped together; episodes reset within the step that ends them."""

    num_envs: int
    single_observation_space: gym.Space
    single_action_space: gym.Space

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset all environments; returns ``[N, obs_dim]``."""
        ...

    def step(self, actions: np.ndarray) -> StepResult:
        """Apply ``actions [N, ...]`` (clipped to the action space's bounds)."""
        ...

    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue exactly from here (physics, RNGs, step counters)."""
        ...

    def set_state(self, state: dict[str, Any]) -> None: ...

    def close(self) -> None: ...
