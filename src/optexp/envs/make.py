"""``make_env``: one constructor for the thesis's cart-pole and any Gymnasium environment id."""

from __future__ import annotations

import difflib
from typing import Any

import gymnasium as gym
import numpy as np

from optexp.envs.base import EnvError, StepResult, VecEnv
from optexp.envs.cartpole import ContinuousCartPole

ENV_ALIASES = {
    "ContinuousCartPole-v0": "ContinuousCartPole-v0",
    "cartpole": "ContinuousCartPole-v0",
}


class GymVecEnv:
    """Gymnasium's ``SyncVectorEnv`` behind :class:`VecEnv`, with same-step autoreset.

    (On 2 cores, pipes cost more than subprocesses gain, so the vector env is synchronous; a
    faster or distributed sampler replaces this class, not the algorithms.)
    """

    def __init__(self, env_id: str, num_envs: int, **kwargs: Any) -> None:
        self.env = gym.vector.SyncVectorEnv(
            [lambda: gym.make(env_id, **kwargs) for _ in range(num_envs)],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        self.num_envs = num_envs
        self.single_observation_space = self.env.single_observation_space
        self.single_action_space = self.env.single_action_space
        space = self.single_action_space
        self._clip = (space.low, space.high) if isinstance(space, gym.spaces.Box) else None

    def reset(self, seed: int | None = None) -> np.ndarray:
        obs, _ = self.env.reset(seed=seed)
        return obs

    def step(self, actions: np.ndarray) -> StepResult:
        if self._clip is not None:
            actions = np.clip(actions, *self._clip)
        obs, rew, term, trunc, info = self.env.step(actions)
        done = term | trunc
        final_obs = obs
        if done.any():
            final_obs = obs.copy()
            for i in np.flatnonzero(done):
                final_obs[i] = info["final_obs"][i]
        return StepResult(obs, np.asarray(rew, dtype=np.float64), term, trunc & ~term, final_obs)

    def get_state(self) -> dict[str, Any]:
        return {"envs": [_env_state(e) for e in self.env.envs]}

    def set_state(self, state: dict[str, Any]) -> None:
        for e, s in zip(self.env.envs, state["envs"], strict=True):
            _set_env_state(e, s)

    def supports_state_restore(self) -> bool:
        u = self.env.envs[0].unwrapped
        return (hasattr(u, "model") and hasattr(u, "data")) or hasattr(u, "state")

    def get_env_state(self, i: int) -> dict[str, Any]:
        return _env_state(self.env.envs[i])

    def set_env_state(self, i: int, state: dict[str, Any]) -> None:
        _set_env_state(self.env.envs[i], state)

    def close(self) -> None:
        self.env.close()


def _time_limit(env: gym.Env) -> gym.wrappers.TimeLimit | None:
    while True:
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        if not hasattr(env, "env"):
            return None
        env = env.env


def _env_state(env: gym.Env) -> dict[str, Any]:
    u = env.unwrapped
    out: dict[str, Any] = {"rng": u.np_random.bit_generator.state}
    tl = _time_limit(env)
    if tl is not None:
        out["elapsed"] = tl._elapsed_steps
    if hasattr(u, "model") and hasattr(u, "data"):
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        buf = np.empty(mujoco.mj_stateSize(u.model, spec))
        mujoco.mj_getState(u.model, u.data, buf, spec)
        out["mujoco"] = buf
    elif hasattr(u, "state"):
        out["state"] = np.array(u.state, copy=True)
    return out


def _set_env_state(env: gym.Env, s: dict[str, Any]) -> None:
    u = env.unwrapped
    u.np_random.bit_generator.state = s["rng"]
    tl = _time_limit(env)
    if tl is not None and "elapsed" in s:
        tl._elapsed_steps = s["elapsed"]
    if "mujoco" in s:
        import mujoco

        mujoco.mj_setState(u.model, u.data, s["mujoco"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(u.model, u.data)
    elif "state" in s:
        u.state = np.array(s["state"], copy=True)


def check_env_id(env_id: str) -> str:
    """Return the canonical id, or raise :class:`EnvError` naming close matches."""
    if env_id in ENV_ALIASES:
        return ENV_ALIASES[env_id]
    if env_id in gym.registry:
        return env_id
    known = [*ENV_ALIASES, *gym.registry.keys()]
    close = difflib.get_close_matches(env_id, known, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise EnvError(
        f"unknown environment id {env_id!r}: use ContinuousCartPole-v0 or a Gymnasium id "
        f"such as CartPole-v1, Pendulum-v1, Hopper-v5{hint}"
    )


def make_env(env_id: str, num_envs: int = 1, seed: int | None = None, **opts: Any) -> VecEnv:
    """Build ``num_envs`` copies of ``env_id`` as one :class:`VecEnv`, reset with ``seed``.

    Args:
        env_id: ``ContinuousCartPole-v0`` (alias ``cartpole``) or any registered Gymnasium id.
        num_envs: number of parallel copies ``N``.
        seed: seeds the reset (copy i of a Gymnasium vector env gets ``seed + i``).
        **opts: passed to the environment's constructor (e.g. ``max_steps``, ``hide_velocities``
            for the cart-pole, or Gymnasium keyword arguments).
    """
    if num_envs < 1:
        raise EnvError(f"num_envs must be a positive integer, got {num_envs}")
    canonical = check_env_id(env_id)
    env: VecEnv
    if canonical == "ContinuousCartPole-v0":
        try:
            env = ContinuousCartPole(num_envs, **opts)
        except TypeError as e:
            raise EnvError(f"bad option for ContinuousCartPole-v0: {e}") from None
    else:
        try:
            env = GymVecEnv(canonical, num_envs, **opts)
        except gym.error.DependencyNotInstalled as e:
            raise EnvError(
                f"{canonical} needs an extra dependency ({e}); "
                "install it with: pip install 'optexp[mujoco]'"
            ) from None
    env.reset(seed=seed)
    return env
