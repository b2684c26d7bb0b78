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

from typing import Any, Protocol

import torch
from torch import Tensor, nn

from .errors import BaselineError

__all__ = ["Baseline", "BatchAverage", "LearnedBaseline", "RunningAverage", "make_baseline"]


class _Named(Protocol):
    """A node handle (``NodeRef``): anything with a ``name``."""

    @property
    def name(self) -> str: ...


class Baseline:
    """Interface of a Theorem-2 baseline ``b_v``, a function of ``NONINFLUENCED(v)``.

    The library calls, for one sample of the graph: :meth:`state` when ``v`` is sampled; later,
    once per sample (the first ``surrogate()``), :meth:`predict` for every site, then
    :meth:`update` for every site — so no site's ``b`` can see the current sample's ``Q̂``, even
    when one baseline object serves several sites or ``surrogate()`` is called twice.
    """

    inputs: tuple[str, ...] = ()

    def state(self) -> Any:
        """A snapshot of whatever ``predict`` reads from earlier batches (taken at sampling)."""
        return None

    def predict(
        self,
        inputs: tuple[Tensor, ...],
        q_hat: Tensor,
        *,
        state: Any = None,
        weights: Tensor | None = None,
    ) -> Tensor:
        """Baseline per sample, shape ``[n]``.

        Args:
            inputs: the baseline's input values (copied at sampling time), each ``[n, ...]``.
            q_hat: ``Q̂_v`` of the batch, ``[n]``; may only be used leave-one-out.
            state: what :meth:`state` returned when the node was sampled.
            weights: enumeration weights ``[n]`` (``None`` for Monte-Carlo samples).
        """
        raise NotImplementedError

    def update(self, q_hat: Tensor, *, weights: Tensor | None = None) -> None:
        """Called once per sample and site, after every ``predict``, with ``Q̂_v`` (``[n]``)."""

    def fit_prediction(self, inputs: tuple[Tensor, ...], b: Tensor) -> Tensor | None:
        """``b`` with a gradient into the learned parameters (``None`` if nothing is learned)."""
        return None

    def fit_loss(self, prediction: Tensor, q_hat: Tensor) -> Tensor | None:
        """Per-sample regression loss that fits the baseline (``None`` if nothing is learned)."""
        return None


def _mean(q_hat: Tensor, weights: Tensor | None) -> float:
    return float(q_hat.mean() if weights is None else (weights * q_hat).sum())


class RunningAverage(Baseline):
    """``b = `` decaying average of the batch means of ``Q̂_v`` (from earlier batches only).

    Args:
        decay: weight of the old average; ``b ← decay·b + (1 − decay)·mean(Q̂_v)``.
    """

    def __init__(self, *, decay: float = 0.9) -> None:
        if not 0.0 <= decay < 1.0:
            raise BaselineError(
                f"RunningAverage decay={decay!r} is not allowed; use 0 <= decay < 1"
            )
        self.decay = decay
        self.value: float | None = None

    def state(self) -> float | None:
        return self.value

    def predict(
        self,
        inputs: tuple[Tensor, ...],
        q_hat: Tensor,
        *,
        state: Any = None,
        weights: Tensor | None = None,
    ) -> Tensor:
        return torch.full_like(q_hat, 0.0 if state is None else float(state))

    def update(self, q_hat: Tensor, *, weights: Tensor | None = None) -> None:
        m = _mean(q_hat, weights)
        self.value = m if self.value is None else self.decay * self.value + (1 - self.decay) * m


class BatchAverage(Baseline):
    """Leave-one-out batch mean ``b_i = (Σ_j Q̂_j − Q̂_i)/(n − 1)`` (needs ``n ≥ 2``).

    ``b_i`` is a function of the other samples only, which are independent of sample ``i``
    (Theorem 2). On an exact enumeration (``weights`` given) the other samples' expectation is
    ``E[Q̂_v] = Σ_j w_j Q̂_j``, a constant, which is used instead.
    """

    def predict(
        self,
        inputs: tuple[Tensor, ...],
        q_hat: Tensor,
        *,
        state: Any = None,
        weights: Tensor | None = None,
    ) -> Tensor:
        if weights is not None:
            return torch.full_like(q_hat, _mean(q_hat, weights))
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
        self, module: nn.Module, *inputs: _Named | str, center: bool = True, decay: float = 0.9
    ) -> None:
        if not isinstance(module, nn.Module):
            raise BaselineError(f"LearnedBaseline module {module!r} is not a torch.nn.Module")
        self.module = module
        self.inputs = tuple(i if isinstance(i, str) else i.name for i in inputs)
        self.center = RunningAverage(decay=decay) if center else None
        # names of module parameters that the estimator also uses (found by the first
        # surrogate); the regression's gradient is kept out of them
        self.shared: frozenset[str] | None = None

    def _raw(self, inputs: tuple[Tensor, ...], n: int, *, fit: bool = False) -> Tensor:
        xs = [x.detach() for x in inputs]
        if fit and self.shared:
            frozen = {k: p.detach() for k, p in self.module.named_parameters() if k in self.shared}
            out = torch.func.functional_call(self.module, frozen, tuple(xs), strict=False)
        else:
            out = self.module(*xs)
        if out.dim() == 2 and out.shape[1] == 1:
            out = out[:, 0]
        if list(out.shape) != [n]:
            raise BaselineError(
                f"LearnedBaseline module returned shape {list(out.shape)}; expected [{n}] (one"
                " number per sample)"
            )
        return out

    def state(self) -> float | None:
        return self.center.value if self.center is not None else None

    def predict(
        self,
        inputs: tuple[Tensor, ...],
        q_hat: Tensor,
        *,
        state: Any = None,
        weights: Tensor | None = None,
    ) -> Tensor:
        raw = self._raw(inputs, q_hat.shape[0])
        return raw + (0.0 if state is None else float(state))

    def update(self, q_hat: Tensor, *, weights: Tensor | None = None) -> None:
        if self.center is not None:
            self.center.update(q_hat, weights=weights)

    def fit_prediction(self, inputs: tuple[Tensor, ...], b: Tensor) -> Tensor:
        raw = self._raw(inputs, b.shape[0], fit=True)
        return raw + (b - raw.detach())  # value b, gradient into the module

    def fit_loss(self, prediction: Tensor, q_hat: Tensor) -> Tensor:
        # Regression onto Q̂_v (sec. 5.4): squared error, gradient flows only into the module.
        return (prediction - q_hat.detach()) ** 2


def make_baseline(spec: Any, node: str) -> Baseline | None:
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
