"""Tracing front end: write the model as plain PyTorch with ``sample`` and ``cost`` statements.

::

    with scg.trace() as t:
        x = scg.sample("x", torch.distributions.Normal(theta.expand(1000), 1.0))
        scg.cost("f", (x * theta - 1.0) ** 2)
    t.surrogate().backward()

Dependencies are found automatically (``dependencies="auto"``): every value returned by
:func:`sample` carries a *provenance* — the set of stochastic nodes it was computed from — which
every torch operation propagates (a ``torch.Tensor`` subclass with ``__torch_function__``). A cost's
provenance is exactly the set of stochastic nodes that influence it (``v ≺ c``), so each score term
sees only its downstream costs ``Q̂_v``, as in the explicit :class:`~optexp.scg.graph.Graph`. A cost
with no provenance (a constant, a function of data or parameters only) is influenced by no node.

No gradient is lost silently (:mod:`optexp.scg.tracked`): every recorded cost and every
distribution given to :func:`sample` is checked for ops that cut or zeroed part of its gradient
(``.detach()``, ``x > t``, ``round``, ``torch.no_grad()``, ``dist.sample()`` outside
:func:`sample`, a NaN masked by ``torch.where``), parameters' round trips (``t.item()``) raise,
and a score-function site whose support moves with θ is refused. A cost that mixes the samples of
a batch (``x.mean()``, ``x − x.mean()``) is a cost of the whole batch: its sites' score terms get
its sum over the batch. Recorded values written in place afterwards are refused.

Provenance is never dropped silently either. In ``"auto"`` mode a :class:`TraceError` is raised
where a value computed from a sample would leave torch's tracking:

* in-place writes of such a value into an untracked tensor (``r[mask] = x``, ``r.copy_(x)``,
  ``r.add_(x)``, ``r += x``, ``out=r``, ``inplace=True``); writes into a tracked tensor add the
  provenance to it and to every view of its storage;
* conversions to Python or numpy (``.item()``, ``float()``, ``bool()`` — i.e. ``if x > 0:`` —,
  ``.tolist()``, ``.numpy()``, ``np.asarray``) and ``torch.tensor(t)`` copies of tensors;
* ``torch.func.vmap`` over traced values.

Not detected (no callback into Python exists): ``torch.func.grad`` / ``jacrev`` / ``jvp`` on traced
values, the legacy constructor ``torch.Tensor(x)``, and sizes that depend on sampled values used
as numbers (``len(x.nonzero())``).

Calls made by torch's own Python code (e.g. a distribution validating its arguments) are allowed.
Programs that must leave torch (a numpy simulator) use ``dependencies="time"``: a cost then counts
as influenced by every node sampled before it — a superset of the true ancestors, still unbiased
(the extra terms are Theorem-2 baselines with zero mean) — which for a trajectory gives the
reward-to-go of Eq. (44)-(45).

Batch dimensions act as independent samples: the sample dimension is the (single) dimension of
the per-sample costs; a log-prob of shape ``[n, ...]`` is summed over its trailing dimensions, and
a log-prob of shape ``[]`` is one draw shared by all samples.

``trace(replay=old_sample)`` re-runs a program at new parameters with the samples of ``old``:
each ``scg.sample`` returns the old value and records its log-probability under the new
distribution (for :func:`~optexp.scg.surrogate.mm_bound` and
:func:`~optexp.scg.surrogate.importance_surrogate`).
"""

from __future__ import annotations

import re
import warnings
import weakref
from typing import Any

import torch
from torch import Tensor
from torch.distributions import Distribution

from .baselines import Baseline
from .errors import (
    NodeSpecError,
    NonScalarCostError,
    ReparamError,
    SCGWarning,
    TraceError,
)
from .gradcheck import check_support, reaches
from .params import install, release
from .record import Sample, StochasticRecord, own_log_prob
from .tracked import (
    CURRENT,
    TraceState,
    Tracked,
    _wrap_new,
    check_sink,
    collect,
    plain,
    provenance,
)

__all__ = ["Tracer", "cost", "provenance", "sample", "trace"]

_EMPTY: frozenset[str] = frozenset()
_COPY_WARNING = "To copy construct from a tensor"


