"""Exact expectations of small discrete graphs by enumerating every configuration.

Used to test estimators exactly: the enumeration is a :class:`~optexp.scg.record.Sample` whose
``weights`` are the configuration probabilities, so ``surrogate(enumerate_graph(g))`` has gradient
``Σ_configs p · ∇L = E[∇L]`` — the *expectation* of the estimator, with no Monte-Carlo error.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .execute import run_graph
from .graph import Graph
from .record import Sample

__all__ = ["enumerate_graph", "expectation"]


def enumerate_graph(graph: Graph) -> Sample:
    """All joint configurations of the discrete stochastic nodes, weighted by probability.

    Every stochastic node must be discrete with scalar events (Bernoulli, Categorical, ...);
    inputs must not be batched.
    """
    graph.check_condition1()
    return run_graph(graph, n=None, seed=None, enumerate_=True)


def expectation(graph: Graph) -> Tensor:
    """``E[Σ_c c] = Σ_configs Π_v p(v | DEPS_v) Σ_c c``, differentiable (any order)."""
    s = enumerate_graph(graph)
    log_w = torch.zeros(s.n, dtype=s.costs.dtype)
    for rec in s.stochastic.values():
        assert rec.log_prob is not None
        log_w = log_w + rec.log_prob
    return (log_w.exp() * s.costs).sum()
