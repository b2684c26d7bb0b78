"""Returns, advantage estimators and value targets over time-major batches (sec. 4.3-4.6).

All functions take ``[T, N]`` tensors (T steps of N parallel environments) and treat the two
kinds of episode end differently:

* ``terminated[t]``: s_{t+1} is a true terminal state, V(s_{t+1}) = 0.
* ``truncated[t]``: the episode was cut by a time limit; the return is bootstrapped from
  ``next_values[t]`` = V(s_{t+1}), the value of the real last observation.

``next_values[t]`` is V of the state reached by step t (before any reset). The last step of the
batch, if not an episode end, bootstraps from ``next_values[T-1]``: the batch's end cuts an
episode like a time limit does (it continues in the next batch).

Every function checks its ``[T, N]`` inputs on entry and raises ``ValueError`` naming the bad one.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

ValueTarget = Literal["mc", "td_lambda"]
VALUE_TARGETS: tuple[str, ...] = ("mc", "td_lambda")


def _check(floats: dict[str, Tensor], flags: dict[str, Tensor], **coefs: float) -> None:
    """Raise ``ValueError`` unless every tensor is ``[T, N]`` of one shape, flags are bool, floats
    are floating point and each coefficient lies in [0, 1]."""
    shape = None
    for name, x in {**floats, **flags}.items():
        if not isinstance(x, Tensor) or x.dim() != 2:
            got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"{name} must be a [T, N] tensor, got {got}")
        if shape is None:
            shape = x.shape
        elif x.shape != shape:
            raise ValueError(f"{name} has shape {tuple(x.shape)}, expected {tuple(shape)}")
    for name, x in flags.items():
        if x.dtype != torch.bool:
            raise ValueError(f"{name} must be a bool tensor, got {x.dtype}")
    for name, x in floats.items():
        if not x.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got {x.dtype}")
    for name, c in coefs.items():
        if not 0.0 <= c <= 1.0:
            raise ValueError(f"{name} must lie in [0, 1], got {c}")
    if shape is not None and shape[0] == 0:
        raise ValueError("the batch has T = 0 steps")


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
    _check(
        {"rewards": rewards, "values": values, "next_values": next_values},
        {"terminated": terminated, "truncated": truncated},
        gamma=gamma,
        lam=lam,
    )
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
    _check(
        {"rewards": rewards, "next_values": next_values},
        {"terminated": terminated, "truncated": truncated},
        gamma=gamma,
    )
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


def td_lambda_returns(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    gamma: float,
    lam: float,
) -> Tensor:
    """TD(λ) value targets V̂^λ_t = V_φold(s_t) + Σ_l (γλ)^l δ_{t+l} (sec. 4.5, footnote 2).

    ``values`` are V_φold(s_t) ``[T, N]``; the sum stops at the episode's end as in :func:`gae`.
    λ = 1 gives :func:`discounted_returns` (Eq. 32), λ = 0 the one-step target r_t + γV(s_{t+1}).

    Returns:
        ``[T, N]`` targets.
    """
    return values + gae(rewards, values, next_values, terminated, truncated, gamma, lam)


def value_targets(
    kind: ValueTarget,
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    gamma: float,
    lam: float,
) -> Tensor:
    """The value fit's regression targets V̂ ``[T, N]`` by name.

    ``mc``: the discounted return (Eq. 32), bootstrapped from ``next_values`` only where the
    episode was cut (time limit or batch end), never at a true termination. ``td_lambda``: the
    TD(λ) targets of sec. 4.5's footnote (:func:`td_lambda_returns`).
    """
    if kind == "mc":
        return discounted_returns(rewards, next_values, terminated, truncated, gamma)  # Eq. (32)
    if kind == "td_lambda":
        return td_lambda_returns(rewards, values, next_values, terminated, truncated, gamma, lam)
    raise ValueError(f"value target {kind!r} unknown: use one of {', '.join(VALUE_TARGETS)}")


def episode_timesteps(terminated: Tensor, truncated: Tensor, start: Tensor | None = None) -> Tensor:
    """k_t, the index of each step within its episode, from the episode-end flags.

    Args:
        terminated, truncated: ``[T, N]`` bool.
        start: ``[N]`` int, the steps already taken at t = 0 by the episode then running (it began
            in an earlier batch); zeros if omitted.

    Returns:
        ``[T, N]`` int64.
    """
    _check({}, {"terminated": terminated, "truncated": truncated})
    T, N = terminated.shape
    k = torch.zeros(N, dtype=torch.int64) if start is None else start.to(torch.int64).clone()
    if k.shape != (N,) or bool((k < 0).any()):
        raise ValueError(f"start must be [N] = [{N}] non-negative integers, got {start}")
    out = torch.empty(T, N, dtype=torch.int64)
    done = terminated | truncated
    for t in range(T):
        out[t] = k
        k = torch.where(done[t], 0, k + 1)
    return out


def _check_timesteps(timesteps: Tensor, shape: torch.Size) -> None:
    bad_type = timesteps.is_floating_point() or timesteps.dtype == torch.bool
    if bad_type or timesteps.shape != shape:
        raise ValueError(
            f"timesteps must be an integer tensor of shape {tuple(shape)}, "
            f"got {timesteps.dtype} {tuple(timesteps.shape)}"
        )
    if bool((timesteps < 0).any()):
        raise ValueError(f"timesteps must be >= 0, got minimum {int(timesteps.min())}")


def time_baseline(returns: Tensor, timesteps: Tensor) -> Tensor:
    """The "No VF" baseline of sec. 4.6.3: the batch's mean return at each within-episode timestep.

    Args:
        returns: ``[T, N]`` discounted returns.
        timesteps: ``[T, N]`` int, the within-episode time index of each sample.

    Returns:
        ``[T, N]``: for each sample, the mean of ``returns`` over samples with the same timestep
        (each trajectory has at most one sample at a given index, so this is the mean over the
        batch's trajectories that reach that index).
    """
    _check({"returns": returns}, {})
    _check_timesteps(timesteps, returns.shape)
    t = timesteps.reshape(-1).long()
    r = returns.reshape(-1)
    sums = torch.zeros(int(t.max()) + 1, dtype=r.dtype).index_add_(0, t, r)
    counts = torch.zeros_like(sums).index_add_(0, t, torch.ones_like(r))
    return (sums / counts)[t].view_as(returns)


def time_dependent_baseline(
    rewards: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    timesteps: Tensor,
    gamma: float,
    next_values: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The "No VF" condition of sec. 4.6.3: returns R_t and the time-dependent baseline b(k_t).

    R_t is the discounted return (Eq. 32) to the end of the episode's segment in this batch; b(k)
    is R averaged over the batch's trajectories at within-episode index k, so that the policy step
    uses Â_t = R_t − b(k_t). Without a value function there is nothing to bootstrap from, so where
    an episode is cut (time limit or the batch's end) R_t is the truncated sum unless
    ``next_values`` supplies bootstrap values.

    Args:
        rewards: ``[T, N]`` float.
        terminated, truncated: ``[T, N]`` bool.
        timesteps: ``[T, N]`` int, each step's index within its episode (``Batch.timesteps``;
            an episode carried over from the previous batch starts above 0). Checked against the
            flags: it must restart at 0 after each episode end and count up by one otherwise.
        gamma: γ in [0, 1].
        next_values: ``[T, N]`` bootstrap values at cuts; zeros if omitted.

    Returns:
        ``(returns, baseline)``, both ``[T, N]``.
    """
    if next_values is None:
        next_values = torch.zeros_like(rewards)
    returns = discounted_returns(rewards, next_values, terminated, truncated, gamma)
    _check_timesteps(timesteps, rewards.shape)
    expected = episode_timesteps(terminated, truncated, start=timesteps[0])
    if not torch.equal(timesteps.long(), expected):
        bad = (timesteps.long() != expected).nonzero()[0].tolist()
        raise ValueError(
            f"timesteps disagree with the episode-end flags at [t, n] = {bad}: "
            f"got {int(timesteps[bad[0], bad[1]])}, expected {int(expected[bad[0], bad[1]])}"
        )
    return returns, time_baseline(returns, timesteps)


ADVANTAGES: tuple[str, ...] = ("gae", "returns")
RETURN_BASELINES: tuple[str, ...] = ("none", "time", "value_function")


def return_advantages(
    baseline: str,
    returns: Tensor,
    *,
    values: Tensor | None = None,
    timesteps: Tensor | None = None,
) -> Tensor:
    """Chapter 3's single-path estimate: Q̂_t, the discounted sum of future rewards along the
    trajectory (sec. 3.5.1), minus a baseline chosen by name.

    ``none``: Â_t = Q̂_t (Eq. 16 with the raw Monte Carlo Q̂); ``time``: Â_t = Q̂_t − b(k_t), the
    batch's mean Q̂ at within-episode step k (sec. 4.6.3's "No VF"); ``value_function``:
    Â_t = Q̂_t − V(s_t) (Algorithm 2's baseline; with Q̂ bootstrapped from V where the batch cut
    the episode this is GAE(γ, 1), Eq. 26 at λ = 1).

    Args:
        baseline: ``none``, ``time`` or ``value_function``.
        returns: ``[T, N]`` (or ``[M, 1]``) discounted returns Q̂.
        values: ``[T, N]`` V(s_t), for ``value_function``.
        timesteps: ``[T, N]`` int within-episode indices, for ``time``.

    Returns:
        Â, the shape of ``returns``.
    """
    _check({"returns": returns}, {})
    if baseline == "none":
        return returns.clone()
    if baseline == "time":
        if timesteps is None:
            raise ValueError("baseline 'time' needs the samples' within-episode timesteps")
        return returns - time_baseline(returns, timesteps)  # Â_t = R_t − b(k_t), sec. 4.6.3
    if baseline == "value_function":
        if values is None:
            raise ValueError("baseline 'value_function' needs V(s_t) (values)")
        _check({"returns": returns, "values": values}, {})
        return returns - values  # Â_t = Q̂_t − V(s_t), Algorithm 2
    raise ValueError(f"baseline {baseline!r} unknown: use one of {', '.join(RETURN_BASELINES)}")
