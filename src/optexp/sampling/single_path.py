"""Single-path sampling (sec. 3.5.1): simulate π_old and keep every (s_t, a_t) pair.

Episodes continue across batches; a batch that ends mid-episode bootstraps from V(s_T), so
``n_steps`` need not be a multiple of the episode length. Inference is batched over the ``N``
environments: one forward pass per vector step, not one per observation. Stacked uint8 frames
(Atari) are stored once a batch (:mod:`optexp.sampling.frames`): ``obs`` and ``next_obs`` come
as :class:`~optexp.data.FrameStacks`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from optexp.core.normalization import Identity, Normalizer
from optexp.data import Batch
from optexp.envs.base import PartedVecEnv, StepResult, VecEnv
from optexp.sampling.frames import FrameRecorder, frame_stack_of, reusable
from optexp.sampling.numpy_actor import LogitsActor, NumpyActor
from optexp.sampling.return_scale import ReturnScale


class SinglePathSampler:
    """Collects time-major batches from a :class:`VecEnv` with a stochastic policy.

    Args:
        env: the vector environment (already reset).
        normalizer: observation normalizer, updated with every observation seen.
        seed: seeds the action noise.
        reward_scale_gamma: if set, each batch's rewards handed to learning are divided by the
            running standard deviation of the discounted return Σ γ^k r as of the batch's end
            (:mod:`optexp.sampling.return_scale`); ``episode_returns`` stay raw.
        return_gamma: without ``reward_scale_gamma``, the γ of the discounted return whose
            running standard deviation :attr:`return_scale` reports (None: not tracked).
        numpy_inference: act with a numpy copy of the policy when it is a plain tanh MLP
            (several times faster per vector step; see :mod:`optexp.sampling.numpy_actor`).
        store_frames: keep stacked uint8 frames once a batch (:class:`FrameRecorder`): None
            (default) where the env declares ``frame_stack`` and observations are not
            normalized, False never, True always (``ValueError`` where it cannot).
        overlap: with an env stepped in parts (:class:`~optexp.envs.base.PartedVecEnv`, the
            Atari backend's halves), infer for one part while the others step; False steps
            the parts one after another with the same draws (the same batch, bit for bit).
    """

    def __init__(
        self,
        *,
        env: VecEnv,
        normalizer: Normalizer | None = None,
        seed: int = 0,
        numpy_inference: bool = True,
        reward_scale_gamma: float | None = None,
        return_gamma: float | None = None,
        store_frames: bool | None = None,
        overlap: bool = True,
    ) -> None:
        self.env = env
        self.normalizer = normalizer if normalizer is not None else Identity()
        self.generator = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.numpy_inference = numpy_inference
        n = env.num_envs
        self.raw_obs = env.reset(seed=seed)
        self.normalizer.update(self.raw_obs)
        self.returns = ReturnScale(
            num_envs=n,
            gamma=reward_scale_gamma if reward_scale_gamma is not None else return_gamma,
            scale_rewards=reward_scale_gamma is not None,
        )
        self.ep_return = np.zeros(n)
        self.ep_length = np.zeros(n, dtype=np.int64)
        space = env.single_action_space
        self.continuous = isinstance(space, gym.spaces.Box)
        self.act_shape = tuple(space.shape) if space.shape is not None else ()
        stack = frame_stack_of(env, self.raw_obs)
        can = stack is not None and isinstance(self.normalizer, Identity)
        if store_frames and not can:
            raise ValueError(
                "store_frames=True needs uint8 frame stacks [N, S, H, W] from an env that "
                f"declares frame_stack (got observations {self.raw_obs.dtype} "
                f"{self.raw_obs.shape[1:]}, frame_stack {getattr(env, 'frame_stack', None)}) "
                "and no observation normalizer"
            )
        self.store_frames = can if store_frames is None else store_frames
        self.overlap = overlap
        self._frame_buffer: np.ndarray | None = None  # the last batch's frames, for reuse

    def collect(self, policy: nn.Module, n_steps: int) -> Batch:
        """Run ``ceil(n_steps / N)`` vector steps of ``policy`` and return the batch."""
        if n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps}")
        env, norm = self.env, self.normalizer
        n = env.num_envs
        T = -(-n_steps // n)
        obs_shape = self.raw_obs.shape[1:]
        o = norm(self.raw_obs)
        frames = None
        if self.store_frames:
            buf, self._frame_buffer = self._frame_buffer, None
            frames = FrameRecorder(first_obs=o, steps=T, reuse=reusable(buf))
            del buf
        # the normalized dtype: float32, or uint8 frames kept as they are (4x smaller)
        shape = (0, n, *obs_shape) if frames is not None else (T, n, *obs_shape)
        obs = np.empty(shape, o.dtype)
        next_obs = np.empty(shape, o.dtype)
        act_dtype = np.float32 if self.continuous else np.int64
        actions = np.empty((T, n, *self.act_shape), act_dtype)
        log_probs = np.empty((T, n), np.float32)
        rewards = np.empty((T, n), np.float32)
        terminated = np.empty((T, n), bool)
        truncated = np.empty((T, n), bool)
        timesteps = np.empty((T, n), np.int64)
        ep_returns: list[float] = []
        ep_lengths: list[int] = []
        flat = len(obs_shape) == 1
        actor: NumpyActor | LogitsActor | None = None
        if self.numpy_inference:  # numpy copies of tanh MLPs; numpy draws from a CNN's logits
            actor = NumpyActor.from_policy(policy) if flat else LogitsActor.from_policy(policy)
        parts = _parts_of(env)

        def act(t: int, rows: slice, o: np.ndarray) -> np.ndarray:
            """Draw a_t ~ π(·|o) for the copies ``rows``; record the step's inputs."""
            if actor is not None:
                a_np, log_probs[t, rows] = actor.act(o, self.rng)
            else:
                dist = policy(torch.from_numpy(o))
                a = dist.sample(self.generator)
                log_probs[t, rows] = dist.log_prob(a).numpy()
                a_np = a.numpy()
            if frames is None:
                obs[t, rows] = o
            actions[t, rows] = a_np
            timesteps[t, rows] = self.ep_length[rows]
            return a_np

        def record(t: int, rows: slice, res: StepResult) -> np.ndarray:
            """Fold the step's result for the copies ``rows``; the observations to act on."""
            norm.update(res.obs)
            done = res.terminated | res.truncated
            o = norm(res.obs)
            if frames is not None:
                frames.record(t, rows, res.final_obs, o, done)
            else:
                next_obs[t, rows] = norm(res.final_obs) if done.any() else o
            rewards[t, rows] = res.rewards
            terminated[t, rows] = res.terminated
            truncated[t, rows] = res.truncated
            self.ep_return[rows] += res.score  # the game's score (Atari: unclipped)
            self.ep_length[rows] += 1
            if done.any():
                for i in np.flatnonzero(done) + rows.start:
                    ep_returns.append(float(self.ep_return[i]))
                    ep_lengths.append(int(self.ep_length[i]))
                self.ep_return[rows][done] = 0.0
                self.ep_length[rows][done] = 0
            return o

        with torch.inference_mode():
            if parts is None:
                every = slice(0, n)
                for t in range(T):
                    res = env.step(act(t, every, o))
                    o = record(t, every, res)
                    self.returns.step(res.rewards, res.terminated | res.truncated)
                    self.raw_obs = res.obs
            else:
                # two (or more) parts in flight: the policy infers for one part while the
                # emulators step the others (sec. 3.8.2's sampling at the emulators' rate)
                assert isinstance(env, PartedVecEnv)
                step_rewards = np.empty(n)
                step_done = np.empty(n, bool)
                raw = [self.raw_obs[rows] for rows in parts]
                cur = [o[rows] for rows in parts]
                overlap = self.overlap
                for p, rows in enumerate(parts):
                    if overlap:
                        env.send_part(p, act(0, rows, cur[p]))
                for t in range(T):
                    for p, rows in enumerate(parts):
                        if not overlap:  # the same draws in the same order, one part at a time
                            env.send_part(p, act(t, rows, cur[p]))
                        res = env.recv_part(p)
                        cur[p] = record(t, rows, res)
                        raw[p] = res.obs
                        step_rewards[rows] = res.rewards
                        step_done[rows] = res.terminated | res.truncated
                        if overlap and t + 1 < T:
                            env.send_part(p, act(t + 1, rows, cur[p]))
                    self.returns.step(step_rewards, step_done)
                self.raw_obs = np.concatenate(raw)
        self.returns.scale_batch(rewards)  # one factor for the batch (see return_scale.py)
        if frames is not None:
            self._frame_buffer = frames.frames  # reused if the batch is gone by the next one
        stacks = (
            frames.stacks()
            if frames is not None
            else (torch.from_numpy(obs), torch.from_numpy(next_obs))
        )
        return Batch(
            obs=stacks[0],
            next_obs=stacks[1],
            actions=torch.from_numpy(actions),
            log_probs=torch.from_numpy(log_probs),
            rewards=torch.from_numpy(rewards),
            terminated=torch.from_numpy(terminated),
            truncated=torch.from_numpy(truncated),
            timesteps=torch.from_numpy(timesteps),
            episode_returns=ep_returns,
            episode_lengths=ep_lengths,
        )

    @property
    def return_scale(self) -> float | None:
        """The running standard deviation of the discounted return Σ γ^k r in the units of the
        rewards handed to learning: 1 when they are scaled by it (``reward_scale_gamma``), else
        that of the raw rewards (``return_gamma``); None when not tracked or not yet known."""
        return self.returns.return_scale

    def get_state(self) -> dict[str, Any]:
        """The sampler's whole state: env physics and RNGs, current observations, episode
        accumulators, action-noise RNG and the normalizer."""
        return {
            "env": self.env.get_state(),
            "raw_obs": self.raw_obs.copy(),
            "ep_return": self.ep_return.copy(),
            "ep_length": self.ep_length.copy(),
            "generator": self.generator.get_state(),
            "rng": self.rng.bit_generator.state,
            "normalizer": self.normalizer.state_dict(),
            **self.returns.state_dict(),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        self.env.set_state(state["env"])
        self.raw_obs = np.array(state["raw_obs"])
        self.ep_return = np.array(state["ep_return"])
        self.ep_length = np.array(state["ep_length"])
        self.generator.set_state(state["generator"])
        self.rng.bit_generator.state = state["rng"]
        self.normalizer.load_state_dict(state["normalizer"])
        self.returns.load_state_dict(state)


def _parts_of(env: VecEnv) -> list[slice] | None:
    """The env's parts (:class:`~optexp.envs.base.PartedVecEnv`) when it has two or more,
    else None (stepped whole)."""
    parts = getattr(env, "parts", None)
    if isinstance(env, PartedVecEnv) and parts is not None and len(parts) > 1:
        return list(parts)
    return None
