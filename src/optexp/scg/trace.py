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

Provenance is never dropped silently. In ``"auto"`` mode a :class:`TraceError` is raised where a
value computed from a sample would leave torch's tracking:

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

import contextlib
import re
import sys
import warnings
from contextvars import ContextVar
from types import FrameType
from typing import Any

import torch
from torch import Tensor
from torch.distributions import Distribution

from .baselines import Baseline
from .errors import Condition1Error, NodeSpecError, NonScalarCostError, ReparamError, TraceError
from .gradcheck import grad_leaves
from .record import Sample, StochasticRecord

__all__ = ["Tracer", "cost", "provenance", "sample", "trace"]

_CURRENT: ContextVar[Tracer | None] = ContextVar("optexp_scg_tracer", default=None)
_EMPTY: frozenset[str] = frozenset()
# Provenance written in place into the storage of tracked tensors (storage pointer → names), so
# that views taken before the write see it too. Owned by the innermost active "auto" tracer.
_WRITES: dict[int, frozenset[str]] = {}
# Ops on traced values that took a tensor carrying a gradient and returned none (Condition 1),
# recorded by the innermost active "auto" tracer; checked when its sample is built.
_DROPS: list[tuple[str, list[Tensor]]] | None = None

# Torch functions whose result leaves torch (Python numbers, lists, numpy arrays).
_ESCAPES = frozenset(
    {"item", "tolist", "numpy", "__array__", "__float__", "__int__", "__bool__", "__index__",
     "__complex__"}
)  # fmt: skip
# Names that need a closer look in __torch_function__ (besides in-place "*_" and out=).
_SPECIAL = _ESCAPES | {"dim", "size", "__setitem__"}
# Methods ending in "_" that do not write tensor data.
_NOT_WRITES = frozenset({"requires_grad_", "share_memory_", "retain_grad", "record_stream"})
# Frames of torch's dispatch wrappers between a user's call and __torch_function__.
_WRAPPER_MODULES = frozenset({"torch.overrides", "torch._tensor", "torch.utils._device"})
_COPY_WARNING = "To copy construct from a tensor"


class _Tracked(Tensor):
    """A tensor that remembers which stochastic nodes it was computed from."""

    _scg_prov: frozenset[str]

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        prov = _EMPTY
        for a in args:  # _collect, unrolled for the common flat case (speed)
            if isinstance(a, _Tracked):
                prov = prov | _own(a)
            elif isinstance(a, list | tuple | dict):
                prov = prov | _collect(a)
        if kwargs:
            prov = prov | _collect(kwargs)
        else:
            kwargs = {}
        if not prov:
            with torch._C.DisableTorchFunctionSubclass():
                return func(*args, **kwargs)
        name = getattr(func, "__name__", "") or ""
        target = None
        if (
            name in _SPECIAL
            or (name[-1:] == "_" and name[-2:] != "__")
            or "out" in kwargs
            or "inplace" in kwargs
        ):
            target = _check_call(func, name, args, kwargs, prov)
        with torch._C.DisableTorchFunctionSubclass():
            out = func(*args, **kwargs)
        if target is not None:
            _record_write(target, prov)
        if _DROPS is not None and isinstance(out, Tensor) and not out.requires_grad:
            ins = [a for a in args if isinstance(a, Tensor) and a.requires_grad]
            if ins and torch.is_grad_enabled() and not _called_from_torch(2):
                _DROPS.append((name, ins))  # e.g. (x > t): t's gradient stops here
        return _wrap(out, prov)


def _own(t: _Tracked) -> frozenset[str]:
    prov = t.__dict__.get("_scg_prov", _EMPTY)
    if _WRITES:
        extra = _WRITES.get(_storage_key(t))
        if extra is not None:
            prov = prov | extra
    return prov


def _storage_key(t: Tensor) -> int:
    with torch._C.DisableTorchFunctionSubclass():
        return t.untyped_storage().data_ptr()


def _collect(obj: Any) -> frozenset[str]:
    if isinstance(obj, _Tracked):
        return _own(obj)
    if isinstance(obj, list | tuple):
        out: frozenset[str] = _EMPTY
        for o in obj:
            if isinstance(o, Tensor | list | tuple | dict):
                out = out | _collect(o)
        return out
    if isinstance(obj, dict):
        return _collect(list(obj.values()))
    return _EMPTY


