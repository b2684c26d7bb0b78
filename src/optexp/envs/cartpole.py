"""Continuous cart-pole, vectorized in numpy (Barto, Sutton and Anderson 1983; thesis sec. 4.6.2).

Physics of [BSA83] integrated by Euler steps of 0.02 s: cart 1.0 kg, pole 0.1 kg, pole half-length
0.5 m, g = 9.8 m/s². The action is the force on the cart in newtons, clipped to [-10, 10]. An
episode fails when |x| > 2.4 m or |θ| > 12°; the reward is +1 per step; episodes are cut at
``max_steps`` (1000) steps. Observation: (x, ẋ, θ, θ̇).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from optexp.envs.base import StepResult
from optexp.errors import EnvError

GRAVITY = 9.8
MASS_CART = 1.0
MASS_POLE = 0.1
TOTAL_MASS = MASS_CART + MASS_POLE
HALF_LENGTH = 0.5
POLE_MASS_LENGTH = MASS_POLE * HALF_LENGTH
FORCE_MAX = 10.0
TAU = 0.02
X_LIMIT = 2.4
THETA_LIMIT = 12.0 * math.pi / 180.0


class ContinuousCartPole:
    """``N`` independent continuous cart-poles, stepped together with same-step autoreset."""

    def __init__(
        self, *, num_envs: int = 1, max_steps: int = 1000, hide_velocities: bool = False
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise EnvError(
                f"bad option for ContinuousCartPole-v0: max_steps must be an integer >= 1 (the "
                f"episode's time limit), got {max_steps!r}"
            )
        if not isinstance(hide_velocities, bool):
            raise EnvError(
                "bad option for ContinuousCartPole-v0: hide_velocities must be true or false, "
                f"got {hide_velocities!r}"
            )
        self.num_envs = num_envs
        self.max_steps = max_steps
        self.max_episode_steps = max_steps  # the VecEnv time-limit attribute
        self.hide_velocities = hide_velocities
        high = np.array([X_LIMIT * 2, np.inf, THETA_LIMIT * 2, np.inf], dtype=np.float32)
        if hide_velocities:
            high = high[[0, 2]]
        self.single_observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-FORCE_MAX, FORCE_MAX, (1,), dtype=np.float32)
        self.state = np.zeros((num_envs, 4))
        self.elapsed = np.zeros(num_envs, dtype=np.int64)
        # one RNG per sub-environment, so that one sub-environment's state (get_env_state)
        # includes everything that decides its future, reset draws included
        self.rngs = [np.random.default_rng() for _ in range(num_envs)]

    def _observe(self, state: np.ndarray) -> np.ndarray:
        obs = state[:, [0, 2]] if self.hide_velocities else state
        return obs.astype(np.float32)

    def _reset_rows(self, rows: np.ndarray) -> None:
        for i in np.flatnonzero(rows):
            self.state[i] = self.rngs[i].uniform(-0.05, 0.05, size=4)
        self.elapsed[rows] = 0

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            # sub-environment i's stream depends on (seed, i) only, not on num_envs
            seqs = np.random.SeedSequence(seed).spawn(self.num_envs)
            self.rngs = [np.random.default_rng(q) for q in seqs]
        self._reset_rows(np.ones(self.num_envs, dtype=bool))
        return self._observe(self.state)

    def step(self, actions: np.ndarray) -> StepResult:
        force = np.clip(np.asarray(actions, dtype=np.float64).reshape(self.num_envs), -10, 10)
        x, x_dot, theta, theta_dot = self.state.T
        cos, sin = np.cos(theta), np.sin(theta)
        # [BSA83] equations of motion (frictionless)
        temp = (force + POLE_MASS_LENGTH * theta_dot**2 * sin) / TOTAL_MASS
        theta_acc = (GRAVITY * sin - cos * temp) / (
            HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * cos**2 / TOTAL_MASS)
        )
        x_acc = temp - POLE_MASS_LENGTH * theta_acc * cos / TOTAL_MASS
        self.state = np.stack(
            [
                x + TAU * x_dot,
                x_dot + TAU * x_acc,
                theta + TAU * theta_dot,
                theta_dot + TAU * theta_acc,
            ],
            axis=1,
        )
        self.elapsed += 1
        terminated = (np.abs(self.state[:, 0]) > X_LIMIT) | (np.abs(self.state[:, 2]) > THETA_LIMIT)
        truncated = (self.elapsed >= self.max_steps) & ~terminated
        final_obs = self._observe(self.state)
        done = terminated | truncated
        if done.any():
            self._reset_rows(done)
        return StepResult(
            obs=self._observe(self.state),
            rewards=np.ones(self.num_envs),
            terminated=terminated,
            truncated=truncated,
            final_obs=final_obs,
        )

    def get_state(self) -> dict[str, Any]:
        return {
            "state": self.state.copy(),
            "elapsed": self.elapsed.copy(),
            "rngs": [r.bit_generator.state for r in self.rngs],
        }

    def set_state(self, state: dict[str, Any]) -> None:
        if "rngs" not in state:
            raise ValueError(
                "this cart-pole state was saved by an older optexp (one RNG shared by all "
                "sub-environments); it cannot be restored bit-exactly: start the run again"
            )
        if len(state["rngs"]) != self.num_envs:
            raise ValueError(
                f"cart-pole state has {len(state['rngs'])} sub-environments, this environment "
                f"has {self.num_envs}"
            )
        self.state = np.array(state["state"], dtype=np.float64)
        self.elapsed = np.array(state["elapsed"], dtype=np.int64)
        for r, bit_state in zip(self.rngs, state["rngs"], strict=True):
            r.bit_generator.state = bit_state

    def supports_state_restore(self) -> bool:
        return True

    def get_env_state(self, i: int) -> dict[str, Any]:
        """Sub-environment ``i``'s physics, step counter and reset RNG (the dynamics are
        deterministic; the RNG draws the initial state after the episode ends)."""
        return {
            "state": self.state[i].copy(),
            "elapsed": int(self.elapsed[i]),
            "rng": self.rngs[i].bit_generator.state,
        }

    def set_env_state(self, i: int, state: dict[str, Any]) -> None:
        self.state[i] = np.asarray(state["state"], dtype=np.float64)
        self.elapsed[i] = int(state["elapsed"])
        self.rngs[i].bit_generator.state = state["rng"]

    def close(self) -> None:
        pass
