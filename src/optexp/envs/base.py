"""The one small vector-environment interface every sampler uses."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from optexp.errors import EnvError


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
        scores: ``[N]`` float64 the game's own reward where ``rewards`` are transformed for
            learning (Atari's clipped rewards); episode returns sum these. None: ``rewards``.
    """

    obs: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    final_obs: np.ndarray
    scores: np.ndarray | None = field(default=None, kw_only=True)

    @property
    def score(self) -> np.ndarray:
        """``[N]`` what episode returns add up: ``scores``, else ``rewards``."""
        return self.rewards if self.scores is None else self.scores


class VecEnv(Protocol):
    """``N`` environments stepped together; episodes reset within the step that ends them."""

    # read-only members, so a backend may narrow them (e.g. a ``gym.spaces.Box`` attribute)
    @property
    def num_envs(self) -> int: ...

    @property
    def single_observation_space(self) -> gym.Space: ...

    @property
    def single_action_space(self) -> gym.Space: ...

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


@runtime_checkable
class PartedVecEnv(VecEnv, Protocol):
    """A :class:`VecEnv` whose copies are stepped in parts, each on its own threads, so that a
    caller can work on one part while the others step (the Atari backend's halves: the
    single-path sampler infers for one half while the other emulates)."""

    @property
    def parts(self) -> list[slice]:
        """The parts' rows, in order, covering ``0 .. N``."""
        ...

    def send_part(self, p: int, actions: np.ndarray) -> None:
        """Start a step of part ``p`` with its rows' ``actions``."""
        ...

    def recv_part(self, p: int) -> StepResult:
        """Wait for part ``p``'s step; the :class:`StepResult` of its rows."""
        ...


class RestorableVecEnv(VecEnv, Protocol):
    """A :class:`VecEnv` whose sub-environments can be saved and restored one at a time (vine
    sampling, sec. 3.5.2: branch rollouts start from states of the trunk)."""

    def get_env_state(self, i: int) -> dict[str, Any]:
        """Everything that determines sub-environment ``i``'s future given the actions:
        simulator state, its RNG and its time-limit counter."""
        ...

    def set_env_state(self, i: int, state: dict[str, Any]) -> None:
        """Put sub-environment ``i`` into a state from :meth:`get_env_state` (of any copy of
        the same environment)."""
        ...


def check_restorable(env: VecEnv, env_id: str) -> RestorableVecEnv:
    """``env`` if it can save and restore sub-environment states, else :class:`EnvError`."""
    ok = getattr(env, "supports_state_restore", None)
    if not (callable(ok) and ok()):
        raise EnvError(
            f"environment {env_id!r} cannot save and restore its state, which vine sampling "
            "needs (supported: ContinuousCartPole-v0, every MuJoCo task, classic-control tasks "
            "with a state vector); use --sampling single_path"
        )
    return env  # type: ignore[return-value]
