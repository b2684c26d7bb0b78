"""Returns and advantage estimators over time-major batches (thesis sec. 4.3).

All functions take ``[T, N]`` tensors (T steps of N parallel environments) and treat the two
kinds of episode end differently:

* ``terminated[t]``: s_{t+1} is a true terminal state, V(s_{t+1}) = 0.
* ``truncated[t]``: the episode was cut by a time limit; the return is bootstrapped from
  ``next_values[t]`` = V(s_{t+1}), the value of the real last observation.

``next_values[t]`` is V of the state reached by step t (before any reset). The last step of the
batch, if not an episode end, bootstraps from ``next_values[T-1]``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def td_residuals(
    rewards: Tensor, values: Tensor, next_values: Tensor, terminated: Tensor, gamma: float
) -> Tensor:
    """δ_t = r_t + γ V(s_{t+1}) − V(s_t), with V(s_{t+1}) = 0 at termination (sec. 4.3)."""
    return rewards + gamma * next_values * (~terminated).to(rewards.dtype) - values


def gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    gamma: float,
    lam: float,
) -> Tensor:
    """GAE(γ, λ): Â_t = Σ_l (γλ)^l δ_{t+l}, the sum stopping at the episode's end (Eq. 26).

    Args:
        rewards, values, next_values: ``[T, N]`` float.
        terminated, truncated: ``[T, N]`` bool.
        gamma, lam: γ and λ in [0, 1].

    Returns:
        Advantages ``[T, N]``.
    """
    delta = td_residuals(rewards, values, next_values, terminated, gamma)
    cont = (~(terminated | truncated)).to(rewards.dtype)
    adv = torch.empty_like(delta)
    running = torch.zeros_like(delta[0])
    for t in range(delta.shape[0] - 1, -1, -1):
        running = delta[t] + gamma * lam * cont[t] * running  # Eq. (26), backwards recursion
        adv[t] = running
    return adv


def discounted_returns(
    rewards: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    gamma: float,
) -> Tensor:
    """V̂_t = Σ_l γ^l r_{t+l} to the episode's end (Eq. 32's target), bootstrapped at truncation
    and at the end of the batch from ``next_values``.

    Returns:
        ``[T, N]`` discounted returns.
    """
    not_term = (~terminated).to(rewards.dtype)
    cont = (~(terminated | truncated)).to(rewards.dtype)
    out = torch.empty_like(rewards)
    T = rewards.shape[0]
    running = next_values[T - 1] * not_term[T - 1]
    for t in range(T - 1, -1, -1):
        # at an episode end restart from the bootstrap value (0 if terminal)
        boot = next_values[t] * not_term[t]
        running = rewards[t] + gamma * (cont[t] * running + (1.0 - cont[t]) * boot)
        out[t] = running
    return out


def time_baseline(returns: Tensor, timesteps: Tensor) -> Tensor:
    """The "No VF" baseline of sec. 4.6.3: the batch's mean return at each within-episode timestep.

    Args:
        returns: ``[T, N]`` discounted returns.
        timesteps: ``[T, N]`` int, the within-episode time index of each sample.

    Returns:
        ``[T, N]``: for each sample, the mean of ``returns`` over samples with the same timestep.
    """
    t = timesteps.reshape(-1).long()
    r = returns.reshape(-1)
    sums = torch.zeros(int(t.max()) + 1, dtype=r.dtype).index_add_(0, t, r)
    counts = torch.zeros_like(sums).index_add_(0, t, torch.ones_like(r))
    return (sums / counts)[t].view_as(returns)
