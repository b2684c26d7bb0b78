"""Small custom environments for the tests (importable as ``optexp_test_envs:...``).

Importing the module registers ``optexp_test_envs:Drift-v0`` style ids with Gymnasium.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class Drift(gym.Env):
    """1-D point: action moves it, reward = −|x|; 50-step episodes.

    Its whole state goes through ``get_state()`` / ``set_state(s)`` (the custom-env protocol
    optexp's checkpoints use), so a resumed run is bit for bit.
    """

    def __init__(
        self,
        scale: float = 1.0,
        bad_step: int = -1,
        bad_value: float = np.nan,
        bad_what: str = "reward",
    ):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.scale = scale
        self.pos = np.zeros(2)
        self.t = 0
        self.total_steps = 0
        self.bad_step = bad_step
        self.bad_value = float(bad_value)  # "inf" as text: JSON kwargs are finite
        self.bad_what = bad_what

    def reset(self, *, seed: int | None = None, options: Any = None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-1, 1, 2)
        self.t = 0
        return self.pos.astype(np.float32), {}

    def get_state(self) -> dict[str, Any]:
        return {"pos": self.pos.copy(), "t": self.t, "total": self.total_steps}

    def set_state(self, s: dict[str, Any]) -> None:
        self.pos, self.t, self.total_steps = np.array(s["pos"]), int(s["t"]), int(s["total"])

    def step(self, action):
        self.pos = self.pos + self.scale * np.array([float(action[0]), 0.0]) * 0.1
        self.t += 1
        self.total_steps += 1
        reward = -abs(self.pos[0])
        obs = self.pos.astype(np.float32)
        if self.total_steps == self.bad_step:
            if self.bad_what == "reward":
                reward = self.bad_value
            else:
                obs = np.full_like(obs, self.bad_value)
        return obs, float(reward), False, self.t >= 50, {}


_made: list[int] = []


class Opaque(Drift):
    """A Drift without the state protocol (optexp cannot save its episodes)."""

    get_state = None  # type: ignore[assignment]


def make_drift(scale: float = 1.0) -> gym.Env:
    """A factory: a callable returning a gymnasium.Env."""
    return Drift(scale=scale)


def make_bad_second(
    bad_step: int = 250, bad_value: float = float("nan"), bad_what: str = "reward"
) -> gym.Env:
    """Every second env made returns a non-finite reward (or observation) at its
    ``bad_step``-th step."""
    _made.append(1)
    k = len(_made) - 1
    return Drift(bad_step=bad_step if k % 2 == 1 else -1, bad_value=bad_value, bad_what=bad_what)


class DictActions(Drift):
    def __init__(self) -> None:
        super().__init__()
        self.action_space = gym.spaces.Dict({"a": gym.spaces.Discrete(2)})


class ImageObs(Drift):
    def __init__(self) -> None:
        super().__init__()
        self.observation_space = gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)


class ShapedObs(Drift):
    """A Drift whose observation is ``[2, 3]`` (the position, repeated): obs of any shape."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2, 3), np.float32)

    def reset(self, *, seed: int | None = None, options: Any = None):
        obs, info = super().reset(seed=seed, options=options)
        return np.repeat(obs[:, None], 3, 1), info

    def step(self, action):
        obs, *rest = super().step(action)
        return (np.repeat(obs[:, None], 3, 1), *rest)


class AtMax(Drift):
    """A solved task: reward 1 every step whatever the action, never terminated, cut by the time
    limit at 50 steps; every episode has the maximum return 50, so a batch holds no information
    about the actions (the advantages are the value function's residual error only)."""

    def step(self, action):
        obs, _, term, trunc, info = super().step(action)
        return obs, 1.0, term, trunc, info


gym.register("optexp_test_envs/Drift-v0", entry_point=Drift, max_episode_steps=50)
gym.register("optexp_test_envs/DictActions-v0", entry_point=DictActions)
gym.register("optexp_test_envs/ImageObs-v0", entry_point=ImageObs)
gym.register("optexp_test_envs/ShapedObs-v0", entry_point=ShapedObs, max_episode_steps=50)
gym.register("optexp_test_envs/AtMax-v0", entry_point=AtMax, max_episode_steps=50)


def make_opaque() -> gym.Env:
    return Opaque()


class Faulty(Drift):
    """A Drift with one fault (issue 23): ``reset`` or ``step`` raises, the observation does not
    match the declared space, or the reward is a string; at the ``at``-th call."""

    def __init__(self, fault: str = "step", at: int = 3) -> None:
        super().__init__()
        self.fault, self.at, self.calls = fault, at, 0

    def reset(self, *, seed: int | None = None, options: Any = None):
        if self.fault == "reset":
            raise RuntimeError("the simulator failed to start")
        obs, info = super().reset(seed=seed, options=options)
        if self.fault == "obs" and self.at == 0:
            obs = np.zeros(3, np.float32)
        return obs, info

    def step(self, action):
        self.calls += 1
        obs, rew, term, trunc, info = super().step(action)
        if self.calls >= self.at:
            if self.fault == "step":
                raise RuntimeError("the simulator diverged")
            if self.fault == "obs":
                obs = np.zeros(3, np.float32)
            if self.fault == "reward":
                rew = "high"  # type: ignore[assignment]
        return obs, rew, term, trunc, info


def make_faulty(fault: str = "step", at: int = 3) -> gym.Env:
    return Faulty(fault=fault, at=at)


def make_huge_reward(value: float = 1e300, at: int = 5) -> gym.Env:
    """A Drift whose ``at``-th step's reward is ``value`` (finite, beyond float32)."""
    return Drift(bad_step=at, bad_value=value)