_PLAIN = frozenset({bool, int, float, str, type(None), torch.Size})


def _dist_tensors(dist: Any, depth: int = 0) -> list[Tensor]:
    """The tensors a distribution was built from (its parameters), nested ones included."""
    if depth > 4:
        return []
    out: list[Tensor] = []
    for v in vars(dist).values():
        if type(v) in _PLAIN:  # shapes, flags, sizes (most attributes)
            continue
        if isinstance(v, Tensor):
            out.append(v)
        elif isinstance(v, Distribution):
            out += _dist_tensors(v, depth + 1)
        elif isinstance(v, (list, tuple)) and not isinstance(v, torch.Size):
            for o in v:
                if isinstance(o, Tensor):
                    out.append(o)
                elif hasattr(o, "__dict__"):
                    out += _dist_tensors(o, depth + 1)
    return out


class Tracer:
    """Records ``sample`` and ``cost`` statements; build with :func:`trace`.

    Attributes:
        dependencies: ``"auto"`` (provenance tracking) or ``"time"`` (every earlier node).
        ancestors: per node (stochastic or cost), the stochastic nodes that influence it.
        replay: a sample whose values every ``sample`` statement returns (``None``: draw).
    """

    def __init__(self, dependencies: str = "auto", *, replay: Sample | None = None) -> None:
        if dependencies not in ("auto", "time"):
            raise TraceError(f"dependencies={dependencies!r} is not allowed; use 'auto' or 'time'")
        if replay is not None and not isinstance(replay, Sample):
            raise TraceError(f"replay={replay!r} is not allowed; pass the Sample of a trace")
        self.dependencies = dependencies
        self.replay = replay
        self._records: dict[str, StochasticRecord] = {}
        self._costs: dict[str, Tensor] = {}
        self._pools: dict[str, frozenset[tuple[str, str]]] = {}  # per cost: (site, op) pairs
        self._sink_roots: list[Tensor] = []  # distribution parameters (time mode's reach check)
        self._versions: list[tuple[str, Tensor, int]] = []
        self.ancestors: dict[str, frozenset[str]] = {}
        self._sample: Sample | None = None
        self.state = TraceState(auto=dependencies == "auto", owner=weakref.ref(self))

    # -------------------------------------------------------------- statements
    def _check_name(self, name: str) -> None:
        if not isinstance(name, str) or not name:
            raise TraceError(f"site name {name!r} is not allowed; use a non-empty string")
        if name in self._records or name in self._costs:
            raise TraceError(f"site name {name!r} is already used in this trace; names are unique")

    def _record(self, what: str, t: Tensor) -> None:
        """Protect a recorded tensor: in-place writes raise (auto) or are found at the end."""
        self._versions.append((what, t, t._version))
        if self.state.auto:
            self.state.pending.append((what, t))

    def sample(
        self,
        name: str,
        dist: Distribution,
        *,
        reparam: bool = False,
        baseline: Baseline | None = None,
        baseline_inputs: tuple[Tensor, ...] = (),
    ) -> Tensor:
        """Draw from ``dist`` and record a stochastic node (score function unless ``reparam``).

        ``baseline_inputs`` are copied now, so later in-place writes cannot reach the baseline
        (Theorem 2 needs ``b`` fixed by what is known when ``name`` is sampled).
        """
        self._check_name(name)
        if not isinstance(dist, Distribution):
            raise TraceError(
                f"sample({name!r}, ...) got {type(dist).__name__}; pass a"
                " torch.distributions.Distribution"
            )
        if baseline is not None and not isinstance(baseline, Baseline):
            raise TraceError(
                f"sample({name!r}): baseline {baseline!r} is not allowed here; pass a Baseline"
                " instance created once outside the loop (e.g. scg.RunningAverage())"
            )
        if baseline is not None and reparam:
            raise NodeSpecError(
                f"sample({name!r}): a baseline is only used by score-function nodes"
            )
        if reparam and not dist.has_rsample:
            raise ReparamError(
                f"sample({name!r}): reparam=True but {type(dist).__name__} has no rsample; use"
                " reparam=False or a reparameterizable distribution"
            )
        if not reparam:
            check_support(f"sample {name!r}", dist)
        timed = self.dependencies == "time"
        st = self.state
        params = _dist_tensors(dist)
        if any(isinstance(p, Tracked) for p in params):
            anc, _, pool = collect(params, st)
            check_sink(f"the distribution of sample {name!r}", params)
        else:  # parameters and data only: no provenance, no hazard
            anc, pool = _EMPTY, _EMPTY
        if timed:
            anc = frozenset(self._records)
            self._sink_roots += [p for p in params if p.requires_grad]
        st.suspended = True  # the library's own ops: detect nothing
        try:
            value, lp, copies = self._draw(name, dist, reparam, baseline_inputs)
        finally:
            st.suspended = False
        self.ancestors[name] = anc
        self._records[name] = StochasticRecord(
            name=name,
            value=value,
            log_prob=lp,
            reparam=reparam,
            influenced_costs=(),
            baseline=baseline,
            baseline_inputs=copies,
            baseline_state=baseline.state() if baseline is not None else None,
        )
        self._record(f"sample {name!r}", value)
        if lp.dim() > 0:
            st.per_sample.add(name)
            if st.n is None:
                st.n = lp.shape[0]
        self._sample = None
        if timed:
            return value
        return _wrap_new(value, anc | {name}, (), pool)

    def _draw(
        self, name: str, dist: Distribution, reparam: bool, baseline_inputs: tuple[Tensor, ...]
    ) -> tuple[Tensor, Tensor, tuple[Tensor, ...]]:
        """The value (drawn, rsampled or replayed), its log-probability, the baseline copies."""
        if self.replay is not None:
            old = self.replay.stochastic.get(name)
            if old is None:
                raise TraceError(
                    f"sample({name!r}): the replayed sample has no site {name!r}; it has"
                    f" {sorted(self.replay.stochastic)}"
                )
            if reparam or old.reparam:
                raise TraceError(
                    f"sample({name!r}): replay does not support pathwise (reparam=True) sites"
                )
            value = old.value
            lp = plain(dist.log_prob(value))  # a replayed value: torch checks its support
        else:
            value = plain(dist.rsample() if reparam else type(dist).sample(dist))
            lp = plain(own_log_prob(dist, value))
        return value, lp, tuple(plain(b).detach().clone() for b in baseline_inputs)

    def cost(self, name: str, value: Any) -> None:
        """Record a cost node: one scalar per sample (shape ``[n]``) or one shared scalar."""
        self._check_name(name)
        prov, _, pool = collect(value, self.state)
        if isinstance(value, Tracked) and value.__dict__.get("_scg_haz"):
            check_sink(f"cost {name!r}", [value])
        if not isinstance(value, Tensor):
            try:
                value = torch.as_tensor(value, dtype=torch.get_default_dtype())
            except (TypeError, ValueError, RuntimeError):
                raise NonScalarCostError(
                    f"cost {name!r} got {type(value).__name__}; a cost must be a real scalar per"
                    " sample"
                ) from None
        value = plain(value)
        if not torch.is_floating_point(value) or value.dim() > 1:
            raise NonScalarCostError(
                f"cost {name!r} has shape {list(value.shape)} and dtype {value.dtype}; a cost must"
                " be a float of shape [n] (one per sample) or [] (sum the other dimensions)"
            )
        if self.dependencies == "time":
            prov = frozenset(self._records)  # every earlier node (Eq. 44-45 reward-to-go)
            pool = frozenset()
        self.ancestors[name] = prov
        self._costs[name] = value
        self._pools[name] = pool
        self._record(f"cost {name!r}", value)
        self._sample = None

    # -------------------------------------------------------------- results
    def influenced(self, v: str) -> set[str]:
        """Recorded nodes (stochastic and cost) that ``v`` influences (``v ≺ w``)."""
        return {w for w, anc in self.ancestors.items() if v in anc}

    def to_sample(self) -> Sample:
        """The recorded program as a :class:`~optexp.scg.record.Sample`."""
        if self._sample is not None:
            self._sample.check_unchanged()
            return self._sample
        token = CURRENT.set(None)  # the library's own ops: no trace checks
        try:
            return self._build()
        finally:
            CURRENT.reset(token)

    def _build(self) -> Sample:
        if not self._costs:
            raise TraceError("the trace recorded no cost; call scg.cost(name, value) inside it")
        sizes = {v.shape[0] for v in self._costs.values() if v.dim() == 1}
        if len(sizes) > 1:
            raise NonScalarCostError(
                f"costs have different sample sizes {sorted(sizes)}; every per-sample cost must"
                " have the same shape [n]"
            )
        n = sizes.pop() if sizes else 1
        if n < 1:
            bad = next(c for c, v in self._costs.items() if v.dim() == 1)
            raise TraceError(f"cost {bad!r} has shape [0]; a trace needs at least one sample")
        costs = {c: (v if v.dim() == 1 else v.expand(n)) for c, v in self._costs.items()}
        pooled = self._pooled(n)
        records = {}
        for name, rec in self._records.items():
            lp = rec.log_prob
            assert lp is not None
            shared = lp.dim() == 0
            if not shared:
                if n > 1 and lp.shape[0] != n:
                    raise NodeSpecError(
                        f"sample {name!r}: log_prob has shape {list(lp.shape)}; with costs of"
                        f" shape [{n}] it needs a leading sample dimension of size {n} (or be a"
                        " single shared draw)"
                    )
                if lp.dim() > 1 or n == 1:
                    lp = lp.reshape(n, -1).sum(1) if n > 1 else lp.sum().reshape(1)
            infl = tuple(c for c in self._costs if name in self.ancestors[c])
            records[name] = StochasticRecord(
                name,
                rec.value,
                lp,
                rec.reparam,
                infl,
                rec.baseline,
                rec.baseline_inputs,
                baseline_state=rec.baseline_state,
                shared=shared,
                pooled_costs=tuple(c for c in infl if name in pooled.get(c, ())),
            )
        if self.dependencies == "time":
            self._check_pathwise_reach(records, costs)
        self._sample = Sample(
            n=n, stochastic=records, cost_values=costs, versions=list(self._versions)
        )
        self._sample.check_unchanged()
        return self._sample

    def _pooled(self, n: int) -> dict[str, set[str]]:
        """Per cost, the per-sample sites whose samples it mixes (its score terms get the sum).

        A ``[]`` cost of per-sample draws (``x.mean()``) is a cost of the whole batch: each of
        its sites is pooled. A ``[n]`` cost that mixes samples (``x − x.mean()``) is too, with a
        warning (unbiased, but each sample's score term then carries the batch's whole cost).
        """
        out: dict[str, set[str]] = {}
        per_sample = self.state.per_sample
        for c, v in self._costs.items():
            sites = {s for s in self.ancestors[c] if s in per_sample}
            if not sites:
                continue
            if v.dim() == 0:
                out[c] = sites
                continue
            marks = {s: op for s, op in self._pools.get(c, ()) if s in sites}
            if marks:
                out[c] = set(marks)
                ops = sorted(set(marks.values()))
                warnings.warn(
                    f"cost {c!r} mixes the samples of {sorted(marks)} (op {ops[0]!r}): it is"
                    " treated as a cost of the whole batch, whose sum multiplies each of their"
                    " samples' score terms; unbiased, but with the variance of a batch of one",
                    SCGWarning,
                    stacklevel=4,
                )
        return out

    def _check_pathwise_reach(
        self, records: dict[str, StochasticRecord], costs: dict[str, Tensor]
    ) -> None:
        """Time mode: a pathwise value carrying a gradient must reach a cost or distribution.

        In ``"time"`` mode values are not tracked, so a pathwise draw that left torch (numpy)
        is found here: its gradient reaches no output, and the estimate would silently miss it.
        """
        pathwise = [(k, r.value) for k, r in records.items() if r.reparam and r.value.requires_grad]
        if not pathwise:
            return
        roots = [v for v in costs.values() if v.requires_grad] + self._sink_roots
        for r in records.values():
            if r.is_score and r.log_prob is not None and r.log_prob.requires_grad:
                roots.append(r.log_prob)
        values = [v for _, v in pathwise]
        hit = [False] * len(values)
        for root in roots:
            hit = [h or r for h, r in zip(hit, reaches(root, values), strict=True)]
        lost = [k for (k, _), h in zip(pathwise, hit, strict=True) if not h]
        if lost:
            raise TraceError(
                f"pathwise samples {lost} reach no cost or distribution differentiably (a numpy"
                " round trip, .detach(), round, or a comparison in scg.trace('time')): the"
                " pathwise gradient through them would be lost; keep them in differentiable"
                " torch ops, or sample them without reparam=True"
            )

    @property
    def costs(self) -> Tensor:
        """Per-sample sum of the recorded costs, shape ``[n]``."""
        return self.to_sample().costs

    def surrogate(self, form: str = "logprob", **kwargs: Any) -> Tensor:
        """Surrogate loss of the recorded program; see :func:`optexp.scg.surrogate.surrogate`."""
        return self.to_sample().surrogate(form, **kwargs)


