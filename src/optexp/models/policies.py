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
    ``mean_bounds=(low, high)`` (each ``[act_dim]``, finite) keeps the mean inside the action
    box: mean = c + h·tanh(NeuralNet(s)), c = (high + low)/2, h = (high − low)/2 (a deviation
    from the thesis's linear output; ``--bound-mean``). The draws are not squashed: the
    environment clips them as before, and the log-likelihood stays the Gaussian's.
    """

    mean_center: torch.Tensor
    mean_half: torch.Tensor

    def __init__(
        self,
        *,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (64, 64),
        log_std: float = 0.0,
        torso: str = "mlp",
        obs_shape: tuple[int, ...] | None = None,
        mean_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        super().__init__()
        self.flatten = torso == "mlp"
        self.mean_net = head(torso, obs_shape or (obs_dim,), hidden, act_dim, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std)))
        self.bounded = mean_bounds is not None
        if mean_bounds is not None:
            low, high = (np.asarray(b, np.float64).reshape(-1) for b in mean_bounds)
            if low.shape != (act_dim,) or high.shape != (act_dim,):
                raise ValueError(f"mean bounds must have {act_dim} entries each")
            if not (np.isfinite(low).all() and np.isfinite(high).all() and (high > low).all()):
                raise ValueError(
                    f"mean bounds must be finite with high > low, got low={low.tolist()}, "
                    f"high={high.tolist()}"
                )
            self.register_buffer("mean_center", torch.tensor((high + low) / 2, dtype=torch.float32))
            self.register_buffer("mean_half", torch.tensor((high - low) / 2, dtype=torch.float32))

    def forward(self, obs: Obs) -> DiagGaussian:
        """``obs [B, *obs_shape]`` -> a distribution with mean ``[B, act_dim]``."""
        out = self.mean_net(_prep(obs, self.flatten))
        if self.bounded:
            out = torch.addcmul(self.mean_center, self.mean_half, torch.tanh(out))  # c + h·tanh(·)
        return DiagGaussian(out, self.log_std)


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


def action_factors(policy: nn.Module) -> int:
    """|A|: the independent factors of ``policy``'s action distribution — the action dimension of
    a Gaussian, the number of categorical factors (1 for a plain categorical). The per-factor
    KL (``kl_units=per_factor``) is the joint KL divided by it."""
    if isinstance(policy, GaussianPolicy):
        return int(policy.log_std.numel())
    if isinstance(policy, FactoredCategoricalPolicy):
        return len(policy.sizes)
    if isinstance(policy, CategoricalPolicy):
        return 1
    raise TypeError(f"action_factors: unknown policy type {type(policy).__name__}")


def make_policy(
    observation_space: gym.Space,
    action_space: gym.Space,
    hidden: Sequence[int] = (64, 64),
    log_std: float = 0.0,
    torso: str = "mlp",
    bound_mean: bool = False,
) -> nn.Module:
    """Pick the policy class that matches a Gymnasium action space (``torso``: a name in
    :mod:`optexp.models.torsos`; ``bound_mean``: a Box policy's mean kept inside the box)."""
    if not isinstance(observation_space, gym.spaces.Box) or not observation_space.shape:
        raise ValueError(
            f"observation space {observation_space} is not supported: use a Box (of any shape; "
            "the MLP flattens it)"
        )
    obs_dim = int(np.prod(observation_space.shape))
    obs_shape = tuple(int(d) for d in observation_space.shape)
    if isinstance(action_space, gym.spaces.Box):
        act_dim = int(np.prod(action_space.shape))
        bounds = None
        if bound_mean:
            low, high = action_space.low.reshape(-1), action_space.high.reshape(-1)
            if not (np.isfinite(low).all() and np.isfinite(high).all()):
                raise ValueError(
                    f"bound_mean needs a bounded action space, got {action_space}: use "
                    "--no-bound-mean"
                )
            bounds = (low, high)
        return GaussianPolicy(
            obs_dim=obs_dim,
            act_dim=act_dim,
            hidden=hidden,
            log_std=log_std,
            torso=torso,
            obs_shape=obs_shape,
            mean_bounds=bounds,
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
