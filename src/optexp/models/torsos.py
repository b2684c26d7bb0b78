"""The network-torso registry (``--policy-torso``, ``--vf-torso``).

A torso maps an observation ``[B, *obs_shape]`` to features ``[B, F]``; the policy and value
heads put one linear output layer on top. ``mlp`` (the thesis's tanh networks, sec. 3.14 and
4.6.2) is built in; convolutional torsos for pixels register here too. Adding a torso is one new
file with an ``@register_torso(...)`` builder plus its module name in :data:`BUILTIN_MODULES`::

    @register_torso("mine")
    def mine(obs_shape: tuple[int, ...], hidden: Sequence[int]) -> tuple[list[nn.Module], int]:
        ...  # layers (applied in order) and the feature width F
"""

from __future__ import annotations

import importlib
import itertools
from collections.abc import Callable, Sequence

import numpy as np
from torch import nn

from optexp.errors import ConfigError

TorsoFn = Callable[[tuple[int, ...], Sequence[int]], tuple[list[nn.Module], int]]

# modules whose import registers the built-in torsos (one line per torso file)
BUILTIN_MODULES: tuple[str, ...] = ("optexp.models.cnn",)

TORSOS: dict[str, TorsoFn] = {}


def register_torso(name: str) -> Callable[[TorsoFn], TorsoFn]:
    """Decorator: register a torso builder ``(obs_shape, hidden) -> (layers, width)``."""

    def deco(fn: TorsoFn) -> TorsoFn:
        if name in TORSOS:
            raise ValueError(f"torso {name!r} is registered twice")
        TORSOS[name] = fn
        return fn

    return deco


@register_torso("mlp")
def mlp_torso(obs_shape: tuple[int, ...], hidden: Sequence[int]) -> tuple[list[nn.Module], int]:
    """Tanh hidden layers over the flattened observation; orthogonal init with gain √2 (the
    observation is flattened by the head: an MLP reads ``[B, prod(obs_shape)]``)."""
    layers: list[nn.Module] = []
    sizes = [int(np.prod(obs_shape)), *hidden]
    for a, b in itertools.pairwise(sizes):
        lin = nn.Linear(a, b)
        nn.init.orthogonal_(lin.weight, gain=2.0**0.5)
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.Tanh()]
    return layers, sizes[-1]


def torso_names() -> tuple[str, ...]:
    for mod in BUILTIN_MODULES:
        importlib.import_module(mod)
    return tuple(TORSOS)


def build_torso(
    name: str, obs_shape: tuple[int, ...], hidden: Sequence[int]
) -> tuple[list[nn.Module], int]:
    """The layers and feature width of torso ``name``; one-line error for an unknown name."""
    if name not in torso_names():
        raise ConfigError(f"unknown torso {name!r}: use one of {', '.join(TORSOS)}")
    return TORSOS[name](tuple(int(d) for d in obs_shape), tuple(int(h) for h in hidden))


def head(
    torso: str, obs_shape: tuple[int, ...], hidden: Sequence[int], out_dim: int, out_gain: float
) -> nn.Sequential:
    """``torso`` + one linear output layer ``[B, F] -> [B, out_dim]`` (orthogonal, ``out_gain``).

    For the ``mlp`` torso this is exactly :func:`optexp.core.networks.mlp` (same layers, same
    initialization order, so the same parameters for a seed)."""
    layers, width = build_torso(torso, obs_shape, hidden)
    out = nn.Linear(width, out_dim)
    nn.init.orthogonal_(out.weight, gain=out_gain)
    nn.init.zeros_(out.bias)
    return nn.Sequential(*layers, out)
