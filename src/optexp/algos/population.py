"""Derivative-free policy search over the flat policy parameters (thesis sec. 2.5).

No value function, no gradient: a population of parameter vectors θ_i is evaluated by one
episode each (Algorithm 1's "perform one episode with each θ_i") and the search distribution is
updated from the returns. :class:`PopulationEvaluator` runs a population on the vector
environment, one candidate per sub-environment, acting with each candidate's own parameters
through ``torch.func`` (one batched forward pass per vector step). :class:`PopulationAlgorithm`
is the shared loop; CEM (:mod:`optexp.algos.cem`) and CMA-ES (:mod:`optexp.algos.cma_es`) only
say how to propose candidates and how to learn from their returns.

Candidates act with the policy's *mean* action (``dist.mode()``), so the search space is every
trainable parameter except the Gaussian's ``log_std``, which a deterministic policy ignores.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, vmap

from optexp.algos.base import IterationStats, PopulationStats
from optexp.core.networks import flat_params, set_flat_params
from optexp.core.normalization import Normalizer
from optexp.data import EpisodeStats
from optexp.options import Int, Real, option
from optexp.sampling.rollout import run_episodes

if TYPE_CHECKING:
    from optexp.envs.base import StepResult, VecEnv


def search_parameters(policy: nn.Module) -> list[tuple[str, nn.Parameter]]:
    """The (name, parameter) pairs a derivative-free search moves: trainable, not ``log_std``."""
    return [(n, p) for n, p in policy.named_parameters() if p.requires_grad and n != "log_std"]


class PopulationEvaluator:
    """Runs one episode per candidate θ_i ``[C, P]`` and returns their undiscounted returns.

    Candidates are run ``N`` at a time (one per sub-environment); each group starts from a
    fresh reset seeded by ``rng``, so a population's evaluation is reproducible.
    """

    def __init__(self, *, env: VecEnv, policy: nn.Module, normalizer: Normalizer) -> None:
        self.env = env
        self.policy = policy
        self.normalizer = normalizer
        named = search_parameters(policy)
        self.names = [n for n, _ in named]
        self.shapes = [p.shape for _, p in named]
        self.sizes = [p.numel() for _, p in named]
        self.fixed = {
            n: p.detach() for n, p in policy.named_parameters() if n not in set(self.names)
        }

        def act(theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
            params = dict(self.fixed)
            for name, part, shape in zip(
                self.names, torch.split(theta, self.sizes), self.shapes, strict=True
            ):
                params[name] = part.view(shape)
            return functional_call(self.policy, params, (obs.unsqueeze(0),)).mode()[0]

        self._act = vmap(act)

    @property
    def dim(self) -> int:
        return sum(self.sizes)

    def evaluate(
        self, thetas: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """Returns (returns ``[C]``, episode lengths ``[C]``, environment steps taken)."""
        env, n = self.env, self.env.num_envs
        C = thetas.shape[0]
        returns = np.zeros(C)
        lengths = np.zeros(C, dtype=np.int64)
        steps = 0
        seen: list[np.ndarray] = []
        for start in range(0, C, n):
            idx = np.arange(start, min(start + n, C))
            rows = np.concatenate([idx, np.full(n - len(idx), idx[-1])])  # pad the last group
            theta = torch.as_tensor(thetas[rows], dtype=torch.float32)
            obs = env.reset(seed=int(rng.integers(2**31 - 1)))
            active = np.zeros(n, dtype=bool)
            active[: len(idx)] = True

            def act(t: int, o: np.ndarray, theta: torch.Tensor = theta) -> np.ndarray:
                return self._act(theta, torch.from_numpy(self.normalizer(o))).numpy()

            def record(t: int, o: np.ndarray, res: StepResult, alive: np.ndarray) -> None:
                seen.append(o[alive])

            with torch.inference_mode():
                out = run_episodes(env, obs, act, active=active, on_step=record, score=True)
            steps += out.steps
            returns[idx] = out.returns[: len(idx)]
            lengths[idx] = out.lengths[: len(idx)]
        for o in seen:  # the normalizer is frozen while a population is evaluated
            if len(o):
                self.normalizer.update(o)
        return returns, lengths, steps


class PopulationAlgorithm:
    """The shared loop of derivative-free methods: propose → evaluate → update (sec. 2.5).

    Subclasses implement :meth:`propose`, :meth:`learn` and the state of their search
    distribution; ``self.policy`` always holds the distribution's mean (Algorithm 1 returns μ).
    """

    name: ClassVar[str] = "population"
    # the options dataclasses it reads (their keys are owned when it is selected); population
    # methods run their own episodes: no sampler, no value function
    options: ClassVar[tuple[type, ...]] = ()
    uses_sampler: ClassVar[bool] = False
    stats_types: tuple[type, ...] = (EpisodeStats, PopulationStats)  # progress.csv's columns

    def __init__(
        self,
        *,
        env: VecEnv,
        policy: nn.Module,
        normalizer: Normalizer,
        population: int,
        seed: int,
    ) -> None:
        if population < 2:
            raise ValueError(f"population must be >= 2, got {population}")
        self.env = env
        self.policy = policy
        self.normalizer = normalizer
        self.population = population
        self.evaluator = PopulationEvaluator(env=env, policy=policy, normalizer=normalizer)
        self.params = [p for _, p in search_parameters(policy)]
        self.rng = np.random.default_rng(seed)
        self.iter = 0
        self.env_steps = 0  # environment steps of the iterations before this one

    @classmethod
    def options_from(cls, cfg: Any) -> dict[str, Any]:
        """The subclass's own constructor arguments from the config."""
        return {}

    def max_steps_per_iteration(self) -> int | None:
        """The most environment steps one iteration takes: one episode per candidate, each at
        most the environment's time limit (None when it has none)."""
        limit = getattr(self.env, "max_episode_steps", None)
        return None if limit is None else self.population * int(limit)

    def mean(self) -> np.ndarray:
        """The current flat parameter vector of the policy, ``[P]`` float64."""
        return flat_params(self.policy, self.params).double().numpy()

    def propose(self) -> np.ndarray:
        """Candidates ``[C, P]``."""
        raise NotImplementedError

    def learn(self, thetas: np.ndarray, returns: np.ndarray) -> PopulationStats:
        """Update the search distribution (and the policy's mean) from the candidates
        ``[C, P]`` and their returns ``[C]``; report it (:meth:`PopulationStats.of`)."""
        raise NotImplementedError

    def iteration(self) -> IterationStats:
        t0 = time.perf_counter()
        thetas = self.propose()
        returns, lengths, steps = self.evaluator.evaluate(thetas, self.rng)
        t1 = time.perf_counter()
        stats = self.learn(thetas, returns)
        self.iter += 1
        self.env_steps += int(steps)
        t2 = time.perf_counter()
        return IterationStats(
            env_steps=steps,
            episodes=EpisodeStats.of(returns.tolist(), lengths.tolist()),
            time_sampling=t1 - t0,
            time_policy=t2 - t1,
            population=stats,
        )

    def set_mean(self, theta: np.ndarray) -> None:
        set_flat_params(self.policy, torch.as_tensor(theta, dtype=torch.float32), self.params)

    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.state_dict(),
            "sampler": {"normalizer": self.normalizer.state_dict(), "env": self.env.get_state()},
            "algo": {
                "rng": self.rng.bit_generator.state,
                "iter": self.iter,
                "env_steps": self.env_steps,
            },
        }

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.policy.load_state_dict(s["policy"])
        self.normalizer.load_state_dict(s["sampler"]["normalizer"])
        self.env.set_state(s["sampler"]["env"])
        self.rng.bit_generator.state = s["algo"]["rng"]
        self.iter = int(s["algo"]["iter"])
        self.env_steps = int(s["algo"].get("env_steps", 0))


@dataclass(kw_only=True)
class PopulationOptions:
    """Every derivative-free method's population (sec. 2.5)."""

    population: int = option(
        "cem/cma: candidates per iteration, one episode each",
        check=Int(lo=2, hi=10**6),
        default=50,
    )
    dfo_init_std: float = option(
        "cem/cma: initial search standard deviation",
        check=Real(lo=0.0, hi=1e6, lo_open=True),
        default=1.0,
    )
