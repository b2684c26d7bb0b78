"""The wiring: the only place that turns a config into live objects.

``build(cfg)`` makes the environment (its backend from :mod:`optexp.envs.backends`), then the
algorithm from the registries: the algorithm class (:mod:`optexp.algos`), for the
policy-gradient family its sample source (:mod:`optexp.sampling.registry`), the policy and value
networks (torsos from :mod:`optexp.models.torsos`), the value fitter and the step rule. Every
part is seeded from ``cfg.seed`` in a fixed order, so one seed fixes the run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from optexp.algos.base import get_algorithm
from optexp.envs.base import VecEnv
from optexp.envs.make import make_env
from optexp.models.actor import actor_from_config, obs_shape, obs_size
from optexp.models.values import ValueFitter, ValueFunction
from optexp.run.resources import check_network_memory
from optexp.sampling.registry import get_sampler


@dataclass(kw_only=True)
class Components:
    """The live objects of a run, built from a config by :func:`build`: the environment and
    the algorithm (which owns its policy, sample source, value function and optimizer state);
    ``max_steps`` is the most environment steps one iteration takes (None: unbounded)."""

    config: Any
    env: Any
    algo: Any
    max_steps: int | None = None

    @property
    def policy(self) -> nn.Module:
        return self.algo.policy

    def modules(self) -> dict[str, nn.Module]:
        """The networks whose parameters must stay finite, by name."""
        out = {"policy": self.algo.policy}
        vf = getattr(self.algo, "vf", None)
        if vf is not None:
            out["value function"] = vf
        return out

    def state_dict(self) -> dict[str, Any]:
        return self.algo.state_dict()

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.algo.load_state_dict(s)


def build_algorithm(cfg: Any, env: VecEnv) -> tuple[Any, int | None]:
    """The ``--algo`` algorithm on ``env`` and the most environment steps one of its
    iterations takes (None when episodes have no time limit)."""
    cls: Any = get_algorithm(cfg.algo)  # a registered class; its wiring hooks are read below
    if hasattr(cls, "from_config"):  # an algorithm that wires itself (a user's own class)
        algo = cls.from_config(cfg, env)
        limit = getattr(algo, "max_steps_per_iteration", None)
        return algo, limit() if callable(limit) else None
    policy, normalizer = actor_from_config(cfg, env)
    if not getattr(cls, "uses_sampler", False):
        algo = cls(
            env=env,
            policy=policy,
            normalizer=normalizer,
            population=cfg.population,
            seed=cfg.seed + 1,
            **cls.options_from(cfg),
        )
        return algo, algo.max_steps_per_iteration()
    spec = get_sampler(cfg.sampling)
    if cfg.sampling == "vine" and cfg.baseline == "time":
        raise ValueError(
            f"baseline {cfg.baseline!r} is for single_path sampling; vine uses no baseline"
        )
    vf: ValueFunction | None = None
    fitter: ValueFitter | None = None
    if spec.uses_value_function(cfg):
        # V's parameters are drawn before the sampler's and the rule's, as they always were
        space = env.single_observation_space
        vf = ValueFunction(
            obs_size(space),
            hidden=cfg.vf_hidden,
            torso=cfg.vf_torso,
            obs_shape=obs_shape(space),
        )
    source = spec.build(cfg, env, normalizer, vf)
    rule = cls.make_rule(cfg, policy)
    if vf is not None:
        fitter = ValueFitter(
            vf,
            method=cfg.vf_fit,
            max_kl=cfg.vf_max_kl,
            iters=cfg.vf_iters,
            lr=cfg.vf_lr,
            batch_size=cfg.vf_batch_size,
            cg_iters=cfg.vf_cg_iters,
            damping=cfg.vf_damping,
            seed=cfg.seed + 2,
        )
    algo = cls(
        policy=policy,
        source=source,
        rule=rule,
        vf=vf,
        fitter=fitter,
        kl=cfg.kl if cls.uses_kl else "mean",
        fisher=cfg.fisher,
        damping=(cls.damping_for(cfg, policy) if hasattr(cls, "damping_for") else cfg.cg_damping),
        fvp_subsample=cfg.fvp_subsample,
        normalize_advantages=cfg.normalize_advantages,
        obs_norm_preserve=cfg.obs_norm_preserve,
        obs_norm_absorb=cfg.obs_norm_absorb if cls.uses_kl else "all",
        seed=cfg.seed + 1,
    )
    return algo, spec.max_steps(cfg, source)


def build(cfg: Any) -> Components:
    """Construct the environment and the ``--algo`` algorithm; all seeded from ``cfg.seed``."""
    torch.manual_seed(cfg.seed)
    env = make_env(
        cfg.env,
        cfg.num_envs,
        seed=cfg.seed,
        backend=cfg.vec_env,
        restorable=cfg.sampling == "vine",  # under auto: a backend that restores states
        **cfg.env_kwargs,
    )
    try:
        check_network_memory(cfg, env)  # before any allocation
        algo, max_steps = build_algorithm(cfg, env)
    except BaseException:
        env.close()
        raise
    return Components(config=cfg, env=env, algo=algo, max_steps=max_steps)
