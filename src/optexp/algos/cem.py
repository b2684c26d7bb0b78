"""The cross-entropy method, Algorithm 1 (thesis sec. 2.5), with the decreasing extra noise of
Szita and Lőrincz [SL06].

Each iteration: draw n candidates θ_i ~ N(μ, diag(σ²)), run one episode with each, keep the top
p% (the elite set), refit μ and σ² to it, and add the extra variance Z_t = Z_0 · max(1 − t/T, 0)
so σ does not collapse early ([SL06] used Z_t = max(5 − t/10, 0): Z_0 = 5, T = 50). With
``extra_decay_steps`` S the schedule runs on environment steps instead,
Z_t = Z_0 · max(1 − s_t/S, 0) with s_t the steps of the iterations before t, so that it ends
within a step budget whatever the episode lengths are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from optexp.algos.base import PopulationStats, register
from optexp.algos.population import PopulationAlgorithm, PopulationOptions
from optexp.options import Int, Real, option


@dataclass(kw_only=True)
class CEMOptions:
    """The cross-entropy method's elite set and extra noise (Algorithm 1, [SL06])."""

    elite_frac: float = option(
        "cem: elite fraction p (Algorithm 1)",
        check=Real(lo=0.0, hi=1.0, lo_open=True),
        default=0.2,
    )
    cem_extra_var: float = option(
        "cem: initial extra variance Z_0 [SL06]", check=Real(lo=0.0, hi=1e6), default=1.0
    )
    cem_extra_decay_iters: int = option(
        "cem: iterations over which the extra variance falls to 0 [SL06]",
        check=Int(lo=1, hi=10**8),
        default=50,
    )
    cem_extra_decay_steps: int | None = option(
        "cem: environment steps over which the extra variance falls to 0 (replaces "
        "cem_extra_decay_iters when set: a schedule that ends within a step budget)",
        check=Int(lo=1, hi=10**12, optional=True),
        default=None,
    )


@register("cem")
class CrossEntropyMethod(PopulationAlgorithm):
    """Algorithm 1 with [SL06]'s noise schedule; ``policy`` holds μ."""

    options = (PopulationOptions, CEMOptions)

    def __init__(
        self,
        *,
        elite_frac: float = 0.2,
        init_std: float = 1.0,
        extra_var: float = 1.0,
        extra_decay_iters: int = 50,
        extra_decay_steps: int | None = None,
        **kw: Any,
    ) -> None:
        super().__init__(**kw)
        if not 0.0 < elite_frac <= 1.0:
            raise ValueError(f"elite fraction must be in (0, 1], got {elite_frac}")
        self.n_elite = max(1, math.ceil(elite_frac * self.population))
        self.extra_var = extra_var
        self.extra_decay_iters = extra_decay_iters
        if extra_decay_steps is not None and extra_decay_steps < 1:
            raise ValueError(f"extra_decay_steps must be >= 1, got {extra_decay_steps}")
        self.extra_decay_steps = extra_decay_steps
        self.std = np.full(self.evaluator.dim, float(init_std))

    @classmethod
    def options_from(cls, cfg: Any) -> dict[str, Any]:
        return {
            "elite_frac": cfg.elite_frac,
            "init_std": cfg.dfo_init_std,
            "extra_var": cfg.cem_extra_var,
            "extra_decay_iters": cfg.cem_extra_decay_iters,
            "extra_decay_steps": cfg.cem_extra_decay_steps,
        }

    def extra_noise(self) -> float:
        """Z_t of [SL06], linear decrease to 0 over ``extra_decay_iters`` iterations (or over
        ``extra_decay_steps`` environment steps)."""
        if self.extra_decay_steps is not None:
            return self.extra_var * max(1.0 - self.env_steps / self.extra_decay_steps, 0.0)
        return self.extra_var * max(1.0 - self.iter / self.extra_decay_iters, 0.0)

    def propose(self) -> np.ndarray:
        mu = self.mean()
        z = self.rng.standard_normal((self.population, mu.size))
        return mu + z * self.std  # θ_i ~ N(μ, diag(σ²)), Algorithm 1

    def learn(self, thetas: np.ndarray, returns: np.ndarray) -> PopulationStats:
        elite = thetas[np.argsort(-returns, kind="stable")[: self.n_elite]]  # top p%
        mu = elite.mean(0)
        var = elite.var(0) + self.extra_noise()  # refit + [SL06] extra variance
        self.std = np.sqrt(var)
        self.set_mean(mu)
        top = np.sort(returns)[::-1][: self.n_elite]
        return PopulationStats.of(
            returns, search_std_mean=float(self.std.mean()), elite_return_mean=float(top.mean())
        )

    def state_dict(self) -> dict[str, Any]:
        s = super().state_dict()
        s["algo"]["std"] = self.std.copy()
        return s

    def load_state_dict(self, s: dict[str, Any]) -> None:
        super().load_state_dict(s)
        self.std = np.array(s["algo"]["std"], dtype=np.float64)
