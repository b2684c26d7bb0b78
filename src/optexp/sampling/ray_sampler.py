"""Single-path sampling (sec. 3.5.1) by Ray actors: ``--backend ray``.

:class:`RaySampler` has :class:`~optexp.sampling.single_path.SinglePathSampler`'s interface
(``collect(policy, n_steps) -> Batch``, ``get_state``/``set_state``, ``normalizer``), so
:class:`~optexp.sampling.gae.SinglePathGAE` runs on it unchanged. The ``N`` environments are
split into ``W`` contiguous blocks, one per actor (:class:`EnvWorker`, its own vector env of
``n_w`` copies). Per iteration the driver

1. draws the action noise of the whole batch ``[T, N, ·]`` from its one generator (the draws
   of ``T`` successive ``[N, ·]`` calls, so the same as the local sampler's),
2. puts the policy's numpy copy, the observation normalizer and the noise in the object store
   with one ``ray.put``,
3. gathers each actor's ``[T, n_w]`` block with ``ray.wait`` and joins them along the
   environment axis,
4. and does what couples the environments: episode bookkeeping, reward scaling and the
   normalizer update.

Every actor evaluates the policy on the full ``[N, obs_dim]`` layout with its own rows in place
(zeros elsewhere), so BLAS takes the same path and each row's arithmetic is bit for bit the local
sampler's (a matrix product's rows depend on the row count in the last bits). Hence a seed fixes
the batch whatever ``W`` is, and where observations are not normalized it is the local
backend's batch. The observation normalizer is the driver's: actors act with its state frozen
for the iteration, and the driver folds the batch's raw observations in after it (the local
sampler updates it after every vector step, so with ``normalize_obs`` the two backends give
different, equally valid runs).

Fault tolerance: after every batch each actor returns its environments' states (physics, RNGs,
time-limit counters). An actor that dies mid-iteration (``RayActorError``) is replaced by a new
one, restored to the states of the iteration's start, and given the same object-store reference
(the current weights and noise), so its share is collected again and the batch is the one the
dead actor would have returned.
"""

from __future__ import annotations

import itertools
import time
from typing import Any

import gymnasium as gym
import numpy as np
from torch import nn

from optexp.core.normalization import Identity, Normalizer
from optexp.data import Batch
from optexp.envs.base import check_restorable
from optexp.errors import ConfigError
from optexp.sampling.numpy_actor import NumpyActor
from optexp.sampling.return_scale import ReturnScale

STATE_KIND = "ray"


