"""Loaded DiCE: any-order score-function surrogates for trajectories, with λ-discounted history.

Beyond the thesis (Farquhar, Whiteson & Foerster 2019, "Loaded DiCE"). For a trajectory with
actions ``a_0 … a_{T−1}`` and costs ``c_t`` received after ``a_t`` (the RL graph of Eq. 44), the
DiCE form of sec. 5.3.3 weighs each cost by ``□(Σ_{t' ≤ t} log π_{t'})``: its higher derivatives
contain products of score terms of *every* earlier action, whose variance grows with the horizon.
Loaded DiCE writes the objective with advantages and discounts the dependence on the past:

    w_t = log π_t + λ w_{t−1}                   (w_{−1} = 0)
    L   = Σ_t (□(w_t) − □(w_t − log π_t)) · A_t,   A_t = Σ_{j ≥ t} γ^{j−t} c_j − b_t

* every order, λ = 1, ``b = 0``: equal to plain DiCE ``Σ_t □(τ_t) c_t`` up to a constant;
* first order, every λ: ``∇L = Σ_t ∇log π_t A_t`` (REINFORCE with reward-to-go, Eq. 44);
* the baseline term ``□(λ w_{t−1})(□(log π_t) − 1) b_t`` has zero expectation at every order
  (``E_{a_t}[□(log π_t)] ≡ 1``), so ``b_t(s_t)`` keeps every derivative unbiased (Theorem 2);
* λ < 1: higher derivatives drop cross terms with actions ``k`` steps back by ``λ^k`` — biased,
  lower variance. λ = 0 keeps only same-step terms.

Measured bias and variance on a small MDP: ``benchmarks/scg/loaded_dice_mdp.py``, BENCHMARKS.md.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .errors import NodeSpecError
from .record import Sample
from .surrogate import baseline_values, magic_box

__all__ = ["loaded_dice", "reward_to_go", "trajectory"]


def reward_to_go(costs: Tensor, gamma: float = 1.0) -> Tensor:
    """``R_t = Σ_{j ≥ t} γ^{j−t} c_j`` for time-major costs ``[T, n]`` → ``[T, n]``."""
    out = torch.empty_like(costs)
    acc = torch.zeros_like(costs[0])
    for t in range(costs.shape[0] - 1, -1, -1):
        acc = costs[t] + gamma * acc
        out[t] = acc
    return out


def loaded_dice(
    log_probs: Tensor,
    costs: Tensor,
    *,
    lam: float = 1.0,
    gamma: float = 1.0,
    baselines: Tensor | None = None,
    weights: Tensor | None = None,
) -> Tensor:
    """The Loaded-DiCE surrogate (module docstring); we minimize, as everywhere in ``scg``.

    Args:
        log_probs: ``log π(a_t | s_t)``, time-major ``[T, n]``, differentiable in θ.
        costs: ``c_t`` ``[T, n]`` (detached; costs must reach θ only through the actions).
        lam: λ ∈ [0, 1], the discount of earlier actions in the higher-order terms.
        gamma: discount γ ∈ [0, 1] of the reward-to-go.
        baselines: ``b_t`` ``[T, n]``, a function of the history before ``a_t`` (Theorem 2).
        weights: per-trajectory weights ``[n]`` (enumeration probabilities); default ``1/n``.

    Returns:
        Scalar surrogate; its derivatives of every order estimate those of ``E[Σ_t γ^t c_t]``
        (exactly for λ = 1).
    """
    if log_probs.dim() != 2 or costs.shape != log_probs.shape:
        raise NodeSpecError(
            f"loaded_dice needs log_probs and costs of one shape [T, n]; got"
            f" {list(log_probs.shape)} and {list(costs.shape)}"
        )
    if not 0.0 <= lam <= 1.0:
        raise NodeSpecError(f"loaded_dice lam={lam!r} is not allowed; use 0 <= lam <= 1")
    if not 0.0 <= gamma <= 1.0:
        raise NodeSpecError(f"loaded_dice gamma={gamma!r} is not allowed; use 0 <= gamma <= 1")
    if baselines is not None and baselines.shape != costs.shape:
        raise NodeSpecError(
            f"loaded_dice baselines have shape {list(baselines.shape)}; expected"
            f" {list(costs.shape)}"
        )
    adv = reward_to_go(costs.detach(), gamma)
    if baselines is not None:
        adv = adv - baselines.detach()
    n = log_probs.shape[1]
    w = torch.zeros_like(log_probs[0])
    per = torch.zeros_like(log_probs[0])
    for t in range(log_probs.shape[0]):
        past = lam * w  # λ w_{t−1} = w_t − log π_t
        w = log_probs[t] + past
        discount = gamma**t
        # Loaded DiCE: (□(w_t) − □(w_t − log π_t)) A_t; the γ^t keeps the discounted objective.
        per = per + discount * (magic_box(w) - magic_box(past)) * adv[t]
    if weights is None:
        return per.sum() / n
    return (weights.detach() * per).sum()


def trajectory(
    sample: Sample, actions: list[str], costs: list[str]
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Time-major tensors of a sampled trajectory program, for :func:`loaded_dice`.

    Args:
        sample: a traced or explicit-graph sample.
        actions: the score-function sites ``a_0 … a_{T−1}``, in time order.
        costs: the cost sites ``c_0 … c_{T−1}`` (``c_t`` received after ``a_t``).

    Returns:
        ``(log_probs [T, n], costs [T, n] detached, baselines [T, n] or None)``; the baselines
        are the sites' Theorem-2 baselines (computed once per sample, as for ``surrogate()``),
        ``None`` if no action site has one.
    """
    if len(actions) != len(costs) or not actions:
        raise NodeSpecError(
            f"trajectory needs one cost per action; got {len(actions)} actions and"
            f" {len(costs)} costs"
        )
    for a in actions:
        rec = sample.stochastic.get(a)
        if rec is None or not rec.is_score:
            raise NodeSpecError(
                f"trajectory: {a!r} is not a score-function site of the sample; sites:"
                f" {sorted(k for k, r in sample.stochastic.items() if r.is_score)}"
            )
    for c in costs:
        if c not in sample.cost_values:
            raise NodeSpecError(
                f"trajectory: {c!r} is not a cost of the sample; costs:"
                f" {sorted(sample.cost_values)}"
            )
    n = sample.n
    lp = torch.stack([sample.stochastic[a].log_prob.expand(n) for a in actions])  # type: ignore[union-attr]
    cs = torch.stack([sample.cost_values[c].detach() for c in costs])
    b, _ = baseline_values(sample, fit=False)
    if not any(a in b for a in actions):
        return lp, cs, None
    base = torch.stack([b[a] if a in b else torch.zeros_like(cs[0]) for a in actions])
    return lp, cs, base
