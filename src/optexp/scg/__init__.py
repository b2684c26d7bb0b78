"""Stochastic computation graphs (thesis ch. 5): unbiased gradient estimators by surrogate losses.

Explicit graphs (Definition 3)::

    from optexp import scg
    g = scg.Graph()
    theta = g.input("theta", torch.tensor(0.3, requires_grad=True))
    x = g.stochastic("x", lambda theta: torch.distributions.Normal(theta, 1.0), theta)
    y = g.deterministic("y", lambda x, theta: x * theta, x, theta)
    g.cost("f", lambda y: (y - 1.0) ** 2, y)
    s = g.sample(n=4096, seed=0)
    s.surrogate().backward()   # theta.grad estimates d/dtheta E[f]

or plain PyTorch inside ``with scg.trace() as t:`` with ``scg.sample`` / ``scg.cost``.
"""

from .backprop import Algorithm4Result, algorithm4
from .baselines import Baseline, BatchAverage, LearnedBaseline, RunningAverage
from .diagnostics import EstimatorStats, estimator_stats, per_sample_gradients
from .errors import (
    BaselineError,
    Condition1Error,
    CycleError,
    DuplicateNodeError,
    InvalidValueError,
    MMBoundError,
    NodeSpecError,
    NonScalarCostError,
    ReparamError,
    SCGError,
    SCGWarning,
    TraceError,
    UnknownParentError,
)
from .exact import enumerate_graph, expectation
from .graph import Graph
from .loaded_dice import loaded_dice, reward_to_go, trajectory
from .nodes import Node, NodeKind, NodeRef
from .record import Sample, StochasticRecord
from .surrogate import importance_surrogate, magic_box, mm_bound, surrogate
from .trace import Tracer, cost, provenance, sample, trace

__all__ = [
    "Algorithm4Result",
    "Baseline",
    "BaselineError",
    "BatchAverage",
    "Condition1Error",
    "CycleError",
    "DuplicateNodeError",
    "EstimatorStats",
    "Graph",
    "InvalidValueError",
    "LearnedBaseline",
    "MMBoundError",
    "Node",
    "NodeKind",
    "NodeRef",
    "NodeSpecError",
    "NonScalarCostError",
    "ReparamError",
    "RunningAverage",
    "SCGError",
    "SCGWarning",
    "Sample",
    "StochasticRecord",
    "TraceError",
    "Tracer",
    "UnknownParentError",
    "algorithm4",
    "cost",
    "enumerate_graph",
    "estimator_stats",
    "expectation",
    "importance_surrogate",
    "loaded_dice",
    "magic_box",
    "mm_bound",
    "per_sample_gradients",
    "provenance",
    "reward_to_go",
    "sample",
    "surrogate",
    "trace",
    "trajectory",
]
