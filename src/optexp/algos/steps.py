"""Step rules: how a :class:`~optexp.algos.problem.PolicyGradientProblem` becomes a new θ.

* :class:`TrustRegionRule` — CG direction, β = sqrt(2δ/sᵀAs), KL-checked line search (TRPO,
  sec. 3.6 and 3.12).
* :class:`NaturalGradientRule` — θ + (1/λ) A⁻¹ g with a fixed step size (sec. 3.7; the "natural
  gradient" of sec. 3.8.1).
* :class:`FirstOrderRule` — Adam or SGD on −L (Algorithm 2's "vanilla" policy gradient).

Each returns the same typed :class:`PolicyStepStats`, so every algorithm logs the same columns.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import torch

from optexp.algos.problem import PolicyGradientProblem
from optexp.core.networks import flat_params
from optexp.core.optim.trust_region import TrustRegionResult, natural_step, trust_region_step
from optexp.data import stat


@dataclass(frozen=True, kw_only=True)
class PolicyStepStats:
    """One policy update; each field is a progress.csv column (:func:`~optexp.data.stat`).

    A step rule with figures of its own reports a subclass with more fields and names it in its
    ``stats_type``: the columns follow, with no edit to the logger.
    """

    kl: float = stat(
        "mean KL(π_old ‖ π_new) over the batch's states after the step",
        console=("kl", "{:>7.4f}"),
    )
    kl_max: float = stat("the maximum over states of the same KL")
    entropy: float = stat("mean entropy of π_new", console=("ent", "{:>6.2f}"))
    surrogate_gain: float = stat("L(θ_new) − L(θ_old)")
    expected_gain: float = stat(
        "the linear model's gᵀΔθ, g = ∇L(θ_old), Δθ = θ_new − θ_old (0 if the step is rejected)"
    )
    line_search_steps: float = stat(
        "candidate steps evaluated by trpo's line search (NaN for npg, which has none; vpg "
        "logs its number of gradient steps)",
        console=("ls", "{:>2.0f}"),
    )
    step_accepted: float = stat("1 if θ moved")
    step_fraction: float = stat(
        "accepted fraction of the maximal step (npg: 1 when its fixed step is taken, 0 when "
        "not; vpg: 1)"
    )
    kl_limit: float = stat(
        "the trust region δ this step used (TRPO: max_kl, shrunk when the batch's advantages "
        "are small against the return's scale; NaN for the other rules)",
        default=math.nan,
    )
    cg_residual: float = stat(
        "final ‖g − As‖² of conjugate gradient (NaN for first-order rules)", default=math.nan
    )
    cg_iterations: float = stat("conjugate-gradient iterations run", default=math.nan)
    cg_nonpositive_curvature: float = stat(
        "1 if conjugate gradient met pᵀAp ≤ 0 and stopped there", default=0.0
    )
    time_fvp_setup: float = stat("seconds building the Fisher-vector product", default=0.0)


class StepRule(Protocol):
    """Moves the problem's policy in place and reports what it did (a ``stats_type``: its
    fields are the rule's progress.csv columns)."""

    @property
    def stats_type(self) -> type[PolicyStepStats]: ...

    def step(self, problem: PolicyGradientProblem) -> PolicyStepStats: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, s: dict[str, Any]) -> None: ...


def _after(problem: PolicyGradientProblem) -> tuple[float, float, float]:
    with torch.no_grad():
        # the line search's last pass and its per-state KL, where θ is there
        dist_new, kl = problem.at_current()
        return float(kl.mean()), float(kl.max()), float(dist_new.entropy().mean())


def _from_result(
    problem: PolicyGradientProblem,
    res: TrustRegionResult,
    t_setup: float,
    kl_limit: float = math.nan,
) -> PolicyStepStats:
    kl, kl_max, ent = _after(problem)
    return PolicyStepStats(
        kl=kl,
        kl_max=kl_max,
        entropy=ent,
        surrogate_gain=res.improvement,
        expected_gain=res.expected_improvement,
        line_search_steps=float(res.line_search_steps),
        step_accepted=float(res.accepted),
        step_fraction=res.step_fraction,
        cg_residual=res.cg_residual,
        cg_iterations=float(res.cg_iterations),
        cg_nonpositive_curvature=float(res.nonpositive_curvature),
        time_fvp_setup=t_setup,
        kl_limit=kl_limit,
    )


def evidence_kl_limit(max_kl: float, adv_scale: float | None, floor: float) -> float:
    """δ' = δ · min(1, (a / κ)²): the trust region for a batch whose advantages have spread
    ``a`` (std(Â) over the discounted return's running std), ``κ`` = ``floor``.

    TRPO's step is scale-free: β = sqrt(2δ / sᵀAs) spends the whole δ whatever the size of g,
    so a batch that holds no information (every episode cut by the time limit at the maximum
    return, Â only the value function's residual error, a ≈ 0.003) moves the policy as far as
    one full of it (a ≈ 0.1-0.6), and the policy random-walks off the maximum. Below κ the step
    is instead the natural-gradient step of sec. 3.7 with its length ∝ a (KL ∝ a²), continuous
    with the trust-region step at a = κ. ``floor`` 0 or an unknown scale: δ unchanged.
    """
    if floor <= 0 or adv_scale is None or not math.isfinite(adv_scale):
        return max_kl
    return max_kl * min(1.0, (adv_scale / floor) ** 2)


