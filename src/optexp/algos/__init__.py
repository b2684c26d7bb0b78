"""Policy optimization algorithms on one layer, selected by ``--algo`` from :data:`REGISTRY`.

Each algorithm is a short file over the shared core (:mod:`optexp.algos.problem`,
:mod:`optexp.algos.steps`, the samplers): ``trpo`` (single path or vine, mean or max KL, any
Fisher product), ``npg``, ``vpg``, ``cem``, ``cma``.
"""

from optexp.algos.base import (
    REGISTRY,
    Algorithm,
    IterationStats,
    PolicyGradientCounters,
    PopulationStats,
    algorithm_names,
    get_algorithm,
    register,
)
from optexp.algos.cem import CrossEntropyMethod
from optexp.algos.cma_es import CMAES
from optexp.algos.npg import NaturalPolicyGradient
from optexp.algos.problem import PolicyGradientProblem, surrogate_loss
from optexp.algos.trpo import TRPO
from optexp.algos.vpg import VanillaPolicyGradient

ALGORITHMS = algorithm_names()

__all__ = [
    "ALGORITHMS",
    "CMAES",
    "REGISTRY",
    "TRPO",
    "Algorithm",
    "CrossEntropyMethod",
    "IterationStats",
    "NaturalPolicyGradient",
    "PolicyGradientCounters",
    "PolicyGradientProblem",
    "PopulationStats",
    "VanillaPolicyGradient",
    "get_algorithm",
    "register",
    "surrogate_loss",
]
