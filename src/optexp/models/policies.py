"""Stochastic policies: a network mapping states to distribution parameters μ (sec. 3.13)."""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from optexp.core.distributions import Categorical, DiagGaussian, FactoredCategorical
from optexp.data import Obs, as_tensor
from optexp.models.torsos import head


def _prep(obs: Obs, flatten: bool) -> Obs:
    """``[B, *obs_shape]`` as the torso reads it: flattened for the MLP (frames stored once are
    gathered), as is otherwise (the CNN gathers :class:`~optexp.data.FrameStacks` itself)."""
    return as_tensor(obs).reshape(obs.shape[0], -1) if flatten else obs


class GaussianPolicy(nn.Module):
    """π(a|s) = N(NeuralNet(s), diag(exp(r))²) with a state-independent log std r (sec. 3.13).

    ``hidden=()`` gives the linear policy the thesis uses for cart-pole (sec. 4.6.2).
    """

    def __init__(
        self,
        *,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (64, 64),
        log_std: float = 0.0,
        torso: str = "mlp",
        obs_shape: tuple[int, ...] | None = None,
    ) -> None:
        super().__init__()
        self.flatten = torso == "mlp"
        self.mean_net = head(torso, obs_shape or (obs_dim,), hidden, act_dim, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std)))

    def forward(self, obs: Obs) -> DiagGaussian:
        """``obs [B, *obs_shape]`` -> a distribution with mean ``[B, act_dim]``."""
        return DiagGaussian(self.mean_net(_prep(obs, self.flatten)), self.log_std)


class CategoricalPolicy(nn.Module):
    """π(a|s) = softmax(NeuralNet(s)) over ``n`` discrete actions."""

    def __init__(
        self,
        *,
        obs_dim: int,
        n: int,
        hidden: Sequence[int] = (64, 64),
        torso: str = "mlp",
        obs_shape: tuple[int, ...] | None = None,
    ) -> None:
        super().__init__()
        self.flatten = torso == "mlp"
        self.logits_net = head(torso, obs_shape or (obs_dim,), hidden, n, out_gain=0.01)

    def forward(self, obs: Obs) -> Categorical:
        """``obs [B, *obs_shape]`` -> logits ``[B, n]``."""
        return Categorical(self.logits_net(_prep(obs, self.flatten)))


class FactoredCategoricalPolicy(nn.Module):
    """Independent categorical factors (e.g. Atari's 3 + 3 + 2 = 8 outputs, sec. 3.13)."""

    def __init__(
        self,
        *,
        obs_dim: int,
        sizes: Sequence[int],
        hidden: Sequence[int] = (64, 64),
        torso: str = "mlp",
        obs_shape: tuple[int, ...] | None = None,
    ) -> None:
        super().__init__()
        self.sizes = tuple(int(s) for s in sizes)
        self.flatten = torso == "mlp"
        self.logits_net = head(
            torso, obs_shape or (obs_dim,), hidden, sum(self.sizes), out_gain=0.01
        )

    def forward(self, obs: Obs) -> FactoredCategorical:
        """``obs [B, *obs_shape]`` -> logits ``[B, Σ sizes]`` (one block per factor)."""
        return FactoredCategorical(self.logits_net(_prep(obs, self.flatten)), self.sizes)


def make_policy(
    observation_space: gym.Space,
    action_space: gym.Space,
    hidden: Sequence[int] = (64, 64),
    log_std: float = 0.0,
    torso: str = "mlp",
) -> nn.Module:
    """Pick the policy class that matches a Gymnasium action space (``torso``: a name in
    :mod:`optexp.models.torsos`)."""
    if not isinstance(observation_space, gym.spaces.Box) or not observation_space.shape:
        raise ValueError(
            f"observation space {observation_space} is not supported: use a Box (of any shape; "
            "the MLP flattens it)"
        )
    obs_dim = int(np.prod(observation_space.shape))
    obs_shape = tuple(int(d) for d in observation_space.shape)
    if isinstance(action_space, gym.spaces.Box):
        act_dim = int(np.prod(action_space.shape))
        return GaussianPolicy(
            obs_dim=obs_dim,
            act_dim=act_dim,
            hidden=hidden,
            log_std=log_std,
            torso=torso,
            obs_shape=obs_shape,
        )
    if isinstance(action_space, gym.spaces.Discrete):
        return CategoricalPolicy(
            obs_dim=obs_dim, n=int(action_space.n), hidden=hidden, torso=torso, obs_shape=obs_shape
        )
    if isinstance(action_space, gym.spaces.MultiDiscrete):
        sizes = [int(n) for n in action_space.nvec]
        return FactoredCategoricalPolicy(
            obs_dim=obs_dim, sizes=sizes, hidden=hidden, torso=torso, obs_shape=obs_shape
        )
    raise ValueError(
        f"action space {action_space} is not supported: use Box, Discrete or MultiDiscrete"
    )