# torch.tensor(t) copies t's data without calling back into Python: the only signal is torch's own
# warning, which an "auto" trace turns into an error (a filter entry added and removed around it;
# cheaper than warnings.catch_warnings, which copies every filter on each trace).
_COPY_FILTER = ("error", re.compile(_COPY_WARNING, re.I), UserWarning, None, 0)
_filters_mutated = getattr(warnings, "_filters_mutated", None)


class _TraceContext:
    """The context manager returned by :func:`trace`."""

    def __init__(self, dependencies: str, replay: Sample | None) -> None:
        self.tracer = Tracer(dependencies, replay=replay)

    def __enter__(self) -> Tracer:
        install()
        self._token = CURRENT.set(self.tracer.state)
        self._filtered = self.tracer.dependencies == "auto"
        if self._filtered:
            if _filters_mutated is None:  # no private hook: the public (slower) way
                self._catch = warnings.catch_warnings()
                self._catch.__enter__()
                warnings.filterwarnings("error", message=_COPY_WARNING, category=UserWarning)
            else:
                warnings.filters.insert(0, _COPY_FILTER)  # type: ignore[attr-defined]
                _filters_mutated()
        return self.tracer

    def __exit__(self, tp: Any, exc: Any, tb: Any) -> None:
        CURRENT.reset(self._token)
        st = self.tracer.state
        if st.patched:
            release(st)
        if self._filtered:
            if _filters_mutated is None:
                self._catch.__exit__(None, None, None)
            else:
                # (already gone if a catch_warnings inside the trace restored the filters)
                if _COPY_FILTER in warnings.filters:
                    warnings.filters.remove(_COPY_FILTER)  # type: ignore[attr-defined]
                _filters_mutated()
        if isinstance(exc, UserWarning) and _COPY_WARNING in str(exc):
            raise TraceError(
                "torch.tensor(t) or r.new_tensor(t) inside scg.trace() copies t without its"
                " provenance; use t.clone().detach() or torch.as_tensor(t), which keep it"
            ) from None