def split(num_envs: int, workers: int) -> list[tuple[int, int]]:
    """Contiguous blocks ``[lo, hi)`` of ``num_envs`` environments over ``workers`` actors,
    sizes differing by at most one (``np.array_split``'s)."""
    if not 1 <= workers <= num_envs:
        raise ConfigError(
            f"--workers {workers} must be between 1 and num_envs {num_envs} (each Ray worker "
            "steps at least one environment)"
        )
    bounds = np.cumsum([0] + [len(b) for b in np.array_split(np.arange(num_envs), workers)])
    return [(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


class EnvWorker:
    """Environments ``[lo, hi)`` of the run's ``num_envs``: the body of one Ray actor.

    Plain Python (Ray wraps it with ``ray.remote``), so it can be tested without Ray.
    """

    def __init__(
        self,
        *,
        env_id: str,
        env_kwargs: dict[str, Any],
        vec_env: str,
        lo: int,
        hi: int,
        num_envs: int,
    ) -> None:
        from optexp.envs.make import make_env

        self.lo, self.hi, self.num_envs = lo, hi, num_envs
        self.env = check_restorable(
            make_env(env_id, hi - lo, backend=vec_env, **env_kwargs), env_id
        )
        self.raw_obs: np.ndarray | None = None

    def pid(self) -> int:
        import os

        return os.getpid()

    def set_state(self, env_states: list[dict[str, Any]], raw_obs: np.ndarray) -> None:
        """Put environment ``lo + k`` into ``env_states[k]``; ``raw_obs [n_w, ...]`` are their
        current observations."""
        if len(env_states) != self.hi - self.lo:
            raise ValueError(f"{len(env_states)} states for {self.hi - self.lo} environments")
        for k, s in enumerate(env_states):
            self.env.set_env_state(k, s)
        self.raw_obs = np.array(raw_obs)

    def env_states(self) -> list[dict[str, Any]]:
        return [self.env.get_env_state(k) for k in range(self.hi - self.lo)]

    def collect(self, shared: dict[str, Any], T: int) -> dict[str, Any]:
        """``T`` vector steps of the policy in ``shared`` (``actor``, ``normalizer``, ``noise
        [T, N, ·]``, ``raw_next``); returns this block's ``[T, n_w]`` arrays (rewards raw,
        float64) and its environments' states after the last step."""
        if self.raw_obs is None:
            raise RuntimeError("EnvWorker.collect before set_state")
        actor: NumpyActor = shared["actor"]
        norm: Normalizer = shared["normalizer"]
        noise: np.ndarray = shared["noise"]
        lo, hi, n = self.lo, self.hi, self.hi - self.lo
        obs_shape = self.raw_obs.shape[1:]
        space = self.env.single_action_space
        continuous = isinstance(space, gym.spaces.Box)
        act_shape = tuple(space.shape) if space.shape is not None else ()
        obs = np.empty((T, n, *obs_shape), np.float32)
        next_obs = np.empty((T, n, *obs_shape), np.float32)
        actions = np.empty((T, n, *act_shape), np.float32 if continuous else np.int64)
        log_probs = np.empty((T, n), np.float32)
        rewards = np.empty((T, n), np.float64)
        terminated = np.empty((T, n), bool)
        truncated = np.empty((T, n), bool)
        raw_next = np.empty((T, n, *obs_shape), self.raw_obs.dtype) if shared["raw_next"] else None
        full = np.zeros((self.num_envs, *obs_shape), np.float64)  # the local sampler's layout
        o = norm(self.raw_obs)
        t_env = 0.0
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for t in range(T):
            full[lo:hi] = o
            a_full, logp_full = actor.act_with(full, noise[t])
            a_np = a_full[lo:hi]
            obs[t] = o
            actions[t] = a_np
            log_probs[t] = logp_full[lo:hi]
            t0 = time.perf_counter()
            res = self.env.step(a_np)
            t_env += time.perf_counter() - t0
            done = res.terminated | res.truncated
            o = norm(res.obs)
            next_obs[t] = norm(res.final_obs) if done.any() else o
            rewards[t] = res.rewards
            terminated[t] = res.terminated
            truncated[t] = res.truncated
            if raw_next is not None:
                raw_next[t] = res.obs
            self.raw_obs = res.obs
        return {
            "obs": obs,
            "next_obs": next_obs,
            "actions": actions,
            "log_probs": log_probs,
            "rewards": rewards,
            "terminated": terminated,
            "truncated": truncated,
            "raw_next": raw_next,
            "raw_obs": np.array(self.raw_obs),
            "env_states": self.env_states(),
            "time_env": t_env,
            "cpu": time.process_time() - cpu0,
            "wall": time.perf_counter() - wall0,
        }


class RaySampler:
    """Single-path sampling by ``workers`` Ray actors (module docstring); a drop-in for
    :class:`~optexp.sampling.single_path.SinglePathSampler` under ``SinglePathGAE``.

    Args:
        env: the driver's vector env of all ``N`` copies, already built: its reset with
            ``seed`` gives every environment's starting state (so the actors start where the
            local sampler would); it is not stepped.
        env_id, env_kwargs, vec_env: how each actor builds its block (``make_env``).
        workers: the number of actors ``W`` (1 ≤ W ≤ N).
        normalizer, seed, reward_scale_gamma, return_gamma: as for ``SinglePathSampler``.
        address: a Ray cluster address; empty starts (or uses) a local Ray.
        max_replacements: actor replacements allowed within one batch before it fails.
    """

    def __init__(
        self,
        *,
        env: Any,
        env_id: str,
        env_kwargs: dict[str, Any] | None = None,
        vec_env: str = "auto",
        workers: int = 2,
        normalizer: Normalizer | None = None,
        seed: int = 0,
        reward_scale_gamma: float | None = None,
        return_gamma: float | None = None,
        address: str = "",
        max_replacements: int = 3,
    ) -> None:
        from optexp.ray_cluster import init_ray

        n = env.num_envs
        self.env = env  # the driver's copy: its spaces and num_envs; never stepped
        self.blocks = split(n, workers)
        self.num_envs = n
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.vec_env = vec_env
        restorable = check_restorable(env, env_id)
        self.single_observation_space = env.single_observation_space
        self.single_action_space = env.single_action_space
        self.normalizer = normalizer if normalizer is not None else Identity()
        self.rng = np.random.default_rng(seed)
        self.raw_obs = np.array(env.reset(seed=seed))
        self.env_states = [restorable.get_env_state(i) for i in range(n)]
        self.normalizer.update(self.raw_obs)
        self.returns = ReturnScale(
            num_envs=n,
            gamma=reward_scale_gamma if reward_scale_gamma is not None else return_gamma,
            scale_rewards=reward_scale_gamma is not None,
        )
        self.ep_return = np.zeros(n)
        self.ep_length = np.zeros(n, dtype=np.int64)
        self.max_replacements = max_replacements
        self.replacements = 0  # actors replaced over the run (a diagnostic)
        self.time_env = 0.0  # seconds the actors spent in env.step, summed, last batch
        self.worker_cpu: list[float] = []  # CPU seconds of each actor's share, last batch
        self.worker_wall: list[float] = []  # and its wall-clock seconds
        self.ray = init_ray(address, min_cpus=workers)
        self._actor_cls = self.ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(EnvWorker)
        self.workers = [self._new_worker(w) for w in range(len(self.blocks))]

    @classmethod
    def from_config(cls, cfg: Any, env: Any, normalizer: Normalizer) -> RaySampler:
        """The sampler a :class:`~optexp.config.TrainConfig` with ``backend="ray"`` asks for."""
        return cls(
            env=env,
            env_id=cfg.env,
            env_kwargs=cfg.env_kwargs,
            vec_env=cfg.vec_env,
            workers=cfg.workers,
            normalizer=normalizer,
            seed=cfg.seed,
            reward_scale_gamma=cfg.gamma if cfg.normalize_rewards else None,
            return_gamma=cfg.gamma,  # the scale TRPO's step compares the advantages with
            address=cfg.ray_address,
        )

    def _new_worker(self, w: int) -> Any:
        """A fresh actor for block ``w``, restored to the driver's copy of its state."""
        lo, hi = self.blocks[w]
        actor = self._actor_cls.remote(
            env_id=self.env_id,
            env_kwargs=self.env_kwargs,
            vec_env=self.vec_env,
            lo=lo,
            hi=hi,
            num_envs=self.num_envs,
        )
        actor.set_state.remote(self.env_states[lo:hi], self.raw_obs[lo:hi])
        return actor

    def collect(self, policy: nn.Module, n_steps: int) -> Batch:
        """``ceil(n_steps / N)`` vector steps of ``policy`` on the actors; the same batch for
        any number of workers (see the module docstring)."""
        if n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps}")
        actor = NumpyActor.from_policy(policy) if self.raw_obs.ndim == 2 else None
        if actor is None:
            raise ConfigError(
                f"--backend ray acts with a numpy copy of the policy, which needs flat "
                f"observations and a tanh-MLP Gaussian or categorical policy; "
                f"{type(policy).__name__} on observations {self.raw_obs.shape[1:]} is not "
                "supported: use --backend local"
            )
        n = self.num_envs
        T = -(-n_steps // n)
        ray = self.ray
        noise = actor.noise(self.rng, (T, n))
        update_norm = not isinstance(self.normalizer, Identity)
        shared = ray.put(
            {"actor": actor, "normalizer": self.normalizer, "noise": noise, "raw_next": update_norm}
        )  # the one broadcast of the iteration: weights, normalizer state, action noise
        parts = self._gather(shared, T)
        self.time_env = sum(p["time_env"] for p in parts)
        self.worker_cpu = [p["cpu"] for p in parts]
        self.worker_wall = [p["wall"] for p in parts]
        cat = {k: np.concatenate([p[k] for p in parts], axis=1) for k in _JOINED}
        self.raw_obs = np.concatenate([p["raw_obs"] for p in parts], axis=0)
        self.env_states = [s for p in parts for s in p["env_states"]]
        if update_norm:
            raw = np.concatenate([p["raw_next"] for p in parts], axis=1)
            self.normalizer.update(raw.reshape(T * n, *raw.shape[2:]))
        return self._finish(cat, T)

    def _gather(self, shared: Any, T: int) -> list[dict[str, Any]]:
        """Every block's result; a block whose actor died is collected again by a new actor
        restored to the iteration's starting state."""
        ray = self.ray
        from ray.exceptions import RayActorError

        pending = {self.workers[w].collect.remote(shared, T): w for w in range(len(self.workers))}
        parts: list[dict[str, Any] | None] = [None] * len(self.workers)
        replaced = 0
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                w = pending.pop(ref)
                try:
                    parts[w] = ray.get(ref)
                except RayActorError as e:
                    replaced += 1
                    if replaced > self.max_replacements:
                        raise RuntimeError(
                            f"Ray sampling actors died {replaced} times within one batch (more "
                            f"than max_replacements {self.max_replacements}); last: {e}"
                        ) from e
                    self.replacements += 1
                    ray.kill(self.workers[w], no_restart=True)
                    self.workers[w] = self._new_worker(w)
                    pending[self.workers[w].collect.remote(shared, T)] = w
        assert all(p is not None for p in parts)
        return parts  # type: ignore[return-value]

    def _finish(self, cat: dict[str, np.ndarray], T: int) -> Batch:
        """Episode bookkeeping and reward scaling across the joined ``[T, N]`` block, in the
        local sampler's order (so its numbers come out bit for bit)."""
        import torch

        raw_rew, term, trunc = cat["rewards"], cat["terminated"], cat["truncated"]
        n = self.num_envs
        rewards = np.empty((T, n), np.float32)
        timesteps = np.empty((T, n), np.int64)
        ep_returns: list[float] = []
        ep_lengths: list[int] = []
        for t in range(T):
            r = raw_rew[t]
            timesteps[t] = self.ep_length
            done = term[t] | trunc[t]
            rewards[t] = r
            self.returns.step(r, done)
            self.ep_return += r
            self.ep_length += 1
            if done.any():
                for i in np.flatnonzero(done):
                    ep_returns.append(float(self.ep_return[i]))
                    ep_lengths.append(int(self.ep_length[i]))
                self.ep_return[done] = 0.0
                self.ep_length[done] = 0
        self.returns.scale_batch(rewards)  # one factor for the batch, as SinglePathSampler
        return Batch(
            obs=torch.from_numpy(cat["obs"]),
            next_obs=torch.from_numpy(cat["next_obs"]),
            actions=torch.from_numpy(cat["actions"]),
            log_probs=torch.from_numpy(cat["log_probs"]),
            rewards=torch.from_numpy(rewards),
            terminated=torch.from_numpy(term),
            truncated=torch.from_numpy(trunc),
            timesteps=torch.from_numpy(timesteps),
            episode_returns=ep_returns,
            episode_lengths=ep_lengths,
        )

    @property
    def return_scale(self) -> float | None:
        """As :attr:`SinglePathSampler.return_scale` (the floor of ``adv_scale_floor``)."""
        return self.returns.return_scale

    def worker_pids(self) -> list[int]:
        """The process id of every actor (for tests that kill one)."""
        return list(self.ray.get([w.pid.remote() for w in self.workers]))

    def get_state(self) -> dict[str, Any]:
        """Everything the next batch depends on: every environment's state (per environment,
        so a resumed run may use another ``--workers``), current observations, episode
        accumulators, the noise generator, the normalizer and the reward statistics."""
        return {
            "kind": STATE_KIND,
            "env_states": list(self.env_states),
            "raw_obs": self.raw_obs.copy(),
            "ep_return": self.ep_return.copy(),
            "ep_length": self.ep_length.copy(),
            "rng": self.rng.bit_generator.state,
            "normalizer": self.normalizer.state_dict(),
            **self.returns.state_dict(),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        if state.get("kind") != STATE_KIND:
            raise ConfigError(
                "this checkpoint's sampler state was written by --backend local; resume it with "
                "--backend local"
            )
        if len(state["env_states"]) != self.num_envs:
            raise ConfigError(
                f"the checkpoint holds {len(state['env_states'])} environments, this run "
                f"{self.num_envs}"
            )
        self.env_states = list(state["env_states"])
        self.raw_obs = np.array(state["raw_obs"])
        self.ep_return = np.array(state["ep_return"])
        self.ep_length = np.array(state["ep_length"])
        self.rng.bit_generator.state = state["rng"]
        self.normalizer.load_state_dict(state["normalizer"])
        self.returns.load_state_dict(state)
        self.ray.get(
            [
                w.set_state.remote(self.env_states[lo:hi], self.raw_obs[lo:hi])
                for w, (lo, hi) in zip(self.workers, self.blocks, strict=True)
            ]
        )

    def close(self) -> None:
        """End the actors (they also end when this sampler is garbage-collected)."""
        for w in self.workers:
            self.ray.kill(w, no_restart=True)
        self.workers = []


_JOINED = ("obs", "next_obs", "actions", "log_probs", "rewards", "terminated", "truncated")
