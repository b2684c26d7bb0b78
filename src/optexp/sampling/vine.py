"""Vine sampling (thesis sec. 3.5.2, Figure 1): trunks, a rollout set, K branches per state.

One iteration:

1. **Trunk.** Simulate π on the trunk environments for ``trunk_len`` steps (episodes continue
   across iterations, as in single path). ``n_states`` (trunk step, environment) pairs are
   drawn uniformly beforehand; the full simulator state of each is saved when reached: this is
   the rollout set s_1 … s_N.
2. **Branches.** For each s_n, K actions a_{n,k} ~ q(·|s_n): q = π for continuous actions; for a
   discrete space of at most ``enumerate_max`` actions every action once (K = |A|); for larger
   discrete spaces K draws from the uniform q. Each (s_n, a_{n,k}) gets one rollout: restore s_n,
   take a_{n,k}, then follow π for H − 1 steps. The K rollouts from one state share their random
   numbers (common random numbers): the same action noise sequence and the same simulator RNG,
   so Q̂ differences between actions are not drowned by noise.
3. Q̂(s_n, a_{n,k}) = Σ_{t<H} γ^t r_t along the rollout (to its end if it ends sooner).

Emulators whose states restore only into the instance they came from (Atari,
:class:`~optexp.envs.atari_clone.AtariCloneVecEnv`) branch inside the trunk: each trunk emulator
runs the K branches of its own rollout-set states, all trunks in lockstep, and then returns to the
trunk's state (``branch_env=None``).

The batch is an :class:`~optexp.data.UpdateBatch` with the self-normalized importance
estimator (continuous, or uniform q) or the exact sum over all actions (small discrete spaces).

Note on scale: at θ_old the self-normalized estimator's gradient, (1/K) Σ_k ∇r_k (Q̂_k − Q̄), has
expectation (K − 1)/K times the plain score-function gradient E[∇log π(a|s) Q(s, a)] (each Q̂_k
is also in Q̄). The direction is unbiased; the trust region's step length removes the scale.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from optexp.core.guards import check_step_finite
from optexp.core.normalization import Normalizer
from optexp.data import EpisodeStats, Sample, UpdateBatch
from optexp.envs.base import RestorableVecEnv, check_restorable
from optexp.errors import ConfigError
from optexp.options import Flag, Int, option
from optexp.sampling.protocol import DiscountOptions
from optexp.sampling.registry import SamplerSpec, register_sampler
from optexp.sampling.rollout import run_episodes

if TYPE_CHECKING:
    from optexp.envs.base import VecEnv


def act_with_noise(dist: Any, noise: np.ndarray) -> np.ndarray:
    """An action from ``dist`` given its random numbers (the common random numbers of a state):
    Gaussian ``mean + σ·z`` for ``z [B, d]``; categorical by inverse CDF for ``u [B]`` or
    ``[B, n_factors]`` in [0, 1)."""
    from optexp.core.distributions import Categorical, DiagGaussian, FactoredCategorical

    if isinstance(dist, DiagGaussian):
        mean, log_std = dist.params
        return (mean + torch.from_numpy(noise).to(mean.dtype) * log_std.exp()).numpy()
    factors = [dist] if isinstance(dist, Categorical) else dist.factors()  # FactoredCategorical
    u = noise.reshape(noise.shape[0], -1)
    out = []
    for j, f in enumerate(factors):
        cdf = torch.softmax(f.logits, -1).cumsum(-1).numpy()
        a = (cdf < u[:, j : j + 1]).sum(-1)
        out.append(np.minimum(a, cdf.shape[1] - 1))
    if isinstance(dist, FactoredCategorical):
        return np.stack(out, -1).astype(np.int64)
    return out[0].astype(np.int64)


def _nvec(space: gym.Space) -> np.ndarray:
    """The factor sizes of a MultiDiscrete space."""
    if not isinstance(space, gym.spaces.MultiDiscrete):
        raise TypeError(f"expected a MultiDiscrete action space, got {space}")
    return np.asarray(space.nvec)


def _shape(space: gym.Space) -> tuple[int, ...]:
    if space.shape is None:
        raise TypeError(f"action space {space} has no shape")
    return space.shape


class VineSampler:
    """Collects a vine batch; see the module docstring.

    Args:
        env: the trunk vector environment (must restore states).
        branch_env: a second copy with ``K · states_per_round`` sub-environments for branches;
            None: branch in the trunk's own emulators (states restored into the instance they
            were saved from; the env must have ``step_some``).
        normalizer: observation normalizer (updated on trunk observations only).
        n_states: states in the rollout set per iteration (Table 2: Q-values per batch / K).
        actions_per_state: K (Table 2: rollouts per state, 4).
        rollout_len: H (Table 2: 50 / 100).
        trunk_len: trunk steps per environment per iteration (Table 2: 1000).
        gamma: discount of Q̂.
        enumerate_max: discrete spaces up to this size use every action (exact sum).
        crn: share random numbers across a state's K branches (off only to measure its effect).
        seed: seeds the trunk's and the branches' random numbers.
    """

    def __init__(
        self,
        *,
        env: RestorableVecEnv,
        branch_env: RestorableVecEnv | None,
        normalizer: Normalizer,
        n_states: int,
        actions_per_state: int = 4,
        rollout_len: int = 50,
        trunk_len: int = 1000,
        gamma: float = 0.99,
        enumerate_max: int = 16,
        crn: bool = True,
        seed: int = 0,
    ) -> None:
        space = env.single_action_space
        self.discrete = not isinstance(space, gym.spaces.Box)
        self.n_actions = int(space.n) if isinstance(space, gym.spaces.Discrete) else 0
        self.exact = self.discrete and 0 < self.n_actions <= enumerate_max
        if self.discrete and not isinstance(space, gym.spaces.Discrete | gym.spaces.MultiDiscrete):
            raise ValueError(f"vine sampling does not support the action space {space}")
        self.K = self.n_actions if self.exact else actions_per_state
        if self.K < 2:
            raise ValueError(f"vine sampling needs >= 2 actions per state, got {self.K}")
        if branch_env is None and not callable(getattr(env, "step_some", None)):
            raise ValueError("branching in the trunk needs an env with step_some(idx, actions)")
        if branch_env is not None and branch_env.num_envs % self.K:
            raise ValueError(
                f"the branch environment's {branch_env.num_envs} copies are not a multiple of "
                f"K = {self.K}"
            )
        if n_states > env.num_envs * trunk_len:
            raise ValueError(
                f"the rollout set ({n_states} states) is larger than the trunk "
                f"({env.num_envs} × {trunk_len} steps)"
            )
        self.env = env
        self.branch_env = branch_env
        self.normalizer = normalizer
        self.n_states = n_states
        self.H = rollout_len
        self.trunk_len = trunk_len
        self.gamma = gamma
        self.crn = crn
        self.space = space
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.raw_obs = env.reset(seed=seed)
        self.normalizer.update(self.raw_obs)
        n = env.num_envs
        self.ep_return = np.zeros(n)
        self.ep_length = np.zeros(n, dtype=np.int64)
        self.owners: list[int] = []  # the trunk copy of each rollout-set state (last _trunk)

    @classmethod
    def from_config(cls, cfg: Any, env: VecEnv, normalizer: Normalizer) -> VineSampler:
        from optexp.envs.make import make_env

        trunk = check_restorable(env, cfg.env)
        space = env.single_action_space
        k = cfg.vine_actions_per_state
        if isinstance(space, gym.spaces.Discrete) and space.n <= cfg.vine_enumerate_max:
            k = int(space.n)
        if cfg.fisher == "empirical" and not isinstance(space, gym.spaces.Box):
            raise ConfigError(
                f"fisher 'empirical' needs actions sampled from π, but vine sampling on "
                f"{cfg.env}'s discrete actions enumerates them or draws them from a uniform q: "
                "use --fisher analytic or hessian"
            )
        if cfg.vine_q_values < k:  # q_values // k rollout-set states: none at all
            raise ConfigError(
                f"vine_q_values {cfg.vine_q_values} gives no rollout-set state: each state "
                f"takes K = {k} Q-values ({cfg.env}'s vine actions per state); use "
                f"--vine-q-values {k} or more (a multiple of {k})"
            )
        per_round = max(1, cfg.vine_branch_envs // k)
        same_instance = getattr(trunk, "restores_same_instance_only", None)
        branch: RestorableVecEnv | None = None
        if not (callable(same_instance) and same_instance()):
            branch = check_restorable(
                make_env(
                    cfg.env,
                    k * per_round,
                    seed=cfg.seed + 3,
                    backend=cfg.vec_env,
                    restorable=True,
                    **cfg.env_kwargs,
                ),
                cfg.env,
            )
        return cls(
            env=trunk,
            branch_env=branch,
            normalizer=normalizer,
            n_states=max(1, cfg.vine_q_values // k),
            actions_per_state=cfg.vine_actions_per_state,
            rollout_len=cfg.vine_rollout_len,
            trunk_len=cfg.vine_trunk_len,
            gamma=cfg.gamma,
            enumerate_max=cfg.vine_enumerate_max,
            crn=cfg.vine_crn,
            seed=cfg.seed,
        )

    # -- 1. trunk ---------------------------------------------------------------------------
    def _trunk(
        self, policy: nn.Module
    ) -> tuple[list[dict[str, Any]], np.ndarray, EpisodeStats, int]:
        """The trunk's steps; the rollout set's states, their raw observations, the episodes
        that ended and the steps taken (the copy each state came from: ``self.owners``)."""
        env, n, T = self.env, self.env.num_envs, self.trunk_len
        picks = self.rng.choice(n * T, size=self.n_states, replace=False)
        at_step: dict[int, list[int]] = {}
        for p in np.sort(picks):
            at_step.setdefault(int(p) // n, []).append(int(p) % n)
        states: list[dict[str, Any]] = []
        owners: list[int] = []
        raw: list[np.ndarray] = []
        returns: list[float] = []
        lengths: list[int] = []
        with torch.inference_mode():
            for t in range(T):
                for i in at_step.get(t, []):
                    states.append(env.get_env_state(i))
                    owners.append(i)
                    raw.append(self.raw_obs[i].copy())
                o = self.normalizer(self.raw_obs)
                a = policy(torch.from_numpy(o)).sample(self.generator).numpy()
                res = env.step(a)
                check_step_finite(t, res.rewards, res.final_obs)  # before the normalizer sees it
                self.normalizer.update(res.obs)
                self.ep_return += res.score  # the game's score (Atari: unclipped)
                self.ep_length += 1
                done = res.terminated | res.truncated
                for j in np.flatnonzero(done):
                    returns.append(float(self.ep_return[j]))
                    lengths.append(int(self.ep_length[j]))
                self.ep_return[done] = 0.0
                self.ep_length[done] = 0
                self.raw_obs = res.obs
        self.owners = owners
        return states, np.stack(raw), EpisodeStats.of(returns, lengths), n * T

    # -- 2. branches -------------------------------------------------------------------------
    def _first_actions(self, dist: Any, m: int) -> tuple[np.ndarray, np.ndarray | None]:
        """K actions for each of ``m`` states (``dist`` has batch ``m``): ``[m·K, ...]`` and,
        for a uniform q, log q ``[m·K]``."""
        K = self.K
        if self.exact:
            return np.tile(np.arange(K), m).astype(np.int64), None
        if self.discrete:  # uniform q over a large discrete space
            space = self.space
            if isinstance(space, gym.spaces.Discrete):
                a = self.rng.integers(int(space.n), size=m * K)
                logq = np.full(m * K, -np.log(float(space.n)))
            else:
                nvec = _nvec(space)
                a = self.rng.integers(nvec, size=(m * K, nvec.size))
                logq = np.full(m * K, -float(np.log(nvec).sum()))
            return a.astype(np.int64), logq
        mean, log_std = dist.params
        z = torch.randn((m, K, mean.shape[-1]), generator=self.generator)  # q = π (continuous)
        a = mean[:, None] + z * log_std.exp()[:, None]
        return a.reshape(m * K, -1).numpy(), None

    def _noise(self, m: int) -> np.ndarray:
        """Random numbers for H − 1 policy steps of m states' branches: ``[H−1, m, K, ...]``,
        equal across the K branches of a state when ``crn``."""
        K, H = self.K, max(self.H - 1, 0)
        if self.discrete:
            width = 1 if isinstance(self.space, gym.spaces.Discrete) else len(_nvec(self.space))
            shape: tuple[int, ...] = (width,)
            draw: Callable[[tuple[int, ...]], np.ndarray] = lambda size: self.rng.random(size)
        else:
            shape = (int(np.prod(_shape(self.space))),)
            draw = lambda size: self.rng.standard_normal(size)
        if self.crn:
            return np.repeat(draw((H, m, 1, *shape)), K, axis=2)
        return draw((H, m, K, *shape))

    def _branches(
        self, policy: nn.Module, states: list[dict[str, Any]], raw: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
        benv, K = self.branch_env, self.K
        assert benv is not None
        per_round = benv.num_envs // K
        acts, qs, logqs = [], [], []
        steps = 0
        for start in range(0, len(states), per_round):
            idx = list(range(start, min(start + per_round, len(states))))
            m = len(idx)
            rows = m * K
            for j, si in enumerate(idx):
                for k in range(K):
                    benv.set_env_state(j * K + k, states[si])
            with torch.inference_mode():
                o0 = torch.from_numpy(self.normalizer(raw[idx]))
                a0, logq = self._first_actions(policy(o0), m)
                noise = self._noise(m)
                pad = benv.num_envs - rows
                first = a0 if pad == 0 else np.concatenate([a0, np.repeat(a0[-1:], pad, 0)])
                active = np.zeros(benv.num_envs, dtype=bool)
                active[:rows] = True

                def act(
                    t: int,
                    obs: np.ndarray,
                    first: np.ndarray = first,
                    noise: np.ndarray = noise,
                    rows: int = rows,
                    pad: int = pad,
                ) -> np.ndarray:
                    if t == 0:
                        return first  # a_{n,k}; then π for H − 1 steps with the shared noise
                    dist = policy(torch.from_numpy(self.normalizer(obs)))
                    z = noise[t - 1].reshape(rows, *noise.shape[3:])
                    if pad:
                        z = np.concatenate([z, np.repeat(z[-1:], pad, 0)])
                    return act_with_noise(dist, z)

                # Q̂(s_n, a_{n,k}) = Σ_{t<H} γ^t r_t along the branch (sec. 3.5.2); the first
                # action is given, so no observation is read at t = 0
                none = np.empty((benv.num_envs, 0))
                out = run_episodes(
                    benv, none, act, active=active, max_steps=self.H, gamma=self.gamma
                )
                steps += out.steps
            acts.append(a0)
            qs.append(out.returns[:rows])
            if logq is not None:
                logqs.append(logq)
        return (
            np.concatenate(acts),
            np.concatenate(qs),
            np.concatenate(logqs) if logqs else None,
            steps,
        )

    def _branches_in_trunk(
        self, policy: nn.Module, states: list[dict[str, Any]], raw: np.ndarray, owners: list[int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
        """The K branches of each state in the emulator it was saved from; trunk emulator i
        runs its states one after another, all trunks in lockstep; then every emulator returns
        to the trunk's state."""
        env, K, N = self.env, self.K, self.env.num_envs
        step_some = env.step_some  # type: ignore[attr-defined]
        home = [env.get_env_state(i) for i in range(N)]
        jobs = [[si for si, o in enumerate(owners) if o == i] for i in range(N)]
        acts: list[np.ndarray | None] = [None] * len(states)
        logqs: list[np.ndarray | None] = [None] * len(states)
        q = np.zeros((len(states), K))
        steps = 0
        for r in range(max(len(j) for j in jobs)):
            envs = [i for i in range(N) if len(jobs[i]) > r]
            sids = [jobs[i][r] for i in envs]
            m = len(envs)
            with torch.inference_mode():
                dist0 = policy(torch.from_numpy(self.normalizer(raw[sids])))
                a0, logq = self._first_actions(dist0, m)  # [m·K, ...], state-major
                noise = self._noise(m)  # [H−1, m, K, ...], equal over K with crn
                for k in range(K):
                    for j, i in enumerate(envs):
                        env.set_env_state(i, states[sids[j]])  # the instance it came from
                    a = a0[k::K]
                    active = np.ones(m, dtype=bool)
                    disc = 1.0
                    for t in range(self.H):
                        res = step_some(envs, a)
                        check_step_finite(t, res.rewards, res.final_obs)
                        q[sids, k] += disc * res.rewards * active
                        steps += int(active.sum())
                        active &= ~(res.terminated | res.truncated)
                        disc *= self.gamma
                        if t + 1 == self.H or not active.any():
                            break
                        dist = policy(torch.from_numpy(self.normalizer(res.obs)))
                        a = act_with_noise(dist, noise[t][:, k])
            for j, si in enumerate(sids):
                acts[si] = a0[j * K : (j + 1) * K]
                if logq is not None:
                    logqs[si] = logq[j * K : (j + 1) * K]
        for i in range(N):
            env.set_env_state(i, home[i])
        return (
            np.concatenate([a for a in acts if a is not None]),
            q.reshape(-1),
            None if logqs[0] is None else np.concatenate([x for x in logqs if x is not None]),
            steps,
        )

    def collect(self, policy: nn.Module) -> Sample:
        """One vine batch: ``n_states · K`` (state, action, Q̂) samples."""

        states, raw, episodes, trunk_steps = self._trunk(policy)
        if self.branch_env is None:
            actions, q, logq, branch_steps = self._branches_in_trunk(
                policy, states, raw, self.owners
            )
        else:
            actions, q, logq, branch_steps = self._branches(policy, states, raw)
        obs = torch.from_numpy(np.repeat(self.normalizer(raw), self.K, axis=0))
        act_t = torch.from_numpy(actions if self.discrete else actions.astype(np.float32))
        batch = UpdateBatch(
            obs=obs,
            actions=act_t,
            scores=torch.from_numpy(q.astype(np.float32)),
            behavior_log_prob=None if logq is None else torch.from_numpy(logq.astype(np.float32)),
            group_size=self.K,
            estimator="exact_sum" if self.exact else "self_normalized",
        )
        return Sample(batch=batch, env_steps=trunk_steps + branch_steps, episodes=episodes)

    def get_state(self) -> dict[str, Any]:
        return {
            "env": self.env.get_state(),
            "branch_env": None if self.branch_env is None else self.branch_env.get_state(),
            "raw_obs": self.raw_obs.copy(),
            "ep_return": self.ep_return.copy(),
            "ep_length": self.ep_length.copy(),
            "generator": self.generator.get_state(),
            "rng": self.rng.bit_generator.state,
            "normalizer": self.normalizer.state_dict(),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        self.env.set_state(state["env"])
        if self.branch_env is not None:
            self.branch_env.set_state(state["branch_env"])
        self.raw_obs = np.array(state["raw_obs"])
        self.ep_return = np.array(state["ep_return"])
        self.ep_length = np.array(state["ep_length"])
        self.generator.set_state(state["generator"])
        self.rng.bit_generator.state = state["rng"]
        self.normalizer.load_state_dict(state["normalizer"])


@dataclass(kw_only=True)
class VineOptions(DiscountOptions):
    """Vine sampling (sec. 3.5.2, Table 2)."""

    vine_rollout_len: int = option(
        "vine: branch rollout length H (Table 2)", check=Int(lo=1, hi=10**6), default=50
    )
    vine_actions_per_state: int = option(
        "vine: actions K per rollout-set state (Table 2)", check=Int(lo=2, hi=1024), default=4
    )
    vine_q_values: int = option(
        "vine: Q-values per batch = rollout-set states × K (Table 2)",
        check=Int(lo=2, hi=10**7),
        default=500,
    )
    vine_trunk_len: int = option(
        "vine: trunk steps per environment per iteration", check=Int(lo=1, hi=10**7), default=1000
    )
    vine_branch_envs: int = option(
        "vine: parallel branch environments", check=Int(lo=2, hi=4096), default=32
    )
    vine_enumerate_max: int = option(
        "vine: discrete action spaces up to this size use every action (exact sum)",
        check=Int(lo=0, hi=4096),
        default=16,
    )
    vine_crn: bool = option(
        "vine: common random numbers across a state's branches", check=Flag(), default=True
    )


def _vine_steps(cfg: Any, source: VineSampler) -> int:
    # the trunk's T·N steps and at most H steps for each of the n_states·K branches
    return source.trunk_len * source.env.num_envs + source.n_states * source.K * source.H


register_sampler(
    SamplerSpec(
        name="vine",
        options=(VineOptions,),
        uses_value_function=lambda cfg: False,
        max_steps=_vine_steps,
        build=lambda cfg, env, normalizer, vf: VineSampler.from_config(cfg, env, normalizer),
    )
)
