"""A numpy copy of a tanh-MLP policy for acting during sampling.

For the small networks of policy-gradient work, acting on a handful of observations per vector
step is dominated by framework overhead rather than arithmetic (on Hopper with 8 environments,
sampling reaches 0.88 of the raw environment rate with this path and 0.77 acting through
PyTorch; ``benchmarks/speed.py``). Stable-Baselines3 spends 39% of a Hopper run in one-observation
policy inference (ANCHORS.md). The sampler therefore copies the weights into numpy once per
batch (the policy is fixed while a batch is collected) and acts with this; any policy it does
not recognize falls back to PyTorch.

:class:`LogitsActor` is the same idea for a categorical or factored categorical policy on
another torso (the Atari CNN): the network runs in PyTorch, the draws and their
log-probabilities in numpy (a tenth of the cost of building the distribution and sampling it
through PyTorch on a vector step's 4-8 states).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from optexp.models.policies import CategoricalPolicy, FactoredCategoricalPolicy, GaussianPolicy

LOG_2PI = math.log(2.0 * math.pi)


def _layers(seq: nn.Sequential) -> list[tuple[np.ndarray, np.ndarray, bool]] | None:
    """(Wᵀ, b, tanh-after) per linear layer, or None if ``seq`` is not Linear/Tanh only."""
    out: list[tuple[np.ndarray, np.ndarray, bool]] = []
    mods = list(seq)
    for i, m in enumerate(mods):
        if isinstance(m, nn.Linear):
            tanh = i + 1 < len(mods) and isinstance(mods[i + 1], nn.Tanh)
            out.append(
                (
                    m.weight.detach().numpy().T.astype(np.float64),
                    m.bias.detach().numpy().astype(np.float64),
                    tanh,
                )
            )
        elif not isinstance(m, nn.Tanh):
            return None
    return out


class NumpyActor:
    """Samples actions and their log-probabilities for ``obs [N, obs_dim]`` in numpy."""

    def __init__(
        self,
        *,
        layers,
        kind: str,
        log_std: np.ndarray | None = None,
        mean_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.layers = layers
        self.kind = kind
        self.log_std = log_std
        self.mean_bounds = mean_bounds  # (center, half) of GaussianPolicy's bounded mean
        if log_std is not None:
            self.std = np.exp(log_std)
            self.logp_const = -log_std.sum() - 0.5 * log_std.size * LOG_2PI

    @classmethod
    def from_policy(cls, policy: nn.Module) -> NumpyActor | None:
        """A numpy copy of ``policy``'s current weights, or None if it is not supported."""
        if isinstance(policy, GaussianPolicy):
            layers = _layers(policy.mean_net)
            log_std = policy.log_std.detach().numpy().astype(np.float64)
            bounds = (
                (
                    policy.mean_center.numpy().astype(np.float64),
                    policy.mean_half.numpy().astype(np.float64),
                )
                if policy.bounded
                else None
            )
            if layers is None:
                return None
            return cls(layers=layers, kind="gaussian", log_std=log_std, mean_bounds=bounds)
        if isinstance(policy, CategoricalPolicy):
            layers = _layers(policy.logits_net)
            return None if layers is None else cls(layers=layers, kind="categorical")
        return None

    def _net(self, obs: np.ndarray) -> np.ndarray:
        h = obs.astype(np.float64)
        for W, b, tanh in self.layers:
            h = h @ W + b
            if tanh:
                np.tanh(h, out=h)
        return h

    def noise(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        """The random draws :meth:`act_with` turns into actions for ``shape`` states:
        ``[*shape, d]`` standard normals (Gaussian) or ``[*shape, 1]`` uniforms (categorical).
        Drawing ``(T, N)`` at once gives the draws of ``T`` successive ``(N,)`` calls."""
        if self.kind == "gaussian":
            assert self.log_std is not None
            return rng.standard_normal((*shape, self.log_std.size))
        return rng.random((*shape, 1))

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Returns actions (``[N, d]`` float32 or ``[N]`` int64) and log π(a|s) ``[N]``."""
        return self.act_with(obs, self.noise(rng, (obs.shape[0],)))

    def act_with(self, obs: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`act` with the draws given (``noise`` from :meth:`noise`, ``[N, ·]``)."""
        out = self._net(obs)
        if self.kind == "gaussian" and self.mean_bounds is not None:
            center, half = self.mean_bounds
            out = center + half * np.tanh(out)  # GaussianPolicy's c + h·tanh(·)
        if self.kind == "gaussian":
            z = noise
            a = out + z * self.std
            logp = -0.5 * (z * z).sum(-1) + self.logp_const
            return a.astype(np.float32), logp
        out = out - out.max(-1, keepdims=True)
        logp_all = out - np.log(np.exp(out).sum(-1, keepdims=True))
        u = noise
        a = (np.exp(logp_all).cumsum(-1) < u).sum(-1)
        a = np.minimum(a, out.shape[1] - 1)
        return a.astype(np.int64), logp_all[np.arange(out.shape[0]), a]


def _sample_categorical(logits: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-CDF draws from softmax(``logits [N, K]``) with uniforms ``u [N, 1]``: choices
    ``[N]`` and their log-probabilities ``[N]``."""
    out = logits - logits.max(-1, keepdims=True)
    logp_all = out - np.log(np.exp(out).sum(-1, keepdims=True))
    a = (np.exp(logp_all).cumsum(-1) < u).sum(-1)
    a = np.minimum(a, out.shape[1] - 1)
    return a, logp_all[np.arange(out.shape[0]), a]


class LogitsActor:
    """Acts with a (factored) categorical policy whose torso runs in PyTorch: logits from the
    network, draws and log π(a|s) in numpy (one uniform per state and factor)."""

    def __init__(self, *, net: nn.Module, sizes: tuple[int, ...], factored: bool) -> None:
        self.net = net
        self.sizes = sizes
        self.factored = factored
        self.bounds = np.cumsum((0, *sizes))

    @classmethod
    def from_policy(cls, policy: nn.Module) -> LogitsActor | None:
        """The actor for a categorical policy whose torso reads observations unflattened (a
        CNN); None for any other policy."""
        if isinstance(policy, FactoredCategoricalPolicy) and not policy.flatten:
            return cls(net=policy.logits_net, sizes=policy.sizes, factored=True)
        if isinstance(policy, CategoricalPolicy) and not policy.flatten:
            return cls(net=policy.logits_net, sizes=(), factored=False)
        return None

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``obs [N, ...]`` -> actions (``[N, n_factors]`` or ``[N]`` int64) and log π(a|s)
        ``[N]`` (the sum over factors, as :class:`~optexp.core.distributions.
        FactoredCategorical`)."""
        with torch.inference_mode():
            z = self.net(torch.from_numpy(obs)).numpy().astype(np.float64)
        n = z.shape[0]
        if not self.factored:
            a, logp = _sample_categorical(z, rng.random((n, 1)))
            return a.astype(np.int64), logp
        u = rng.random((n, len(self.sizes)))
        acts = np.empty((n, len(self.sizes)), np.int64)
        logp = np.zeros(n)
        for j in range(len(self.sizes)):
            a, lp = _sample_categorical(z[:, self.bounds[j] : self.bounds[j + 1]], u[:, j : j + 1])
            acts[:, j] = a
            logp += lp
        return acts, logp
