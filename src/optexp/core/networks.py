"""Function approximators: the tanh MLP of the thesis's experiments (sec. 3.14, 4.6.2)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import nn


def mlp(in_dim: int, out_dim: int, hidden: Sequence[int], out_gain: float = 1.0) -> nn.Sequential:
    """A tanh MLP ``[B, in_dim] -> [B, out_dim]``; ``hidden=()`` gives a linear map.

    Hidden layers use orthogonal init with gain √2; the output layer uses ``out_gain`` (small for
    policy means, so the initial policy is close to state-independent).
    """
    layers: list[nn.Module] = []
    sizes = [in_dim, *hidden]
    for a, b in itertools.pairwise(sizes):
        lin = nn.Linear(a, b)
        nn.init.orthogonal_(lin.weight, gain=2.0**0.5)
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.Tanh()]
    out = nn.Linear(sizes[-1], out_dim)
    nn.init.orthogonal_(out.weight, gain=out_gain)
    nn.init.zeros_(out.bias)
    layers.append(out)
    return nn.Sequential(*layers)


def tanh_mlp_layers(net: nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]] | None:
    """(W, b) per layer if ``net`` is ``Sequential(Linear, (Tanh, Linear)*)`` with biases (the
    networks of :func:`mlp`), else None: for the hand-written passes over such networks."""
    if not isinstance(net, nn.Sequential):
        return None
    mods = list(net)
    if not mods or len(mods) % 2 == 0:
        return None
    out: list[tuple[torch.Tensor, torch.Tensor]] = []
    for i, m in enumerate(mods):
        if i % 2 == 0:
            if not isinstance(m, nn.Linear) or m.bias is None:
                return None
            out.append((m.weight, m.bias))
        elif not isinstance(m, nn.Tanh):
            return None
    return out


def trainable(module: nn.Module) -> list[torch.Tensor]:
    """The parameters an optimizer moves: those with ``requires_grad`` (frozen ones stay put)."""
    return [p for p in module.parameters() if p.requires_grad]


def flat_params(module: nn.Module, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
    """The trainable parameters of ``module`` (or ``params``) as one flat vector ``[P]``."""
    ps = trainable(module) if params is None else list(params)
    return torch.cat([p.detach().reshape(-1) for p in ps])


def set_flat_params(
    module: nn.Module, flat: torch.Tensor, params: Sequence[torch.Tensor] | None = None
) -> None:
    """Write a flat vector ``[P]`` into ``module``'s trainable parameters (or ``params``)."""
    ps = trainable(module) if params is None else list(params)
    i = 0
    with torch.no_grad():
        for p in ps:
            n = p.numel()
            p.copy_(flat[i : i + n].view_as(p))
            i += n
    if i != flat.numel():
        raise ValueError(f"flat vector has {flat.numel()} entries, the module has {i} parameters")


def flat_grad(
    output: torch.Tensor,
    params: Sequence[torch.Tensor],
    *,
    retain_graph: bool | None = None,
    create_graph: bool = False,
) -> torch.Tensor:
    """∂output/∂params flattened to ``[P]``; unused parameters get zeros."""
    grads = torch.autograd.grad(
        output,
        list(params),
        allow_unused=True,
        retain_graph=retain_graph,
        create_graph=create_graph,
    )
    return torch.cat(
        [
            (g if g is not None else torch.zeros_like(p)).reshape(-1)
            for g, p in zip(grads, params, strict=True)
        ]
    )
