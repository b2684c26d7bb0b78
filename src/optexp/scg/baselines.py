"""Theorem-2 baselines: functions of the nodes a stochastic node does not influence.

Subtracting ``b(NONINFLUENCED(v))`` from ``Q̂_v`` in the score term of node ``v`` keeps the estimator
unbiased (Theorem 2) and, for a good ``b``, reduces its variance (sec. 5.4).

* :class:`RunningAverage`: ``b`` = exponentially decaying average of ``Q̂_v`` over earlier batches.
* :class:`BatchAverage`: leave-one-out mean of ``Q̂_v`` over the other samples of the batch
  (independent of sample ``i``, so unbiased for independent samples).
* :class:`LearnedBaseline`: a module of nodes not influenced by ``v``, fit by regression onto
  ``Q̂_v``; a baseline input that ``v`` influences is refused with :class:`BaselineError`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from .errors import BaselineError

if TYPE_CHECKING:
    from .graph import Graph, NodeRef

__all__ = ["Baseline", "BatchAverage", "LearnedBaseline", "RunningAverage", "make_baseline"]


class Baseline:
    """Interface: ``predict`` gives ``b`` (shape ``[n]``); ``update`` sees the batch's ``Q̂_v``."""

    inputs: tuple[str, ...] = ()

    def predict(self, inputs: tuple[Tensor, ...], q_hat: Tensor) -> Tensor:
        """Baseline per sample, shape ``[n]``. ``q_hat`` may only be used leave-one-out."""
        raise NotImplementedError

    def update(self, q_hat: Tensor) -> None:
        """Called once per surrogate evaluation, after ``predict``, with ``Q̂_v`` (shape ``[n]``)."""

    def fit_loss(self, prediction: Tensor, q_hat: Tensor) -> Tensor | None:
        """Per-sample regression loss that fits the baseline (``None`` if nothing is learned)."""
        return None


class RunningAverage(Baseline):
    """``b = `` decaying average of the batch means of ``Q̂_v`` (from earlier batches only).

    Args:
        decay: weight of the old average; ``b ← decay·b + (1 − decay)·mean(Q̂_v)``.
    """

    def __init__(self, decay: float = 0.9) -> None:
        if not 0.0 <= decay < 1.0:
            raise BaselineError(
                f"RunningAverage decay={decay!r} is not allowed; use 0 <= decay < 1"
            )
        self.decay = decay
        self.value: float | None = None

    def predict(self, inputs: tuple[Tensor, ...], q_hat: Tensor) -> Tensor:
        return torch.full_like(q_hat, 0.0 if self.value is None else self.value)

    def update(self, q_hat: Tensor) -> None:
        m = float(q_hat.mean())
        self.value = m if self.value is None else self.decay * self.value + (1 - self.decay) * m


class BatchAverage(Baseline):
    """Leave-one-out batch mean ``b_i = (Σ_j Q̂_j − Q̂_i)/(n − 1)`` (needs ``n ≥ 2``)."""

    def predict(self, inputs: tuple[Tensor, ...], q_hat: Tensor) -> Tensor:
        n = q_hat.shape[0] if q_hat.dim() else 1
        if n < 2:
            raise BaselineError(f"BatchAverage needs at least 2 samples, got n={n}")
        return (q_hat.sum() - q_hat) / (n - 1)


class LearnedBaseline(Baseline):
    """``b = module(*inputs)`` (plus a running average when ``center=True``), fit onto ``Q̂_v``.

    Args:
        module: maps the input values (each ``[n, ...]``, detached) to ``[n]`` or ``[n, 1]``.
        *inputs: for an explicit graph, the nodes (refs or names) the baseline reads; each must
            be in ``NONINFLUENCED(v)``. For the tracer pass the tensors as ``baseline_inputs``.
        center: add a :class:`RunningAverage` and fit the module to the residual, as NVIL does.
        decay: decay of that running average.
    """

    def __init__(
        self, module: nn.Module, *inputs: NodeRef | str, center: bool = True, decay: float = 0.9
    ) -> None:
        if not isinstance(module, nn.Module):
            raise BaselineError(f"LearnedBaseline module {module!r} is not a torch.nn.Module")
        self.module = module
        self.inputs = tuple(i if isinstance(i, str) else i.name for i in inputs)
        self.center = RunningAverage(decay) if center else None

    def _raw(self, inputs: tuple[Tensor, ...], q_hat: Tensor) -> Tensor:
        out = self.module(*[x.detach() for x in inputs])
        if out.dim() == 2 and out.shape[1] == 1:
            out = out[:, 0]
        if out.shape != q_hat.shape:
            raise BaselineError(
                f"LearnedBaseline module returned shape {list(out.shape)}; expected"
                f" {list(q_hat.shape)} (one number per sample)"
            )
        return out

    def predict(self, inputs: tuple[Tensor, ...], q_hat: Tensor) -> Tensor:
        raw = self._raw(inputs, q_hat)
        offset = self.center.predict(inputs, q_hat) if self.center is not None else 0.0
        return raw + offset

    def update(self, q_hat: Tensor) -> None:
        if self.center is not None:
            self.center.update(q_hat)

    def fit_loss(self, prediction: Tensor, q_hat: Tensor) -> Tensor:
        # Regression onto Q̂_v (sec. 5.4): squared error, gradient flows only into the module.
        return (prediction - q_hat.detach()) ** 2


def make_baseline(spec: Any, node: str, graph: Graph | None) -> Baseline | None:
    """Turn ``None`` / ``"running"`` / ``"loo"`` / a :class:`Baseline` into a baseline object."""
    if spec is None:
        return None
    if isinstance(spec, str):
        if spec == "running":
            return RunningAverage()
        if spec == "loo":
            return BatchAverage()
        raise BaselineError(
            f"node {node!r}: baseline {spec!r} is not known; use None, 'running', 'loo' or a"
            " Baseline such as LearnedBaseline(module, *inputs)"
        )
    if isinstance(spec, Baseline):
        return spec
    raise BaselineError(
        f"node {node!r}: baseline {spec!r} is not a Baseline; use None, 'running', 'loo' or a"
        " Baseline instance"
    )


def check_baseline_inputs(graph: Graph, node: str, baseline: Baseline) -> None:
    """Refuse baseline inputs influenced by ``node`` (Theorem 2 needs ``b(NONINFLUENCED(v))``)."""
    allowed = graph.noninfluenced(node)
    for name in baseline.inputs:
        graph.node(name)
        if name == node or name not in allowed:
            raise BaselineError(
                f"baseline of {node!r} reads {name!r}, which {node!r} influences (or is);"
                f" Theorem 2 allows only NONINFLUENCED({node}) = {sorted(allowed)}"
            )