def trace(dependencies: str = "auto", *, replay: Sample | None = None) -> _TraceContext:
    """Record the ``scg.sample`` / ``scg.cost`` statements of the enclosed code in a Tracer.

    Use as ``with scg.trace() as t:``.

    Args:
        dependencies: ``"auto"`` (provenance tracking; leaving torch raises) or ``"time"``.
        replay: re-run with the values of this sample (see the module docstring).
    """
    return _TraceContext(dependencies, replay)


def _current(what: str) -> Tracer:
    st = CURRENT.get()
    tracer = None if st is None or st.owner is None else st.owner()
    if tracer is None:
        raise TraceError(f"scg.{what}() was called outside `with scg.trace() as t:`")
    return tracer


def sample(
    name: str,
    dist: Distribution,
    *,
    reparam: bool = False,
    baseline: Baseline | None = None,
    baseline_inputs: tuple[Tensor, ...] = (),
) -> Tensor:
    """Sample statement of the active trace (see :meth:`Tracer.sample`)."""
    return _current("sample").sample(
        name, dist, reparam=reparam, baseline=baseline, baseline_inputs=baseline_inputs
    )


def cost(name: str, value: Any) -> None:
    """Cost statement of the active trace (see :meth:`Tracer.cost`)."""
    _current("cost").cost(name, value)