def _gradient_and_fisher(problem: PolicyGradientProblem) -> tuple[torch.Tensor, Any, float]:
    """g, the Fisher-vector product, and the seconds spent building the product."""
    g = problem.gradient()
    t0 = time.perf_counter()
    fvp = problem.fisher_product()
    return g, fvp, time.perf_counter() - t0


class _Stateless:
    stats_type: type[PolicyStepStats] = PolicyStepStats

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        pass


class TrustRegionRule(_Stateless):
    """TRPO's step: maximize L subject to D ≤ δ (Eq. 14, or Eq. 13 with ``kl="max"``)."""

    def __init__(
        self,
        *,
        max_kl: float = 0.01,
        cg_iters: int = 10,
        backtrack_ratio: float = 0.8,
        max_backtracks: int = 10,
        adv_scale_floor: float = 0.0,
    ) -> None:
        self.max_kl = max_kl
        self.cg_iters = cg_iters
        self.backtrack_ratio = backtrack_ratio
        self.max_backtracks = max_backtracks
        self.adv_scale_floor = adv_scale_floor

    def step(self, problem: PolicyGradientProblem) -> PolicyStepStats:
        kl_limit = evidence_kl_limit(
            self.max_kl, problem.advantage_scale(), self.adv_scale_floor
        )  # δ' ≤ δ of Eq. (14)
        if kl_limit <= 0.0:  # a = 0: every score equal, the batch says nothing about the actions
            none = TrustRegionResult(False, 0.0, 0, 0.0, 0.0, 0.0, math.nan, math.nan)
            return _from_result(problem, none, 0.0, kl_limit)
        g, fvp, t_setup = _gradient_and_fisher(problem)
        t0 = time.perf_counter()
        scale = problem.step_scale()
        t_setup += time.perf_counter() - t0
        res = trust_region_step(
            problem.policy,
            problem.evaluate,
            g,
            fvp,
            kl_limit,
            max(self.cg_iters, problem.min_cg_iters),
            self.backtrack_ratio,
            self.max_backtracks,
            params=problem.params,
            step_scale=scale,
            objective_old=problem.objective_old,
        )
        return _from_result(problem, res, t_setup, kl_limit)


class NaturalGradientRule(_Stateless):
    """The natural policy gradient [Kak02]: θ + (1/λ) A⁻¹ g, ``step_size`` = 1/λ (sec. 3.7)."""

    def __init__(self, *, step_size: float = 0.1, cg_iters: int = 10) -> None:
        self.step_size = step_size
        self.cg_iters = cg_iters

    def step(self, problem: PolicyGradientProblem) -> PolicyStepStats:
        g, fvp, t_setup = _gradient_and_fisher(problem)
        res = natural_step(
            problem.policy,
            problem.evaluate,
            g,
            fvp,
            self.step_size,
            self.cg_iters,
            params=problem.params,
            objective_old=problem.objective_old,
        )
        # no line search: NaN (an empty progress.csv cell), not "1 step" that reads as a line
        # search that accepted its first try; step_fraction stays the fraction taken (1 or 0)
        return dataclasses.replace(_from_result(problem, res, t_setup), line_search_steps=math.nan)


class FirstOrderRule:
    """Algorithm 2's update: ``steps`` gradient steps of Adam or SGD on −L (the surrogate's
    gradient at θ_old is the policy gradient ĝ = Σ ∇log π(a_t|s_t) Â_t / N)."""

    stats_type: type[PolicyStepStats] = PolicyStepStats

    def __init__(
        self,
        *,
        params: list[torch.nn.Parameter],
        optimizer: Literal["adam", "sgd"] = "adam",
        lr: float = 1e-2,
        steps: int = 1,
    ) -> None:
        if optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer {optimizer!r} unknown: use adam or sgd")
        self.steps = steps
        self.optimizer: torch.optim.Optimizer = (
            torch.optim.Adam(params, lr=lr) if optimizer == "adam" else torch.optim.SGD(params, lr)
        )

    def step(self, problem: PolicyGradientProblem) -> PolicyStepStats:
        with torch.no_grad():
            l_old = float(problem.evaluate()[0])
        theta_old = flat_params(problem.policy, problem.params)
        g_old: torch.Tensor | None = None  # g = ∇L(θ_old), the first step's gradient
        for _ in range(self.steps):
            loss = -problem.surrogate(problem.policy(problem.batch.obs))
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grads = [p.grad for p in problem.params if p.grad is not None]
            if not all(bool(torch.isfinite(gr).all()) for gr in grads):
                raise FloatingPointError("the policy gradient has non-finite entries")
            if g_old is None:
                g_old = -torch.cat(
                    [
                        (p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                        for p in problem.params
                    ]
                )
            self.optimizer.step()
        with torch.no_grad():
            l_new = float(problem.evaluate()[0])
        assert g_old is not None  # steps >= 1
        delta = flat_params(problem.policy, problem.params) - theta_old
        expected = float(g_old @ delta)  # the linear model's gᵀΔθ, as the other rules log
        kl, kl_max, ent = _after(problem)
        return PolicyStepStats(
            kl=kl,
            kl_max=kl_max,
            entropy=ent,
            surrogate_gain=l_new - l_old,
            expected_gain=expected,
            line_search_steps=float(self.steps),
            step_accepted=1.0,
            step_fraction=1.0,
        )

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(s["optimizer"])