def _wrap(obj: Any, prov: frozenset[str]) -> Any:
    if isinstance(obj, Tensor):
        if isinstance(obj, _Tracked):
            old = obj.__dict__.get("_scg_prov")
            obj._scg_prov = prov if old is None or old is prov else old | prov
            return obj
        t = obj.as_subclass(_Tracked)
        t._scg_prov = prov
        return t
    if isinstance(obj, tuple):
        items = [_wrap(o, prov) for o in obj]
        tp = type(obj)
        if tp is tuple:
            return tuple(items)
        if hasattr(obj, "_fields"):  # a namedtuple
            return tp(*items)
        return tp(items)  # torch.return_types (max, sort, topk, ...): keep .values / .indices
    if isinstance(obj, list):
        return [_wrap(o, prov) for o in obj]
    return obj


def _plain(x: Tensor) -> Tensor:
    return x.as_subclass(Tensor) if isinstance(x, _Tracked) else x


def _fname(func: Any) -> str:
    return getattr(func, "__name__", "") or ""


def _write_target(func: Any, args: tuple, kwargs: dict) -> Any:
    """The tensor(s) an in-place function or an ``out=`` argument writes into (else ``None``)."""
    out = kwargs.get("out")
    if out is not None:
        return out
    name = _fname(func)
    if (
        (name.endswith("_") and not name.endswith("__") and name not in _NOT_WRITES)
        or name == "__setitem__"
        or kwargs.get("inplace") is True
    ) and args:
        return args[0]
    return None


def _record_write(target: Any, prov: frozenset[str]) -> None:
    for t in target if isinstance(target, list | tuple) else (target,):
        if isinstance(t, _Tracked):
            t._scg_prov = getattr(t, "_scg_prov", _EMPTY) | prov
            tracer = _CURRENT.get()
            if tracer is not None and tracer.dependencies == "auto" and t.numel() > 0:
                key = _storage_key(t)
                _WRITES[key] = _WRITES.get(key, _EMPTY) | prov


def _called_from_torch(depth: int = 3) -> bool:
    """Whether the torch function being dispatched was called by torch's own Python code.

    ``depth``: frames between this function and the caller of the torch function (3 from
    ``_check_call``: this, _check_call, __torch_function__; 2 from __torch_function__).
    """
    f: Any = sys._getframe(depth)
    while f is not None and f.f_globals.get("__name__") in _WRAPPER_MODULES:
        f = f.f_back
    if f is None:
        return False
    mod = f.f_globals.get("__name__", "")
    return mod == "torch" or mod.startswith("torch.")


def _in_functorch() -> bool:
    f: FrameType | None = sys._getframe(3)
    for _ in range(4):
        if f is None:
            return False
        if "_functorch" in f.f_code.co_filename:
            return True
        f = f.f_back
    return False


