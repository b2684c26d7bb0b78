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
sees only its downstream costs ``Q̂_v``, as in the explicit :class:`~optexp.scg.graph.Graph`.

Values that leave torch (``.item()``, numpy) lose their provenance. Use ``dependencies="time"`` for
such programs (e.g. a numpy simulator): a cost then counts as influenced by every node sampled
before it — a superset of the true ancestors, still unbiased (the extra terms are Theorem-2
baselines with zero mean) — which for a trajectory gives the reward-to-go of Eq. (44)-(45).
A cost with no provenance that does not require grad is treated the same way in ``"auto"`` mode.

Batch dimensions act as independent samples: the sample dimension is the (single) dimension of
the per-sample costs; a log-prob of shape ``[n, ...]`` is summed over its trailing dimensions.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any

import torch
from torch import Tensor
from torch.distributions import Distribution

from .baselines import Baseline
from .errors import NodeSpecError, NonScalarCostError, ReparamError, TraceError
from .sample import Sample, StochasticRecord

__all__ = ["Tracer", "cost", "provenance", "sample", "trace"]

_CURRENT: ContextVar[Tracer | None] = ContextVar("optexp_scg_tracer", default=None)
_EMPTY: frozenset[str] = frozenset()


class _Tracked(Tensor):
    """A tensor that remembers which stochastic nodes it was computed from."""

    _scg_prov: frozenset[str]

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        kwargs = kwargs or {}
        prov = _collect(args) | _collect(kwargs)
        with torch._C.DisableTorchFunctionSubclass():
            out = func(*args, **kwargs)
        return _wrap(out, prov) if prov else out


def _collect(obj: Any) -> frozenset[str]:
    if isinstance(obj, _Tracked):
        return getattr(obj, "_scg_prov", _EMPTY)
    if isinstance(obj, list | tuple):
        out: frozenset[str] = _EMPTY
        for o in obj:
            out = out | _collect(o)
        return out
    if isinstance(obj, dict):
        return _collect(list(obj.values()))
    return _EMPTY


def _wrap(obj: Any, prov: frozenset[str]) -> Any:
    if isinstance(obj, Tensor):
        t = obj if isinstance(obj, _Tracked) else obj.as_subclass(_Tracked)
        t._scg_prov = getattr(t, "_scg_prov", _EMPTY) | prov
        return t
    if isinstance(obj, tuple) and not hasattr(obj, "_fields"):
        return tuple(_wrap(o, prov) for o in obj)
    if isinstance(obj, list):
        return [_wrap(o, prov) for o in obj]
    return obj


def _plain(x: Tensor) -> Tensor:
    return x.as_subclass(Tensor) if isinstance(x, _Tracked) else x


def provenance(value: Any) -> frozenset[str]:
    """Names of the stochastic nodes ``value`` was computed from (empty for untracked values)."""
    return _collect(value)


def _dist_provenance(dist: Any, depth: int = 0) -> frozenset[str]:
    if depth > 4:
        return _EMPTY
    out: frozenset[str] = _EMPTY
    for v in vars(dist).values():
        if isinstance(v, Tensor):
            out = out | _collect(v)
        elif isinstance(v, Distribution):
            out = out | _dist_provenance(v, depth + 1)
        elif isinstance(v, list | tuple):
            for o in v:
                out = out | (
                    _dist_provenance(o, depth + 1) if hasattr(o, "__dict__") else _collect(o)
                )
    return out


