"""Changing the observation statistics without changing the networks' functions.

A network on normalized observations computes ``f(W z + b)`` with ``z = (x − μ) ⊙ s`` (``s`` the
inverse standard deviation). When the statistics move to ``(μ', s')`` the same function of the
raw observation ``x`` is ``f(W' z' + b')`` with

    W' = W diag(s / s'),    b' = b + W (s ⊙ (μ' − μ))

(exact wherever neither ``z`` nor ``z'`` is clipped; see :func:`preserve_function` for a
feature that was constant). TRPO's trust region bounds the change of
π between iterations on the batch's normalized observations; a normalizer that moves under the
policy changes π outside it. At the maximum return of InvertedPendulum-v5 the running std of the
cart position halves over 45 iterations while the policy steps are ≈ δ/100, and the sampled
policy starts to fall (docs/tuning.md, "Stability after the peak").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from optexp.core.normalization import RunningNormalizer

Stats = tuple[np.ndarray, np.ndarray]  # (mean, inv_std), float64 [*obs_shape]


def input_layer(net: nn.Module) -> nn.Linear | None:
    """The linear layer that reads the flattened normalized observation of an optexp policy or
    value function on the ``mlp`` torso; None for any other network (a CNN, a user's module)."""
    if not getattr(net, "flatten", False):
        return None
    for name in ("mean_net", "logits_net", "net"):
        seq = getattr(net, name, None)
        if isinstance(seq, nn.Sequential) and len(seq) > 0:
            first = seq[0]
            return first if isinstance(first, nn.Linear) else None
    return None


@torch.no_grad()
def preserve_function(
    layer: nn.Linear, old: Stats, new: Stats, clip: float = 10.0, fraction: float = 1.0
) -> np.ndarray:
    """Rewrite ``layer`` (``[H, D]`` weight, ``[H]`` bias) in place so that its output on the
    observations normalized by ``new`` equals the old output on those normalized by ``old``.

    ``fraction`` α ∈ [0, 1] absorbs part of the move: ``W' = W diag(1 − α + α s/s')``,
    ``b' = b + α W (s ⊙ (μ' − μ))``. On every raw observation the new pre-activation is then
    exactly ``(1 − α)·(W z' + b) + α·(W z + b)``: the convex combination of the unabsorbed move
    (α = 0, the layer unchanged) and the old output (α = 1).

    Exact where neither normalization clips. A feature whose std grew by more than ``clip``×
    (one that was constant, such as a contact force before any contact: its old 1/std was
    1/√eps) had nearly every nonzero value clipped to ±clip by the old statistics, a response
    no rewrite of a linear layer can keep, and scaling its column by s/s' (up to 10⁴) would only
    blow the layer up. Such columns are left as they are. Returns their indices ``[k]``.
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction!r}")
    mu0, s0 = (np.asarray(a, np.float64).reshape(-1) for a in old)
    mu1, s1 = (np.asarray(a, np.float64).reshape(-1) for a in new)
    w = layer.weight.double()
    if w.shape[1] != mu0.size:
        raise ValueError(f"input layer reads {w.shape[1]} features, the normalizer has {mu0.size}")
    ratio, delta = s0 / s1, s0 * (mu1 - mu0)
    left = np.flatnonzero(ratio > clip)  # std' / std > clip
    ratio[left], delta[left] = 1.0, 0.0
    ratio = 1.0 - fraction + fraction * ratio
    delta = fraction * delta
    shift = torch.from_numpy(delta)
    if layer.bias is None:
        if bool(shift.abs().max() > 0):
            raise ValueError("an input layer without a bias cannot absorb a change of mean")
    else:
        layer.bias.copy_(layer.bias.double() + w @ shift)  # b' = b + W (s ⊙ (μ' − μ))
    layer.weight.copy_(w * torch.from_numpy(ratio))  # W' = W diag(s / s')
    return left


def sync_preserving(
    norm: RunningNormalizer,
    nets: list[nn.Module],
    fraction: float = 1.0,
    start: Stats | None = None,
) -> tuple[Stats, Stats]:
    """Switch ``norm``'s acting statistics to its running ones and rewrite each net's input
    layer so that none of them changes its function (``fraction`` < 1: the share α of the
    move that the layers absorb, :func:`preserve_function`). Returns the (old, new) statistics.

    ``start``: the statistics the move is measured from, if not the acting ones (a batch that
    acted with live statistics: the ones it started with, so that the drift during it is
    absorbed in the same share as a frozen batch's move)."""
    layers = [input_layer(n) for n in nets]
    missing = [type(n).__name__ for n, lay in zip(nets, layers, strict=True) if lay is None]
    if missing:
        raise ValueError(
            f"obs_norm_preserve needs networks on the mlp torso; {', '.join(missing)} has none"
        )
    old, new = norm.sync()
    if start is not None:
        old = start
    if fraction == 0.0 or all(np.array_equal(a, b) for a, b in zip(old, new, strict=True)):
        return old, new
    for lay in layers:
        assert lay is not None
        preserve_function(lay, old, new, clip=norm.clip, fraction=fraction)
    return old, new


def absorbed_fraction(kl_limit: float, max_kl: float) -> float:
    """The share of a move of the observation statistics that ``obs_norm_absorb=floor``
    absorbs: ``1 − √(δ'/δ)``, with δ' ≤ δ the trust region the information floor left this
    iteration (``adv_scale_floor``). The unabsorbed part moves the pre-activations by the factor
    √(δ'/δ), so its KL (quadratic in the move) shrinks by δ'/δ, as the trust region did: a batch
    with full information lets the statistics move the policy as without preservation, one
    without information (δ' → 0) lets them move it not at all."""
    if not max_kl > 0.0:
        raise ValueError(f"max_kl must be > 0, got {max_kl!r}")
    if not math.isfinite(kl_limit) or kl_limit <= 0.0:
        return 1.0
    return 1.0 - math.sqrt(min(kl_limit / max_kl, 1.0))


def unclipped(z: torch.Tensor, clip: float) -> torch.Tensor:
    """The rows of ``z`` ``[B, D]`` (normalized observations) with no feature at the clip
    ``±clip``: the ones whose raw observation ``z/s + μ`` can be recovered (:func:`move_kl`)."""
    return z[(z.reshape(z.shape[0], -1).abs() < clip).all(1)]


@torch.no_grad()
def move_kl(
    policy: nn.Module, before: Any, z_old: torch.Tensor, old: Stats, new: Stats, clip: float
) -> float:
    """Mean KL(``before`` ‖ π(z')) over the states ``z_old`` ``[B, D]`` (normalized by ``old``):
    what a move of the statistics to ``new`` did to the policy's distribution on them.

    ``before`` is the policy's distribution on ``z_old`` before the move (and before any
    rewrite of its input layer); each raw observation is recovered as ``z/s + μ`` and
    normalized again by ``new``. That is exact only where ``z`` was not clipped, so ``z_old``
    must hold unclipped rows only (:func:`unclipped`; a clipped row is refused: its recovered
    observation is wrong and the KL would be a plausible wrong number, e.g. 0 for a feature at
    30σ whose true KL was 391). No rows: NaN (not measured).
    """
    if z_old.shape[0] == 0:
        return math.nan
    if bool((z_old.abs() >= clip).any()):
        raise ValueError("move_kl needs unclipped rows (optexp.models.reparam.unclipped)")
    mu0, s0 = (torch.from_numpy(np.asarray(a, np.float64).reshape(-1)) for a in old)
    mu1, s1 = (torch.from_numpy(np.asarray(a, np.float64).reshape(-1)) for a in new)
    x = z_old.reshape(z_old.shape[0], -1).double() / s0 + mu0
    z_new = ((x - mu1) * s1).clamp(-clip, clip).to(z_old.dtype).reshape(z_old.shape)
    return float(before.kl(policy(z_new)).mean())