def _check_call(func: Any, name: str, args: tuple, kwargs: dict, prov: frozenset[str]) -> Any:
    """Refuse, in an "auto" trace, a call that would drop the provenance ``prov``.

    Returns the tensor(s) the call writes into, if any (their provenance is updated after it).
    """
    target = _write_target(func, args, kwargs)
    tracer = _CURRENT.get()
    if tracer is None or tracer.dependencies != "auto":
        return target
    nodes = sorted(prov)
    if name in _ESCAPES:
        if _called_from_torch():
            return target
        raise TraceError(
            f"Tensor.{name}() on a value computed from samples {nodes} leaves torch and loses"
            " its provenance (a cost built from the result would miss those score terms); keep"
            " the computation in torch ops (torch.where instead of `if`), or use"
            " scg.trace('time')"
        )
    if name in ("dim", "size") and _in_functorch():
        raise TraceError(
            f"torch.func transforms (vmap) unwrap traced tensors: the result would lose the"
            f" provenance of samples {nodes}; apply the function without vmap (torch ops"
            " broadcast over the sample dimension) or use scg.trace('time')"
        )
    if target is None:
        return None
    plain = [
        t
        for t in (target if isinstance(target, list | tuple) else (target,))
        if isinstance(t, Tensor) and not isinstance(t, _Tracked)
    ]
    if plain and not _called_from_torch():
        how = "out=" if "out" in kwargs else f"Tensor.{name}"
        raise TraceError(
            f"in-place write ({how}) of a value computed from samples {nodes} into an untracked"
            " tensor would lose its provenance; compute the result out of place"
            " (torch.where(mask, x, r), r + x, torch.cat) or write into a tensor derived from"
            " a sample"
        )
    return target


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
        self.ancestors: dict[str, frozenset[str]] = {}
        self._sample: Sample | None = None
        self._drops: list[tuple[str, list[Tensor]]] = []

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
        timed = self.dependencies == "time"
        anc = frozenset(self._records) if timed else _dist_provenance(dist)
        if reparam and not dist.has_rsample:
            raise ReparamError(
                f"sample({name!r}): reparam=True but {type(dist).__name__} has no rsample; use"
                " reparam=False or a reparameterizable distribution"
            )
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
        elif reparam:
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
            baseline_inputs=tuple(_plain(b).detach().clone() for b in baseline_inputs),
            baseline_state=baseline.state() if baseline is not None else None,
        )
        self._sample = None
        if timed:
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
        value = _plain(value)
        if not torch.is_floating_point(value) or value.dim() > 1:
            raise NonScalarCostError(
                f"cost {name!r} has shape {list(value.shape)} and dtype {value.dtype}; a cost must"
                " be a float of shape [n] (one per sample) or [] (sum the other dimensions)"
            )
        if self.dependencies == "time":
            prov = frozenset(self._records)  # every earlier node (Eq. 44-45 reward-to-go)
        self.ancestors[name] = prov
        self._costs[name] = value
        self._sample = None

    # -------------------------------------------------------------- results
    def influenced(self, v: str) -> set[str]:
        """Recorded nodes (stochastic and cost) that ``v`` influences (``v ≺ w``)."""
        return {w for w, anc in self.ancestors.items() if v in anc}

    def to_sample(self) -> Sample:
        """The recorded program as a :class:`~optexp.scg.record.Sample`."""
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
        if n < 1:
            bad = next(c for c, v in self._costs.items() if v.dim() == 1)
            raise TraceError(f"cost {bad!r} has shape [0]; a trace needs at least one sample")
        costs = {c: (v if v.dim() == 1 else v.expand(n)) for c, v in self._costs.items()}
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
            )
        self._check_drops(records, costs)
        self._sample = Sample(n=n, stochastic=records, cost_values=costs)
        return self._sample

    def _check_drops(self, records: dict[str, StochasticRecord], costs: dict[str, Tensor]) -> None:
        """Condition 1 for traces: a parameter whose gradient an op dropped must reach an output.

        The outputs are the costs, the log-probabilities of score-function sites and the values
        of pathwise sites. A parameter that reaches one of them through a differentiable path
        passes, as in the explicit graph (see ``gradcheck``).
        """
        if not self._drops:
            return
        outs = [*costs.values()]
        for rec in records.values():
            outs.append(rec.value if rec.reparam else rec.log_prob)  # type: ignore[arg-type]
        reached = grad_leaves([o for o in outs if o.requires_grad])
        for op, ins in self._drops:
            lost = [t for k, t in grad_leaves(ins).items() if k not in reached]
            if lost:
                what = [f"a tensor of shape {list(t.shape)}" for t in lost]
                raise Condition1Error(
                    f"Condition 1 fails in the trace: torch op {op!r} on a sampled value drops"
                    f" the gradient of {what}, which reach no cost or log-probability otherwise"
                    " (a step such as (x > t) on an unblocked path); make the step a sample or"
                    " differentiable"
                )
        self._drops.clear()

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
        global _WRITES, _DROPS
        self._token = _CURRENT.set(self.tracer)
        self._saved, _WRITES = _WRITES, {}
        self._saved_drops = _DROPS
        _DROPS = self.tracer._drops if self.tracer.dependencies == "auto" else None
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
        global _WRITES, _DROPS
        _WRITES = self._saved
        _DROPS = self._saved_drops
        _CURRENT.reset(self._token)
        if self._filtered:
            if _filters_mutated is None:
                self._catch.__exit__(None, None, None)
            else:
                # (already gone if a catch_warnings inside the trace restored the filters)
                with contextlib.suppress(ValueError):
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