class Tracer:
    """Records ``sample`` and ``cost`` statements; build with :func:`trace`.

    Attributes:
        dependencies: ``"auto"`` (provenance tracking) or ``"time"`` (every earlier node).
        ancestors: per node (stochastic or cost), the stochastic nodes that influence it.
    """

    def __init__(self, dependencies: str = "auto") -> None:
        if dependencies not in ("auto", "time"):
            raise TraceError(f"dependencies={dependencies!r} is not allowed; use 'auto' or 'time'")
        self.dependencies = dependencies
        self._records: dict[str, StochasticRecord] = {}
        self._costs: dict[str, Tensor] = {}
        self.ancestors: dict[str, frozenset[str]] = {}
        self._sample: Sample | None = None

    # -------------------------------------------------------------- statements
    def _check_name(self, name: str) -> None:
        if not isinstance(name, str) or not name:
            raise TraceError(f"site name {name!r} is not allowed; use a non-empty string")
        if name in self._records or name in self._costs:
            raise TraceError(f"site name {name!r} is already used in this trace; names are unique")

    def sample(
        self,
        name: str,
        dist: Distribution,
        *,
        reparam: bool = False,
        baseline: Baseline | None = None,
        baseline_inputs: tuple[Tensor, ...] = (),
    ) -> Tensor:
        """Draw from ``dist`` and record a stochastic node (score function unless ``reparam``)."""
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
        timed = self.dependencies == "time"
        anc = frozenset(self._records) if timed else _dist_provenance(dist)
        if reparam:
            if not dist.has_rsample:
                raise ReparamError(
                    f"sample({name!r}): reparam=True but {type(dist).__name__} has no rsample; use"
                    " reparam=False or a reparameterizable distribution"
                )
            value = _plain(dist.rsample())
        else:
            value = _plain(dist.sample())
        lp = _plain(dist.log_prob(value))
        self.ancestors[name] = anc
        self._records[name] = StochasticRecord(
            name=name,
            value=value,
            log_prob=lp,
            reparam=reparam,
            influenced_costs=(),
            baseline=baseline,
            baseline_inputs=tuple(_plain(b).detach() for b in baseline_inputs),
        )
        self._sample = None
        if self.dependencies == "time":
            return value
        return _wrap(value, anc | {name})

    def cost(self, name: str, value: Any) -> None:
        """Record a cost node: one scalar per sample (shape ``[n]``) or one shared scalar."""
        self._check_name(name)
        prov = provenance(value)
        if not isinstance(value, Tensor):
            try:
                value = torch.as_tensor(value, dtype=torch.get_default_dtype())
            except (TypeError, ValueError, RuntimeError):
                raise NonScalarCostError(
                    f"cost {name!r} got {type(value).__name__}; a cost must be a real scalar per"
                    " sample"
                ) from None
        if not torch.is_floating_point(value) or value.dim() > 1:
            raise NonScalarCostError(
                f"cost {name!r} has shape {list(value.shape)} and dtype {value.dtype}; a cost must"
                " be a float of shape [n] (one per sample) or [] (sum the other dimensions)"
            )
        if self.dependencies == "time" or (not prov and not value.requires_grad):
            prov = frozenset(self._records)  # conservative: every earlier node
        self.ancestors[name] = prov
        self._costs[name] = _plain(value)
        self._sample = None

    # -------------------------------------------------------------- results
    def influenced(self, v: str) -> set[str]:
        """Recorded nodes (stochastic and cost) that ``v`` influences (``v ≺ w``)."""
        return {w for w, anc in self.ancestors.items() if v in anc}

    def to_sample(self) -> Sample:
        """The recorded program as a :class:`~optexp.scg.sample.Sample`."""
        if self._sample is not None:
            return self._sample
        if not self._costs:
            raise TraceError("the trace recorded no cost; call scg.cost(name, value) inside it")
        sizes = {v.shape[0] for v in self._costs.values() if v.dim() == 1}
        if len(sizes) > 1:
            raise NonScalarCostError(
                f"costs have different sample sizes {sorted(sizes)}; every per-sample cost must"
                " have the same shape [n]"
            )
        n = sizes.pop() if sizes else 1
        costs = {c: (v if v.dim() == 1 else v.expand(n)) for c, v in self._costs.items()}
        records = {}
        for name, rec in self._records.items():
            lp = rec.log_prob
            assert lp is not None
            if lp.dim() > 0:
                if n > 1 and lp.shape[0] != n:
                    raise NodeSpecError(
                        f"sample {name!r}: log_prob has shape {list(lp.shape)}; with costs of"
                        f" shape [{n}] it needs a leading sample dimension of size {n} (or be a"
                        " single shared draw)"
                    )
                lp = lp.reshape(n, -1).sum(1) if n > 1 else lp.sum().reshape(1)
            infl = tuple(c for c in self._costs if name in self.ancestors[c])
            records[name] = StochasticRecord(
                name, rec.value, lp, rec.reparam, infl, rec.baseline, rec.baseline_inputs
            )
        self._sample = Sample(n=n, stochastic=records, cost_values=costs)
        return self._sample

    @property
    def costs(self) -> Tensor:
        """Per-sample sum of the recorded costs, shape ``[n]``."""
        return self.to_sample().costs

    def surrogate(self, form: str = "logprob", **kwargs: Any) -> Tensor:
        """Surrogate loss of the recorded program; see :func:`optexp.scg.surrogate.surrogate`."""
        return self.to_sample().surrogate(form, **kwargs)


@contextmanager
def trace(dependencies: str = "auto") -> Iterator[Tracer]:
    """Record the ``scg.sample`` / ``scg.cost`` statements of the enclosed code in a Tracer."""
    tracer = Tracer(dependencies)
    token = _CURRENT.set(tracer)
    try:
        yield tracer
    finally:
        _CURRENT.reset(token)


def _current(what: str) -> Tracer:
    t = _CURRENT.get()
    if t is None:
        raise TraceError(f"scg.{what}() was called outside `with scg.trace() as t:`")
    return t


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
