"""The sampled graph: what every surrogate loss is built from.

Both front ends (the explicit :class:`~optexp.scg.graph.Graph` and the tracer) produce a
:class:`Sample`: per stochastic node its value, its log-probability (one number per sample) and the
costs it influences; per cost node its value (one number per sample).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from .baselines import Baseline
from .errors import InvalidValueError, NodeSpecError

if TYPE_CHECKING:
    from .graph import Graph

__all__ = ["Sample", "StochasticRecord", "own_log_prob"]


def own_log_prob(dist: Any, value: Tensor) -> Tensor:
    """``dist.log_prob(value)`` of a value that ``dist`` itself just drew.

    The draw is in the support by construction, so torch's check of it (several ops over the
    sample) is skipped; the distribution's arguments were validated when it was built. Values the
    library did not draw (replays, fixed values, enumerations) go through ``dist.log_prob``.
    """
    if getattr(dist, "_validate_args", False):
        dist._validate_args = False
        try:
            return dist.log_prob(value)
        finally:
            dist._validate_args = True
    return dist.log_prob(value)


@dataclass
class StochasticRecord:
    """One sampled stochastic node.

    Attributes:
        name: node name.
        value: sampled value, shape ``[n, ...]`` (``[...]`` for a node shared by all samples).
        log_prob: ``log p(v | DEPS_v)`` summed over the node's own dimensions, shape ``[n]``
            (``[]`` if shared); ``None`` for a node without likelihood.
        reparam: pathwise node (no score-function term).
        influenced_costs: names of the costs ``c`` with ``v ≺ c`` (they make up ``Q̂_v``).
        baseline: Theorem-2 baseline or ``None``.
        baseline_inputs: values the baseline is a function of (all non-influenced by ``v``),
            copied when ``v`` was sampled.
        baseline_state: the baseline's state when ``v`` was sampled (:meth:`Baseline.state`).
        shared: one draw shared by all ``n`` samples (a traced log-prob of shape ``[]``).
        pooled_costs: the costs among ``influenced_costs`` that mix this node's samples (a
            batch-level cost such as ``x.mean()``, or ``x − x.mean()``): each sample's ``Q̂``
            takes their sum over the batch, as the joint sample's score function requires.
    """

    name: str
    value: Tensor
    log_prob: Tensor | None
    reparam: bool
    influenced_costs: tuple[str, ...]
    baseline: Baseline | None = None
    baseline_inputs: tuple[Tensor, ...] = ()
    baseline_state: Any = None
    shared: bool = False
    pooled_costs: tuple[str, ...] = field(default=(), kw_only=True)

    @property
    def is_score(self) -> bool:
        """Takes a score-function term (has a likelihood and is not pathwise)."""
        return self.log_prob is not None and not self.reparam


@dataclass
class Sample:
    """``n`` joint samples of a stochastic computation graph.

    Attributes:
        n: number of samples (leading dimension).
        stochastic: records of the stochastic nodes, in sampling order.
        cost_values: each cost node's value, shape ``[n]``.
        weights: ``None`` for Monte-Carlo samples (each weighs ``1/n``); for an exact enumeration,
            the probability of each configuration, shape ``[n]``, summing to one.
        graph: the explicit graph this came from (``None`` for traced programs).
        values: every node's value (explicit graphs only).
        batched: which node values carry the leading sample dimension.
        rng_states: torch RNG state before each pathwise node's ``rsample`` (for replays).
        baseline_values: each baseline's ``b`` ``[n]``, fixed by the first ``surrogate()``.
        baselines_done: whether ``baseline_values`` are computed (and the baselines updated).
        versions: ``(what, tensor, version)`` of every recorded value: an in-place write after
            recording is refused by :meth:`check_unchanged`.
    """

    n: int
    stochastic: dict[str, StochasticRecord]
    cost_values: dict[str, Tensor]
    weights: Tensor | None = None
    graph: Graph | None = None
    values: dict[str, Any] = field(default_factory=dict)
    batched: dict[str, bool] = field(default_factory=dict)
    rng_states: dict[str, Tensor] = field(default_factory=dict)
    baseline_values: dict[str, Tensor] = field(default_factory=dict)
    baselines_done: bool = False
    _q_cache: dict[str, Tensor] = field(default_factory=dict, repr=False)
    versions: list[tuple[str, Tensor, int]] = field(default_factory=list, kw_only=True)
    _fresh: dict[str, Tensor] = field(default_factory=dict, repr=False, kw_only=True)

    def check_unchanged(self) -> None:
        """Refuse a sample whose recorded values were written in place after recording.

        The log-probabilities and ``Q̂`` were computed from the values as recorded; a later
        ``c += z`` or ``y.add_(z)`` into one of them would silently make them disagree.
        """
        for what, t, version in self.versions:
            if t._version != version:
                raise NodeSpecError(
                    f"{what} was modified in place after it was recorded (version {version} →"
                    f" {t._version}); compute a new tensor instead (c = c + z, not c += z)"
                )

    @property
    def costs(self) -> Tensor:
        """Per-sample sum of all costs, shape ``[n]``."""
        vals = list(self.cost_values.values())
        total = vals[0]
        for v in vals[1:]:
            total = total + v
        return total

    def q_hat(self, name: str) -> Tensor:
        """``Q̂_v``: sum of the sampled costs influenced by ``v``, detached, shape ``[n]``."""
        q = self._q_cache.get(name)
        if q is None:
            rec = self.stochastic[name]
            costs = [
                self.cost_values[c].detach()
                if c not in rec.pooled_costs
                else self.cost_values[c].detach().sum().expand(self.n)  # a batch-level cost
                for c in rec.influenced_costs
            ]
            if not costs:
                ref = next(iter(self.cost_values.values()))
                q = torch.zeros(self.n, dtype=ref.dtype, device=ref.device)
            else:
                q = costs[0]
                for c in costs[1:]:
                    q = q + c
            self._q_cache[name] = q
        return q

    def check_finite(self, value: Tensor, *also: Sample) -> Tensor:
        """Return ``value`` (a surrogate); if it is not finite, name the cost or node at fault.

        One check of the reduced value replaces a check per node: NaN and ±inf in any cost or
        log-probability propagate into it. ``also``: further samples the value was built from.
        """
        # .item() of the value itself: no copy, and (unlike float()) no requires-grad warning
        if math.isfinite((value if value.dim() == 0 else value.detach().sum()).item()):
            return value
        for smp in (self, *also):
            smp._raise_nonfinite()
        raise InvalidValueError(
            "the surrogate is not finite although every cost and log-probability is (a baseline"
            " or an overflow); check the baselines' values"
        )

    def _raise_nonfinite(self) -> None:
        for k, rec in self.stochastic.items():
            if rec.log_prob is not None and not bool(torch.isfinite(rec.log_prob.detach()).all()):
                raise InvalidValueError(
                    f"node {k!r}: the log-probability of its samples is not finite (NaN or"
                    " invalid distribution arguments, e.g. NaN parameters)"
                )
        for c, v in self.cost_values.items():
            if not bool(torch.isfinite(v.detach()).all()):
                raise InvalidValueError(
                    f"cost {c!r} has a NaN or infinite value; costs must be finite"
                )

    def sample_weights(self) -> Tensor:
        """Weight of each sample in the mean: ``1/n`` or the exact enumeration weights."""
        if self.weights is not None:
            return self.weights.detach()
        ref = next(iter(self.cost_values.values()))
        return torch.full((self.n,), 1.0 / self.n, dtype=ref.dtype, device=ref.device)

    def surrogate(
        self,
        form: str = "logprob",
        *,
        baselines: bool = True,
        fit_baselines: bool = True,
        reduction: str = "mean",
    ) -> Tensor:
        """Surrogate loss whose gradient is an unbiased estimate of ``∇ E[Σ costs]``.

        See :func:`optexp.scg.surrogate.surrogate` for the forms (``"logprob"``, ``"ratio"``,
        ``"dice"``) and options.
        """
        from .surrogate import surrogate  # deferred: surrogate builds on record

        return surrogate(
            self, form=form, baselines=baselines, fit_baselines=fit_baselines, reduction=reduction
        )

    def replay(self) -> Sample:
        """Re-evaluate the graph at the current parameters with the same samples (explicit graphs).

        Score-function nodes keep their sampled values; pathwise nodes reuse their noise.
        """
        from .execute import run_graph  # deferred: execute builds on record

        if self.graph is None:
            raise NodeSpecError("replay() needs a Sample of an explicit Graph; got a traced one")
        fixed = {k: r.value for k, r in self.stochastic.items() if not r.reparam}
        return run_graph(
            self.graph,
            n=self.n,
            seed=None,
            fixed=fixed,
            rng_states=self.rng_states,
            weights=self.weights,
        )
