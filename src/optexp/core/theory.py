"""Exact quantities on small finite MDPs, and Algorithm 3 as a checking tool (thesis sec. 3.2-3.3).

Everything here is computed exactly by linear algebra, with no sampling: the discounted return
η(π), V, Q and A of a tabular policy, the discounted visitation ρ_π (sec. 3.2), the local
approximation L_π(π̃) (Eq. 5), D_KL^max (Eq. 11) and the penalty coefficient C. The functions
serve as ground truth for tests of the sampled estimators, and :func:`approximate_policy_iteration`
runs Algorithm 3 and checks, at every iteration, that η never decreases and that the bound of
Eq. (11) holds.

Shapes: ``P [S, A, S]`` transition probabilities, ``R [S, A]`` expected rewards, ``rho0 [S]``,
policies ``pi [S, A]`` (rows sum to 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from optexp.core.distributions import Categorical


@dataclass(frozen=True)
class FiniteMDP:
    """A discounted MDP with ``S`` states and ``A`` actions."""

    P: np.ndarray
    R: np.ndarray
    rho0: np.ndarray
    gamma: float

    def __post_init__(self) -> None:
        S, A, S2 = self.P.shape
        if S != S2 or self.R.shape != (S, A) or self.rho0.shape != (S,):
            raise ValueError(f"inconsistent shapes P {self.P.shape}, R {self.R.shape}")
        if not np.allclose(self.P.sum(-1), 1.0) or not np.isclose(self.rho0.sum(), 1.0):
            raise ValueError("P's rows and rho0 must be probability distributions")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")

    @classmethod
    def random(cls, S: int, A: int, gamma: float, seed: int) -> FiniteMDP:
        rng = np.random.default_rng(seed)
        P = rng.dirichlet(np.full(S, 0.5), size=(S, A))
        return cls(P, rng.normal(size=(S, A)), rng.dirichlet(np.ones(S)), gamma)


@dataclass(frozen=True)
class Evaluation:
    """Exact values of a policy: ``V [S]``, ``Q [S, A]``, ``A [S, A]``, η and ρ_π ``[S]``."""

    V: np.ndarray
    Q: np.ndarray
    A: np.ndarray
    eta: float
    rho: np.ndarray


def evaluate(mdp: FiniteMDP, pi: np.ndarray) -> Evaluation:
    """V = (I − γP_π)⁻¹ r_π, Q = R + γ P V, A = Q − V, η = ρ₀ᵀV and ρ_π = ρ₀ᵀ(I − γP_π)⁻¹
    (the unnormalized discounted visitation Σ_t γ^t P(s_t = s) of sec. 3.2)."""
    S = mdp.R.shape[0]
    P_pi = np.einsum("sa,sat->st", pi, mdp.P)
    r_pi = (pi * mdp.R).sum(1)
    M = np.eye(S) - mdp.gamma * P_pi
    V = np.linalg.solve(M, r_pi)
    Q = mdp.R + mdp.gamma * mdp.P @ V
    rho = np.linalg.solve(M.T, mdp.rho0)
    return Evaluation(V, Q, Q - V[:, None], float(mdp.rho0 @ V), rho)


def surrogate(ev: Evaluation, pi_new: np.ndarray) -> float:
    """L_π(π̃) = η(π) + Σ_s ρ_π(s) Σ_a π̃(a|s) A_π(s, a) (Eq. 5)."""
    return ev.eta + float(ev.rho @ (pi_new * ev.A).sum(1))


def kl_max(pi: np.ndarray, pi_new: np.ndarray) -> float:
    """D_KL^max(π, π̃) = max_s KL(π(·|s) ‖ π̃(·|s)) (sec. 3.3), through the library's
    :class:`~optexp.core.distributions.Categorical` (so the tests of this module test it too)."""
    p = Categorical(torch.from_numpy(np.log(pi)))
    q = Categorical(torch.from_numpy(np.log(pi_new)))
    return float(p.kl(q).max())


def penalty(mdp: FiniteMDP, eps: float) -> float:
    """C = 2εγ / (1 − γ)² (Eq. 11)."""
    return 2.0 * eps * mdp.gamma / (1.0 - mdp.gamma) ** 2


def _max_linear_under_kl(p: np.ndarray, a: np.ndarray, kappa: float) -> np.ndarray:
    """argmax_q Σ q_a A_a subject to KL(p ‖ q) ≤ κ, for one state.

    Stationarity gives q_a = β p_a / (ν − A_a) with ν > max A; β normalizes q, and ν is found by
    bisection so that KL(p ‖ q) = κ (KL falls monotonically to 0 as ν → ∞).
    """
    if kappa <= 0 or np.ptp(a) < 1e-15:
        return p.copy()

    def q_of(nu: float) -> np.ndarray:
        w = p / (nu - a)
        return w / w.sum()

    def kl(q: np.ndarray) -> float:
        return float((p * np.log(p / q)).sum())

    top = float(a.max())
    lo, hi = top + 1e-12, top + 1.0
    while kl(q_of(hi)) > kappa:
        hi = top + 2.0 * (hi - top)
    if kl(q_of(lo)) <= kappa:
        return q_of(lo)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if kl(q_of(mid)) > kappa:
            lo = mid
        else:
            hi = mid
    return q_of(hi)


def maximize_penalized(ev: Evaluation, pi: np.ndarray, C: float) -> np.ndarray:
    """π_new = argmax_π̃ [L_π(π̃) − C D_KL^max(π, π̃)] (Algorithm 3's step).

    For a KL budget κ each state's best π̃ solves a linear program under a KL ball
    (:func:`_max_linear_under_kl`); the objective Σ_s ρ(s) f_s(κ) − Cκ is concave in κ, so κ is
    found by golden-section search on [0, κ_max].
    """

    def policy(kappa: float) -> np.ndarray:
        return np.stack([_max_linear_under_kl(pi[s], ev.A[s], kappa) for s in range(len(pi))])

    def objective(kappa: float) -> float:
        return surrogate(ev, policy(kappa)) - C * kappa

    lo, hi = 0.0, 1.0
    while objective(hi) > objective(hi / 2):
        hi *= 2.0
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    for _ in range(40):
        c, d = b - g * (b - a), a + g * (b - a)
        if objective(c) >= objective(d):
            b = d
        else:
            a = c
    best = 0.5 * (a + b)
    return policy(best) if objective(best) > objective(0.0) else pi.copy()


@dataclass
class PolicyIterationLog:
    """Per iteration: η(π_i), the bound's right-hand side at π_i+1 with Algorithm 3's C, and
    the D_KL^max of the step."""

    eta: list[float] = field(default_factory=list)
    bound: list[float] = field(default_factory=list)
    kl: list[float] = field(default_factory=list)


class BoundViolationError(AssertionError):
    """Eq. (11) or monotonic improvement failed (a defect in the code under test)."""


def approximate_policy_iteration(
    mdp: FiniteMDP, pi0: np.ndarray, iters: int = 20, tol: float = 1e-9
) -> tuple[np.ndarray, PolicyIterationLog]:
    """Algorithm 3 with exact advantages; raises :class:`BoundViolationError` if η ever decreases
    or η(π_i+1) < L_πi(π_i+1) − C D_KL^max(π_i, π_i+1) (Eq. 11) at any iteration.

    ε' = max_s max_a |A_πi(s, a)| as in Algorithm 3 (≥ the ε of Eq. 11, so the bound is the
    looser, and still must hold).
    """
    log = PolicyIterationLog()
    pi = pi0.copy()
    ev = evaluate(mdp, pi)
    for i in range(iters):
        eps = float(np.abs(ev.A).max())
        C = penalty(mdp, eps)
        new = maximize_penalized(ev, pi, C)
        new_ev = evaluate(mdp, new)
        d = kl_max(pi, new)
        bound = surrogate(ev, new) - C * d  # Eq. (11)'s right-hand side
        log.eta.append(ev.eta)
        log.bound.append(bound)
        log.kl.append(d)
        if new_ev.eta < bound - tol:
            raise BoundViolationError(f"iteration {i}: η = {new_ev.eta:.12g} < bound {bound:.12g}")
        if new_ev.eta < ev.eta - tol:
            raise BoundViolationError(
                f"iteration {i}: η fell from {ev.eta:.12g} to {new_ev.eta:.12g}"
            )
        pi, ev = new, new_ev
    log.eta.append(ev.eta)
    return pi, log
