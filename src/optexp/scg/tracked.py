"""Provenance of traced values: which samples a value comes from, and what its gradient lost.

Every value that :func:`optexp.scg.sample` returns is a :class:`Tracked` tensor; every torch op
on it (``__torch_function__``) gives a ``Tracked`` result that carries

* ``prov``: the stochastic sites the value was computed from (``v ≺ value``), so that a cost's
  score terms are those of its ancestors (Corollary 1);
* ``pool``: the per-sample sites whose samples it mixes (``x.mean()``, ``x − x.mean()``,
  :mod:`optexp.scg.mixing`), so that such a cost is treated as a cost of the whole batch;
* ``haz``: *hazards*, each an op that lost part of the value's gradient:

  - ``step``: an op on a sampled value that took a tensor carrying a gradient and returned one
    that carries none (``x > t``, ``argmax``, an integer cast) or a structurally zero one
    (``round``, ``floor``, ``ceil``, ``trunc``, ``sign``): the pathwise derivative through it is
    0 while ``d/dθ E[·]`` is not. Harmless if the tensor still reaches the sink differentiably
    (``torch.where(x > 0, x, 0)``, a ReLU mask): a discontinuous step cannot be told from a
    continuous piecewise function by the ops.
  - ``detached``: a gradient cut outright — ``.detach()``, an op under ``torch.no_grad()``, or
    ``Distribution.sample()`` of a distribution whose parameters require grad outside
    ``scg.sample``. Always wrong in a cost or a distribution.
  - ``nan``: a NaN in a value that carries a gradient, hidden by an op that selects around it
    (``torch.where(x > 0, sqrt(x), 0)``, ``masked_fill``, indexing, ``nan_to_num``, ``clamp``):
    the value is finite, its gradient NaN. A NaN that is not hidden reaches the cost, whose
    finiteness check names it.

A *sink* — a recorded cost, or the parameters of a distribution given to ``scg.sample`` — is
checked by :func:`check_sink`: a ``detached`` or ``nan`` hazard raises; a ``step`` hazard raises
unless its tensors still reach the sink through autograd. Values that leave torch are refused
where they leave (:func:`check_escape`), as are in-place writes that would lose provenance or
change a recorded sample or cost.

Parameters (plain tensors) are not dispatched to ``__torch_function__``; while a trace is active
the wrappers of :mod:`optexp.scg.params` catch the few ways a parameter's value leaves autograd
(``Tensor.detach``, ``.item()``, ``.tolist()``, ``.numpy()``, ``float()``, ``int()`` of a tensor
that requires grad, and ``Distribution.sample()`` of a distribution with such parameters).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

import torch
from torch import Tensor
from torch.distributions import Distribution

from .errors import Condition1Error, InvalidValueError, TraceError
from .gradcheck import ZERO_GRAD_FNS, drops_gradient, reaches
from .mixing import NAMED_OPS, mixes_samples

__all__ = [
    "Hazard",
    "TraceState",
    "Tracked",
    "check_sink",
    "collect",
    "provenance",
    "wrap",
]

_EMPTY: frozenset = frozenset()
_NO_KWARGS: dict = {}  # never written: ops receive it as **kwargs (a copy)


@dataclass(eq=False, frozen=True, kw_only=True)
class Hazard:
    """An op that lost (part of) a value's gradient; see the module docstring.

    Attributes:
        kind: ``"step"``, ``"detached"`` or ``"nan"``.
        op: the op, e.g. ``"gt"``, ``"Tensor.detach"``, ``"Normal.sample()"``.
        targets: for ``step``, the tensors whose gradient the op dropped; they must still reach
            the sink through autograd.
        sites: the sampled sites the op's inputs came from (for the message).
    """

    kind: str
    op: str
    targets: tuple[Tensor, ...] = ()
    sites: frozenset[str] = _EMPTY

    def describe(self) -> str:
        src = f"a value computed from samples {sorted(self.sites)}" if self.sites else None
        if src is None:
            shapes = [list(t.shape) for t in self.targets]
            src = f"a tensor of shape {shapes[0]} that requires grad" if shapes else "a tensor"
        return f"op {self.op!r} on {src}"


@dataclass(kw_only=True)
class TraceState:
    """What ``__torch_function__`` needs of the active tracer (one per ``scg.trace()``).

    Attributes:
        auto: provenance mode (``dependencies="auto"``); ``False`` for ``"time"``.
        n: the number of samples (leading size of the first per-sample site's log-prob).
        per_sample: sites with an independent draw per sample.
        recorded: storage pointers of recorded sample values and costs → their description
            (filled from ``pending`` when an in-place write is first checked: most traces have
            none, and a storage pointer costs a Python object per tensor).
        pending: ``(description, tensor)`` of recorded values not yet in ``recorded``.
        writes: provenance written in place into tracked storage (pointer → sites), so views
            taken before the write see it too.
        suspended: inside the library's own calls (sampling, log-probs): detect nothing.
        owner: a weak reference to the :class:`~optexp.scg.trace.Tracer` this state belongs to
            (weak: the tracer holds its state, and a cycle would keep every trace's values and
            autograd graph alive until the garbage collector runs).
    """

    auto: bool
    n: int | None = None
    per_sample: set[str] = field(default_factory=set)
    recorded: dict[int, str] = field(default_factory=dict)
    pending: list[tuple[str, Tensor]] = field(default_factory=list)
    writes: dict[int, frozenset[str]] = field(default_factory=dict)
    suspended: bool = False
    owner: Any = None
    patched: list[Distribution] = field(default_factory=list)

    def recorded_as(self, t: Tensor) -> str | None:
        """The description of the recorded value whose storage ``t`` shares, if any."""
        if self.pending:
            for what, x in self.pending:
                if x.numel() > 0:
                    self.recorded[_storage_key(x)] = what
            self.pending.clear()
        return self.recorded.get(_storage_key(t)) if self.recorded else None


CURRENT: ContextVar[TraceState | None] = ContextVar("optexp_scg_trace_state", default=None)

# Torch functions whose result leaves torch (Python numbers, lists, numpy arrays).
ESCAPES = frozenset(
    {"item", "tolist", "numpy", "__array__", "__float__", "__int__", "__bool__", "__index__",
     "__complex__"}
)  # fmt: skip
_SPECIAL = ESCAPES | {"dim", "size", "__setitem__", "__deepcopy__"}
_NOT_WRITES = frozenset({"requires_grad_", "share_memory_", "retain_grad", "record_stream"})
_WRAPPER_MODULES = frozenset({"torch.overrides", "torch._tensor", "torch.utils._device"})
_OWN_MODULES = frozenset({"optexp.scg.tracked", "optexp.scg.params"})


def _storage_key(t: Tensor) -> int:
    with torch._C.DisableTorchFunctionSubclass():
        return t.untyped_storage().data_ptr()


def _merge(a: tuple, b: tuple) -> tuple:
    if not a:
        return b
    return a + tuple(h for h in b if h not in a)


class Tracked(Tensor):
    """A tensor that carries its provenance, pooling marks and hazards (module docstring)."""

    _scg_prov: frozenset[str]
    _scg_haz: tuple[Hazard, ...]
    _scg_pool: frozenset[tuple[str, str]]

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        prov: frozenset[str] = _EMPTY
        haz: tuple = ()
        pool: frozenset = _EMPTY
        st = CURRENT.get()
        writes = st.writes if st is not None else None
        for a in args:  # collect(), unrolled for the common flat case (speed)
            if isinstance(a, Tracked):
                d = a.__dict__
                p = d.get("_scg_prov", _EMPTY)
                if writes:
                    p = p | writes.get(_storage_key(a), _EMPTY)
                if p is not prov:
                    prov = p if not prov else prov | p
                h = d.get("_scg_haz")
                if h:
                    haz = _merge(haz, h)
                q = d.get("_scg_pool")
                if q:
                    pool = pool | q
            elif isinstance(a, (list, tuple, dict)):
                p, h, q = collect(a, st)
                prov, haz, pool = prov | p, _merge(haz, h), pool | q
        if kwargs:
            p, h, q = collect(kwargs, st)
            prov, haz, pool = prov | p, _merge(haz, h), pool | q
        else:
            kwargs = _NO_KWARGS
        if not prov and not haz:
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
            if name == "__deepcopy__":  # a copy is the same value: clone keeps grad and marks
                with torch._C.DisableTorchFunctionSubclass():
                    out = args[0].clone()
                return _wrap_new(out, prov, haz, pool)
            target = _check_call(func, name, args, kwargs, prov, haz, st)
        step = None
        with torch._C.DisableTorchFunctionSubclass():
            out = func(*args, **kwargs)
            if target is not None:
                _record_write(target, prov, st)
            if st is not None and not st.suspended:
                single = type(out) is Tensor
                if (
                    not single
                    or not out.requires_grad
                    or name in _SELECTS
                    or type(out.grad_fn) in ZERO_GRAD_FNS
                ):  # (else: the result carries the gradient, nothing new to record)
                    haz, step = _new_hazards(name, args, out, prov, haz)
                n = st.n
                if (
                    n is not None
                    and not st.per_sample.isdisjoint(prov)
                    and not (  # mixes_samples' first fast path, inlined: elementwise, rows kept
                        single
                        and kwargs is _NO_KWARGS
                        and name not in NAMED_OPS
                        and out.dim() > 0
                        and out.shape[0] == n
                    )
                    and mixes_samples(name, args, kwargs, out, n, _per_sample_fn(st))
                ):
                    pool = pool | {(s, name) for s in prov if s in st.per_sample}
            if type(out) is Tensor and step is None:  # wrap(), inlined for one plain result
                out = out.as_subclass(Tracked)
                out._scg_prov = prov
                if haz:
                    out._scg_haz = haz
                if pool:
                    out._scg_pool = pool
                return out
            return wrap(out, prov, haz, pool, step)


def _per_sample_fn(st: TraceState) -> Any:
    cached = st.__dict__.get("_per_sample_fn")
    if cached is not None:
        return cached
    ps = st.per_sample

    def per_sample(a: Any) -> bool:
        return isinstance(a, Tracked) and not ps.isdisjoint(a.__dict__.get("_scg_prov", _EMPTY))

    st.__dict__["_per_sample_fn"] = per_sample
    return per_sample


def _grad_inputs(args: tuple) -> list[Tensor]:
    out = []
    for a in args:
        if isinstance(a, Tensor):
            if a.requires_grad:
                out.append(a)
        elif isinstance(a, (list, tuple)):
            out += [v for v in a if isinstance(v, Tensor) and v.requires_grad]
    return out


# Ops whose result can leave out some of their input's elements (and so hide a NaN in it).
_SELECTS = frozenset(
    {"where", "masked_fill", "masked_fill_", "masked_select", "masked_scatter", "__getitem__",
     "gather", "index_select", "take", "take_along_dim", "nan_to_num", "nan_to_num_", "nansum",
     "nanmean", "fmax", "fmin", "clamp", "clip", "relu", "select", "narrow"}
)  # fmt: skip


def _new_hazards(name: str, args: tuple, out: Any, prov: frozenset, haz: tuple) -> tuple:
    """``(hazards of the result, step hazard of its gradient-free parts or None)``."""
    ins = _grad_inputs(args)
    if not ins:
        return haz, None
    outs = [o for o in (out if isinstance(out, (tuple, list)) else (out,)) if isinstance(o, Tensor)]
    if not outs:
        return haz, None
    if not torch.is_grad_enabled():
        return _merge(
            haz, (Hazard(kind="detached", op=f"{name} (under torch.no_grad())", sites=prov),)
        ), None
    if name in ("detach", "detach_"):
        return _merge(
            haz, (Hazard(kind="detached", op=f"Tensor.{name}", targets=tuple(ins), sites=prov),)
        ), None
    step = (
        Hazard(kind="step", op=name, targets=tuple(ins), sites=prov)
        if drops_gradient(outs)
        else None
    )
    if name in _SELECTS and not any(h.kind == "nan" for h in haz):
        # A NaN in a value that carries a gradient disappears from the forward values only
        # through an op that selects around it; elsewhere it reaches the cost, whose finiteness
        # check names it. Checking the selecting ops' inputs costs one reduction per selection.
        for i in ins:
            if i.is_floating_point() and bool(i.isnan().any()):
                return _merge(
                    haz,
                    (Hazard(kind="nan", op=_producer(i, name), targets=tuple(ins), sites=prov),),
                ), step
    return haz, step


def _producer(t: Tensor, default: str) -> str:
    """The op that made ``t`` (from its autograd node, past aliases and views): ``"sqrt"``."""
    fn = t.grad_fn
    while fn is not None and type(fn).__name__.startswith(("Alias", "View")) and fn.next_functions:
        fn = fn.next_functions[0][0]
    return type(fn).__name__.split("Backward")[0].lower() if fn is not None else default


def _dead(o: Tensor) -> bool:
    """No gradient flows back through ``o`` (none, or a structurally zero one)."""
    return not o.requires_grad or type(o.grad_fn) in ZERO_GRAD_FNS


def collect(obj: Any, st: TraceState | None = None) -> tuple[frozenset, tuple, frozenset]:
    """``(prov, hazards, pool)`` of a value or a nest of lists, tuples and dicts."""
    if isinstance(obj, Tracked):
        d = obj.__dict__
        p = d.get("_scg_prov", _EMPTY)
        if st is not None and st.writes:
            p = p | st.writes.get(_storage_key(obj), _EMPTY)
        return p, d.get("_scg_haz", ()), d.get("_scg_pool", _EMPTY)
    prov: frozenset = _EMPTY
    haz: tuple = ()
    pool: frozenset = _EMPTY
    if isinstance(obj, dict):
        obj = list(obj.values())
    if isinstance(obj, (list, tuple)):
        for o in obj:
            if isinstance(o, (Tensor, list, tuple, dict)):
                p, h, q = collect(o, st)
                prov, haz, pool = prov | p, _merge(haz, h), pool | q
    return prov, haz, pool


def provenance(value: Any) -> frozenset[str]:
    """Names of the stochastic nodes ``value`` was computed from (empty for untracked values)."""
    return collect(value, CURRENT.get())[0]


def _wrap_new(t: Tensor, prov: frozenset, haz: tuple, pool: frozenset) -> Tracked:
    out = t.as_subclass(Tracked)
    out._scg_prov = prov
    if haz:
        out._scg_haz = haz
    if pool:
        out._scg_pool = pool
    return out


def wrap(
    obj: Any,
    prov: frozenset,
    haz: tuple = (),
    pool: frozenset = _EMPTY,
    step: Hazard | None = None,
) -> Any:
    """``obj`` (a tensor or a nest of them) as tracked values carrying these marks.

    ``step``: a step hazard for the parts of ``obj`` that carry no gradient (``max``'s indices).
    """
    if isinstance(obj, Tensor):
        if step is not None and _dead(obj):
            haz = _merge(haz, (step,))
        if isinstance(obj, Tracked):
            d = obj.__dict__
            old = d.get("_scg_prov")
            obj._scg_prov = prov if old is None or old is prov else old | prov
            if haz:
                obj._scg_haz = _merge(d.get("_scg_haz", ()), haz)
            if pool:
                obj._scg_pool = d.get("_scg_pool", _EMPTY) | pool
            return obj
        return _wrap_new(obj, prov, haz, pool)
    if isinstance(obj, tuple):
        items = [wrap(o, prov, haz, pool, _part_step(o, step)) for o in obj]
        tp = type(obj)
        if tp is tuple:
            return tuple(items)
        if hasattr(obj, "_fields"):  # a namedtuple
            return tp(*items)
        return tp(items)  # torch.return_types (max, sort, topk, ...): keep .values / .indices
    if isinstance(obj, list):
        return [wrap(o, prov, haz, pool, _part_step(o, step)) for o in obj]
    return obj


def _part_step(o: Any, step: Hazard | None) -> Hazard | None:
    """A step hazard of a several-output op applies to its integer parts (``max``'s indices)
    and zero-derivative parts only: a float part without gradient came from an input without
    one (``broadcast_tensors(loc, scale)``)."""
    if step is None or not isinstance(o, Tensor):
        return None
    return step if (not o.is_floating_point() or o.requires_grad) else None


def plain(x: Tensor) -> Tensor:
    """The same tensor as a plain ``torch.Tensor`` (no marks)."""
    return x.as_subclass(Tensor) if isinstance(x, Tracked) else x


def _write_target(func: Any, name: str, args: tuple, kwargs: dict) -> Any:
    """The tensor(s) an in-place function or an ``out=`` argument writes into (else ``None``)."""
    out = kwargs.get("out")
    if out is not None:
        return out
    if (
        (name.endswith("_") and not name.endswith("__") and name not in _NOT_WRITES)
        or name == "__setitem__"
        or kwargs.get("inplace") is True
    ) and args:
        return args[0]
    return None


def _record_write(target: Any, prov: frozenset[str], st: TraceState | None) -> None:
    for t in target if isinstance(target, (list, tuple)) else (target,):
        if isinstance(t, Tracked):
            t._scg_prov = t.__dict__.get("_scg_prov", _EMPTY) | prov
            if st is not None and st.auto and t.numel() > 0:
                key = _storage_key(t)
                st.writes[key] = st.writes.get(key, _EMPTY) | prov


def called_from_torch(depth: int = 3) -> bool:
    """Whether the torch function being dispatched was called by torch's own Python code.

    ``depth``: frames between this function and the caller of the torch function.
    """
    f: Any = sys._getframe(depth)
    while f is not None and f.f_globals.get("__name__") in _WRAPPER_MODULES | _OWN_MODULES:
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


def _describe(t: Tensor) -> str:
    if isinstance(t, Tracked):
        return f"a value computed from samples {sorted(t.__dict__.get('_scg_prov', _EMPTY))}"
    return f"a tensor of shape {list(t.shape)} (a parameter)"


def _detached_haz(haz: tuple) -> Hazard | None:
    return next((h for h in haz if h.kind == "detached"), None)


def _check_call(
    func: Any,
    name: str,
    args: tuple,
    kwargs: dict,
    prov: frozenset[str],
    haz: tuple,
    st: TraceState | None,
) -> Any:
    """Refuse a call that would drop provenance or rewrite a recorded value.

    Returns the tensor(s) the call writes into, if any (their provenance is updated after it).
    """
    target = _write_target(func, name, args, kwargs)
    if st is None or st.suspended:
        return target
    nodes = sorted(prov)
    if name in ESCAPES:
        lost = _detached_haz(haz)
        if lost is not None and not called_from_torch():
            raise TraceError(
                f"Tensor.{name}() of a value whose gradient was cut by {lost.describe()} leaves"
                " torch: a parameter's gradient through it would be lost; keep the parameter in"
                " torch ops inside the trace"
            )
        if st.auto and prov and not called_from_torch():
            raise TraceError(
                f"Tensor.{name}() on a value computed from samples {nodes} leaves torch and"
                " loses its provenance (a cost built from the result would miss those score"
                " terms); keep the computation in torch ops (torch.where instead of `if`), or use"
                " scg.trace('time')"
            )
        return target
    if not st.auto:
        return target
    if name in ("dim", "size"):
        if _in_functorch():
            raise TraceError(
                "torch.func transforms (vmap) unwrap traced tensors: the result would lose the"
                f" provenance of samples {nodes}; apply the function without vmap (torch ops"
                " broadcast over the sample dimension) or use scg.trace('time')"
            )
        return None
    if target is None:
        return None
    targets = target if isinstance(target, (list, tuple)) else (target,)
    for t in targets:
        if isinstance(t, Tracked) and (st.recorded or st.pending) and t.numel() > 0:
            what = st.recorded_as(t)
            if what is not None and not called_from_torch():
                raise TraceError(
                    f"in-place {name} on {what} after it was recorded: the recorded value (and"
                    " its log-probability) would no longer match; compute a new tensor"
                    " (z * 2, not z.mul_(2))"
                )
    plain_targets = [t for t in targets if isinstance(t, Tensor) and not isinstance(t, Tracked)]
    if plain_targets and not called_from_torch():
        how = "out=" if "out" in kwargs else f"Tensor.{name}"
        raise TraceError(
            f"in-place write ({how}) of a value computed from samples {nodes} into an untracked"
            " tensor would lose its provenance; compute the result out of place"
            " (torch.where(mask, x, r), r + x, torch.cat) or write into a tensor derived from"
            " a sample"
        )
    return target


def check_sink(what: str, tensors: list[Tensor]) -> None:
    """Refuse a cost or distribution (``what``) built from a value whose gradient was lost.

    ``tensors``: the cost, or the distribution's parameter tensors.
    """
    with torch._C.DisableTorchFunctionSubclass():
        _check_sink(what, tensors)


def _check_sink(what: str, tensors: list[Tensor]) -> None:
    marked = [(t, t.__dict__.get("_scg_haz", ())) for t in tensors if isinstance(t, Tracked)]
    marked = [(t, h) for t, h in marked if h]
    if not marked:
        return
    for _, haz in marked:
        for h in haz:
            if h.kind == "detached":
                raise TraceError(
                    f"{what} is built from {h.describe()}, which cuts its gradient: the estimate"
                    " would miss that derivative. Record draws with scg.sample(name, dist) (not"
                    " dist.sample()) and keep parameters out of .detach() / torch.no_grad()"
                    " inside the trace"
                )
            if h.kind == "nan":
                raise InvalidValueError(
                    f"{what}: {h.describe()} produced NaN in a value that carries a gradient"
                    " (e.g. sqrt or log of a negative, then masked by torch.where): the gradient"
                    " would be NaN; mask the input instead (sqrt(where(x > 0, x, 1)))"
                )
    for t, haz in marked:
        steps = [h for h in haz if h.kind == "step"]
        targets = [x for h in steps for x in h.targets if x.requires_grad]
        if not targets:
            continue
        hit = reaches(t, targets) if t.requires_grad else [False] * len(targets)
        ok = {id(x) for x, r in zip(targets, hit, strict=True) if r}
        for h in steps:
            lost = [x for x in h.targets if x.requires_grad and id(x) not in ok]
            if lost:
                raise Condition1Error(
                    f"Condition 1 fails: {what} depends on {h.describe()}, which drops the"
                    f" gradient of {_describe(lost[0])} (a step such as (x > t), round or argmax"
                    " on an unblocked path), and reaches it by no differentiable path; make the"
                    " step a sample (score function) or differentiable"
                )


@contextmanager
def suspended(st: TraceState | None) -> Iterator[None]:
    """The library's own ops (drawing, log-probabilities) detect nothing."""
    if st is None:
        yield
        return
    old, st.suspended = st.suspended, True
    try:
        yield
    finally:
        st.suspended = old


@contextmanager
def outside_trace() -> Iterator[None]:
    """The library's surrogate code: no trace checks, even inside ``with scg.trace()``."""
    token = CURRENT.set(None)
    try:
        yield
    finally:
        CURRENT.reset(token)
