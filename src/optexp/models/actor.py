"""The acting half of a run: the policy network and its observation normalizer."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from torch import nn

from optexp.core.normalization import Identity, Normalizer, RunningNormalizer
from optexp.models.policies import make_policy
from optexp.models.torsos import torso_names
from optexp.options import Choice, Flag, Real, Sizes, option


def obs_shape(observation_space: gym.Space) -> tuple[int, ...]:
    """The shape of one observation (a space without one is refused)."""
    if observation_space.shape is None:
        raise ValueError(f"observation space {observation_space} has no shape: use a Box")
    return tuple(int(d) for d in observation_space.shape)


def obs_size(observation_space: gym.Space) -> int:
    """The number of entries of one observation (the MLPs flatten observations of any shape)."""
    if observation_space.shape is None:
        raise ValueError(f"observation space {observation_space} has no shape: use a Box")
    return int(np.prod(observation_space.shape))


def make_actor(
    observation_space: gym.Space,
    action_space: gym.Space,
    *,
    hidden: Sequence[int],
    log_std_init: float = 0.0,
    normalize_obs: bool = True,
    obs_clip: float = 10.0,
    torso: str = "mlp",
    bound_mean: bool = False,
) -> tuple[nn.Module, Normalizer]:
    """The policy network for the spaces and its observation normalizer (Identity when off)."""
    policy = make_policy(
        observation_space, action_space, hidden, log_std_init, torso=torso, bound_mean=bound_mean
    )
    shape = tuple(int(d) for d in (observation_space.shape or ()))
    normalizer: Normalizer = (
        RunningNormalizer(shape if len(shape) != 1 else shape[0], clip=obs_clip)
        if normalize_obs
        else Identity()
    )
    return policy, normalizer


def actor_from_config(cfg: object, env: object) -> tuple[nn.Module, Normalizer]:
    """:func:`make_actor` for a vector env and any object with the policy options as attributes
    (``policy_hidden``, ``log_std_init``, ``normalize_obs``, ``obs_clip``,
    ``policy_torso``)."""
    return make_actor(
        env.single_observation_space,  # type: ignore[attr-defined]
        env.single_action_space,  # type: ignore[attr-defined]
        hidden=cfg.policy_hidden,  # type: ignore[attr-defined]
        log_std_init=cfg.log_std_init,  # type: ignore[attr-defined]
        normalize_obs=cfg.normalize_obs,  # type: ignore[attr-defined]
        obs_clip=cfg.obs_clip,  # type: ignore[attr-defined]
        torso=getattr(cfg, "policy_torso", "mlp"),
        bound_mean=getattr(cfg, "bound_mean", False),
    )


@dataclass(kw_only=True)
class PolicyOptions:
    """The policy network and its observation normalizer (``make_actor``)."""

    policy_hidden: tuple[int, ...] = option(
        "policy hidden sizes; empty = linear", check=Sizes(), default=()
    )
    policy_torso: str = option(
        "policy network torso (optexp.models.torsos): mlp, or a registered one such as a CNN",
        check=Choice(options=torso_names, what="torso"),
        default="mlp",
    )
    log_std_init: float = option(
        "initial log std of the Gaussian policy", check=Real(lo=-20.0, hi=5.0), default=0.0
    )
    normalize_obs: bool = option("running observation normalization", check=Flag(), default=True)
    obs_clip: float = option(
        "clip normalized observations to ±obs_clip",
        check=Real(lo=0.0, hi=1e6, lo_open=True),
        default=10.0,
    )
    bound_mean: bool = option(
        "Box actions: keep the Gaussian's mean inside the action box, c + h·tanh(net(s)) (a "
        "deviation from the thesis's linear output; the draws are clipped by the environment as "
        "before)",
        check=Flag(),
        default=False,
    )
