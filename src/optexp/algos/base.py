"""The algorithm protocol, the registry that ``--algo`` reads, and typed iteration statistics.

An algorithm is built from a :class:`~optexp.config.TrainConfig` and a vector environment and
runs one policy iteration per :meth:`Algorithm.iteration` call; the trainer only loops, logs and
checkpoints. Adding an algorithm is one file in ``algos/`` with an ``@register("name")`` class:
the trainer does not change.

Checkpoint layout every algorithm's ``state_dict`` keeps (evaluation and ``optexp.load`` read
it): ``"policy"`` (the policy's ``state_dict``) and ``"sampler"["normalizer"]`` (the observation
normalizer's state).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
from torch import nn

from optexp.data import EpisodeStats, stat

if TYPE_CHECKING:
    from optexp.algos.steps import PolicyStepStats
    from optexp.models.values import ValueFitStats


@dataclass(frozen=True, kw_only=True)
class PopulationStats:
    """What every population method (CEM, CMA-ES; sec. 2.5) reports per iteration (each field
    a progress.csv column)."""

    population_best: float = stat(
        "the best candidate's episode return this iteration", console=("best", "{:>8.1f}")
    )
    elite_return_mean: float = stat(
        "mean return of CEM's elite set (NaN for methods without one)",
        default=math.nan,
        console=("elite", "{:>8.1f}"),
    )
    search_std_mean: float = stat(
        "mean standard deviation of the search distribution after the update (CEM: the refit σ "
        "with [SL06]'s extra noise; CMA-ES: σ·sqrt(diag C))",
        console=("sigma", "{:>7.3f}"),
    )

    @classmethod
    def of(
        cls, returns: np.ndarray, *, search_std_mean: float, elite_return_mean: float = math.nan
    ) -> PopulationStats:
        """From the population's returns ``[C]`` and the updated search distribution."""
        return cls(
            population_best=float(np.max(returns)),
            search_std_mean=float(search_std_mean),
            elite_return_mean=float(elite_return_mean),
        )


@dataclass(frozen=True, kw_only=True)
class PolicyGradientCounters:
    """Run totals every policy-gradient algorithm reports (they survive resumes)."""

    rejected_steps_total: int = stat(
        "policy steps so far that left θ unchanged (line search failed)"
    )
    cg_nonpositive_total: int = stat(
        "iterations so far whose conjugate gradient met pᵀAp ≤ 0 and stopped"
    )


@dataclass(frozen=True)
class IterationStats:
    """What one iteration of any algorithm reports; :meth:`row` flattens it for progress.csv.

    Attributes:
        env_steps: environment steps taken in this iteration (trunk and branches for vine,
            every candidate's episode for population methods).
        episodes: the episodes that ended in it.
        time_sampling, time_policy, time_value: seconds in each stage.
        policy: the policy step, for policy-gradient methods.
        value: the value fit, where there is a value function.
        counters: the policy-gradient run totals.
        population: the population methods' shared statistics.
        extra: figures of one algorithm only (e.g. a custom algorithm's); each must be a
            column of one of the algorithm's ``stats_types`` (the logger refuses others).
    """

    env_steps: int
    episodes: EpisodeStats
    time_sampling: float
    time_policy: float
    time_value: float = 0.0
    policy: PolicyStepStats | None = None
    value: ValueFitStats | None = None
    counters: PolicyGradientCounters | None = None
    population: PopulationStats | None = None
    extra: dict[str, float] = field(default_factory=dict)

    def row(self) -> dict[str, float]:
        """The flat progress.csv row: each typed part's fields are its columns (names
        unchanged from the untyped rows, so old progress.csv files and resumes agree)."""
        out: dict[str, float] = {**asdict(self.episodes)}
        for part in (self.policy, self.value, self.counters, self.population):
            if part is not None:
                out.update({k: float(v) for k, v in asdict(part).items()})
        clash = sorted(set(self.extra) & set(out))
        if clash:
            raise ValueError(f"extra statistics {clash} would overwrite typed columns")
        out.update(self.extra)
        out.update(
            time_sampling=self.time_sampling,
            time_policy=self.time_policy,
            time_value=self.time_value,
        )
        return out


class Algorithm(Protocol):
    """One policy optimizer, advanced by ``iteration``.

    The wiring (:mod:`optexp.run.build`) builds the built-in families from the registries: a
    policy-gradient class (``uses_sampler = True``) gets a policy, a sample source, a value
    function where the sampler fits one and the step rule of its ``make_rule``; a population
    class gets a policy and its ``options_from(cfg)``. ``options`` names the options
    dataclasses it reads (the config owns their keys when it is selected). A class that wires
    itself defines ``from_config(cfg, env)`` instead.

    ``stats_types``: the statistics records (:func:`optexp.data.stat` fields) whose fields are
    the algorithm's progress.csv columns, besides the trainer's own (iteration, steps, times);
    an algorithm without it logs :class:`~optexp.data.EpisodeStats` only.
    """

    name: ClassVar[str]
    policy: nn.Module

    @property
    def stats_types(self) -> tuple[type, ...]: ...

    def iteration(self) -> IterationStats: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, s: dict[str, Any]) -> None: ...


REGISTRY: dict[str, type] = {}


def register(name: str) -> Callable[[type], type]:
    """Class decorator: make an algorithm selectable as ``--algo name``."""

    def deco(cls: type) -> type:
        if name in REGISTRY:
            raise ValueError(f"algorithm {name!r} is registered twice")
        cls.name = name  # type: ignore[attr-defined]
        REGISTRY[name] = cls
        return cls

    return deco


ORDER = ("trpo", "npg", "vpg", "cem", "cma")


def algorithm_names() -> tuple[str, ...]:
    """The registered algorithms (built-in ones first, in the thesis's order)."""
    import optexp.algos  # noqa: F401  (registers the built-in algorithms)

    return tuple(sorted(REGISTRY, key=lambda n: (ORDER.index(n) if n in ORDER else 99, n)))


def get_algorithm(name: str) -> type:
    """The registered class for ``--algo name``; a ValueError naming the choices otherwise."""
    import optexp.algos  # noqa: F401  (registers the built-in algorithms)

    if name not in REGISTRY:
        raise ValueError(f"unknown algorithm {name!r}: use one of {', '.join(REGISTRY)}")
    return REGISTRY[name]
